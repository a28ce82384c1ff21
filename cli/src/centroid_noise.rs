//! `objloc centroid-noise`: how far one object's centroid moves between two
//! views, per class, measured on a dataset's pairs under their ground truth —
//! the σ the registration's uncertainty model uses (`UncertaintyParams`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Result};
use objloc_core::io::Dataset;
use objloc_core::metrics::{centroid_residuals, median, percentile, robust_sigma};
use objloc_core::registration::{kabsch_planar_weighted, yaw_rad};
use serde::Serialize;

/// Arguments of `objloc centroid-noise`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder.
    #[arg(long)]
    dataset: PathBuf,
    /// Pair file (relative to the folder unless absolute).
    #[arg(long, default_value = "pairs.csv")]
    pairs: PathBuf,
    /// Residuals beyond this are taken as wrong partners, metres.
    #[arg(long, default_value_t = 1.0)]
    gate_m: f64,
    /// Write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// One class's residual statistics.
#[derive(Debug, Serialize)]
pub struct ClassNoise {
    /// Residuals measured.
    pub objects: usize,
    /// Robust σ per horizontal axis (x and y pooled), metres.
    pub sigma_xy_m: f64,
    /// Robust σ vertically, metres.
    pub sigma_z_m: f64,
    /// 90th percentile of the planar residual, metres.
    pub planar_p90_m: f64,
    /// Robust σ per horizontal axis after the pair's own correction (see
    /// [`PairCorrection`]): the part of the noise that differs from object
    /// to object, metres.
    pub sigma_xy_random_m: f64,
}

/// What the objects themselves say the ground truth is off by, per pair:
/// the planar fit of matched centroids (≥ 4) taken about the query sensor.
#[derive(Debug, Serialize)]
pub struct PairCorrection {
    /// Pairs with a fit.
    pub pairs: usize,
    /// Median baseline of those pairs, metres.
    pub baseline_m_median: f64,
    /// Robust σ per horizontal axis of the sensor position's correction, metres.
    pub sigma_xy_m: f64,
    /// Robust σ of the heading correction, degrees.
    pub sigma_yaw_deg: f64,
}

/// The per-class noise and the per-pair corrections.
#[derive(Debug, Serialize)]
pub struct Report {
    /// Per class.
    pub classes: BTreeMap<String, ClassNoise>,
    /// Per pair.
    pub pair_correction: PairCorrection,
}

/// Runs `objloc centroid-noise`.
pub fn run(args: Args) -> Result<()> {
    let ds = Dataset::open(&args.dataset, &args.pairs)?;
    // Per class: horizontal residuals (x and y), vertical ones, planar norms.
    type Residuals = (Vec<f64>, Vec<f64>, Vec<f64>);
    let mut by_class: BTreeMap<String, Residuals> = BTreeMap::new();
    let mut random: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let (mut corr_xy, mut corr_yaw, mut baselines) = (Vec::new(), Vec::new(), Vec::new());
    for p in &ds.pairs {
        let (src, que) = (&ds.frames[&p.src_frame], &ds.frames[&p.que_frame]);
        let residuals = centroid_residuals(src, que, &p.t_src_from_que, args.gate_m);
        for (class, _, r) in &residuals {
            let e = by_class.entry(class.name().to_string()).or_default();
            e.0.extend([r.x, r.y]);
            e.1.push(r.z);
            e.2.push((r.x * r.x + r.y * r.y).sqrt());
        }
        // The same partners as point pairs (mapped query, source) for the pair's own fit.
        let fit: Vec<_> = residuals.iter().map(|(_, q, r)| (*q, q + r, 1.0)).collect();
        if fit.len() >= 4 {
            if let Some(c) = kabsch_planar_weighted(&fit) {
                for ((q, s, _), (class, _, _)) in fit.iter().zip(&residuals) {
                    let r = s - c * q;
                    random.entry(class.name().to_string()).or_default().extend([r.x, r.y]);
                }
                let sensor = nalgebra::Point3::from(p.t_src_from_que.translation.vector);
                let moved_sensor = c * sensor;
                corr_xy.extend([moved_sensor.x - sensor.x, moved_sensor.y - sensor.y]);
                corr_yaw.push(yaw_rad(&c).to_degrees());
                baselines.push(sensor.coords.xy().norm());
            }
        }
    }
    if by_class.is_empty() {
        bail!("no object has a same-class partner within {} m under the ground truth", args.gate_m);
    }
    let out: BTreeMap<String, ClassNoise> = by_class
        .into_iter()
        .map(|(name, (xy, z, planar))| {
            let n = ClassNoise {
                objects: z.len(),
                sigma_xy_m: robust_sigma(&xy),
                sigma_z_m: robust_sigma(&z),
                planar_p90_m: percentile(&planar, 90.0),
                sigma_xy_random_m: random.get(&name).map_or(f64::NAN, |v| robust_sigma(v)),
            };
            (name, n)
        })
        .collect();
    println!("{} / {}: {} pairs, partners within {} m", ds.dir.display(), ds.pairs_file, ds.pairs.len(), args.gate_m);
    println!(
        "{:<14} {:>8} {:>10} {:>10} {:>12} {:>12}",
        "class", "objects", "σ_xy m", "σ_z m", "planar p90", "σ_xy random"
    );
    for (name, n) in &out {
        println!(
            "{name:<14} {:>8} {:>10.3} {:>10.3} {:>12.3} {:>12.3}",
            n.objects, n.sigma_xy_m, n.sigma_z_m, n.planar_p90_m, n.sigma_xy_random_m
        );
    }
    let pair_correction = PairCorrection {
        pairs: corr_yaw.len(),
        baseline_m_median: median(&baselines),
        sigma_xy_m: robust_sigma(&corr_xy),
        sigma_yaw_deg: robust_sigma(&corr_yaw),
    };
    println!(
        "per-pair correction (planar fit of ≥ 4 matched centroids, about the query sensor; {} pairs, baseline median {:.1} m): σ_xy {:.3} m, σ_yaw {:.3}°",
        pair_correction.pairs, pair_correction.baseline_m_median, pair_correction.sigma_xy_m, pair_correction.sigma_yaw_deg
    );
    if let Some(p) = &args.json {
        crate::write_json(p, &serde_json::to_value(Report { classes: out, pair_correction })?)?;
    }
    Ok(())
}
