//! `objloc register-scans`: the raw-data path end to end on two labelled
//! scans — extract both, check that their centroids agree under the ground
//! truth, register with a random yaw applied to the query, report the error.

use std::path::PathBuf;

use anyhow::Result;
use objloc_core::io::read_transform;
use objloc_core::metrics::{centroid_agreement_m, pose_error};
use objloc_core::registration::{register, GeometricMatcher, PreparedSet, RegistrationParams};
use objloc_core::Pose;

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
    )?;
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
