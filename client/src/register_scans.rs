//! `objloc register-scans`: the raw-data path end to end on two labelled
//! scans — extract both, check that their centroids agree under the ground
//! truth, register with a random yaw applied to the query, report the error.

use std::path::PathBuf;

use anyhow::{Context, Result};
use objloc_core::io::pose_from_row_major;
use objloc_core::metrics::{median, pose_error};
use objloc_core::registration::{register, GeometricMatcher, PreparedSet, RegistrationParams};
use objloc_core::{ObjectSet, Pose};

use crate::extract::{extract_scan, labels_beside, load_params};
use crate::{ClassesArg, LabelFormatArg};

/// Arguments of `objloc register-scans`.
#[derive(clap::Args)]
pub struct Args {
    /// Map-side scan (.bin or .bin.zst); its labels are beside it (.label or .label.zst).
    #[arg(long)]
    src: PathBuf,
    /// Query scan (.bin); labels beside it.
    #[arg(long)]
    que: PathBuf,
    /// Ground truth: a file of 16 (or 12) numbers mapping query LiDAR points into the source frame.
    #[arg(long)]
    gt: PathBuf,
    /// Classes extracted.
    #[arg(long, value_enum, default_value = "static")]
    classes: ClassesArg,
    /// How label values are read.
    #[arg(long, value_enum, default_value = "auto")]
    label_format: LabelFormatArg,
    /// Extraction parameters as JSON.
    #[arg(long)]
    params: Option<PathBuf>,
    /// Yaw applied to the query, degrees.
    #[arg(long, default_value_t = 0.0)]
    yaw_deg: f64,
}

/// Reads a ground-truth transform file (`#` comments allowed).
pub fn read_transform(path: &PathBuf) -> Result<Pose> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: Vec<f64> = text
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .flat_map(str::split_whitespace)
        .map(str::parse)
        .collect::<Result<_, _>>()
        .with_context(|| format!("{}: not a list of numbers", path.display()))?;
    pose_from_row_major(&v).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// Median distance of each mapped query centroid to the nearest same-class
/// source centroid (the data README's agreement measure).
pub fn centroid_agreement_m(src: &ObjectSet, que: &ObjectSet, t_src_from_que: &Pose) -> f64 {
    let moved = que.transformed(t_src_from_que);
    let d: Vec<f64> = moved
        .objects
        .iter()
        .filter_map(|q| {
            src.objects
                .iter()
                .filter(|s| s.class == q.class)
                .map(|s| (s.point() - q.point()).norm())
                .min_by(f64::total_cmp)
        })
        .collect();
    median(&d)
}

/// Runs `objloc register-scans`.
pub fn run(args: Args) -> Result<()> {
    let params = load_params(args.params.as_deref(), args.classes)?;
    let src = extract_scan(&args.src, &labels_beside(&args.src), args.label_format, &params)?;
    let que = extract_scan(&args.que, &labels_beside(&args.que), args.label_format, &params)?;
    let gt = read_transform(&args.gt)?;
    println!("objects: src {} · query {}", src.len(), que.len());
    println!("median nearest same-class centroid distance under GT: {:.3} m", centroid_agreement_m(&src, &que, &gt));
    let yaw = Pose::new(nalgebra::Vector3::zeros(), nalgebra::Vector3::z() * args.yaw_deg.to_radians());
    let reg = register(
        &PreparedSet::new(&que.transformed(&yaw)),
        &PreparedSet::new(&src),
        &GeometricMatcher::default(),
        &RegistrationParams::default(),
    );
    match (reg.t_map_from_query, &reg.not_localised) {
        (Some(t), None) => {
            let e = pose_error(&t, &(gt * yaw.inverse()));
            println!(
                "localised: RTE {:.3} m (planar {:.3}) · RRE {:.3}° (yaw {:.3}°) · inliers {} · confidence {:.2} · {:.2} ms",
                e.rte_3d_m, e.rte_planar_m, e.rre_3d_deg, e.rre_yaw_deg, reg.inliers, reg.confidence, reg.times.total_ms
            );
        }
        (_, Some(reason)) => println!("not localised: {reason}"),
        (None, None) => unreachable!("a localised registration has a pose"),
    }
    Ok(())
}
