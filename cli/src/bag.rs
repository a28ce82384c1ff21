//! `objloc bag`: a ROS 2 MCAP of a real drive to try `objloc replay` (or a
//! vehicle team's own stack) on — KITTI frames as a vehicle records them:
//! object sets (and labelled scans where given) as `PointCloud2`, a GNSS
//! fix per frame as `NavSatFix` (truth + noise, with its stated σ), the
//! poses as `Odometry` (relative to the first frame, as odometry is), and
//! the truth as `PoseStamped` in the bag's `map` frame (ENU at the origin
//! in the bag's `objloc` metadata) for scoring.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use objloc_core::geo::Enu;
use objloc_core::io::{parse_labels, parse_scan, read_poses_csv, Dataset, LabelFormat};
use objloc_core::{ObjectSet, Pose};
use objloc_demo::{Demo, DEMO_ORIGIN};

use crate::ros2::msgs::{self, datatype, Bytes, Fixed, Header, PointCloud2, PointField, Time};
use crate::ros2::{topics, BagWriter};

/// Arguments of `objloc bag`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder (frames/NNNNNN.csv and poses.csv, DESIGN.md).
    #[arg(long, required_unless_present = "demo", conflicts_with = "demo")]
    dataset: Option<PathBuf>,
    /// Frames to write, e.g. `3578-4396` or `10-20,30-40`.
    #[arg(long, requires = "dataset")]
    frames: Option<String>,
    /// WGS84 "LAT,LON" of the dataset's world origin (default: eval-map's, in Karlsruhe).
    #[arg(long, requires = "dataset")]
    origin: Option<String>,
    /// Folder of labelled scans (NNNNNN.bin[.zst] + .label[.zst]): frames
    /// that have one get it as a `PointCloud2` with a `label` field too.
    #[arg(long)]
    scans: Option<PathBuf>,
    /// The bundled demo's 78 queries, with the GNSS fixes `objloc demo` sends
    /// (replayed against `objloc-server --demo --map-kind landmarks`).
    #[arg(long)]
    demo: bool,
    /// σ of the GNSS noise added to the true position, metres.
    #[arg(long, default_value_t = 3.0)]
    gps_noise_m: f64,
    /// Stated 1-σ accuracy of each fix (its covariance), metres.
    #[arg(long, default_value_t = 10.0)]
    fix_accuracy_m: f64,
    /// Seed of the GNSS noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output MCAP.
    #[arg(short = 'o', long)]
    output: PathBuf,
}

/// When the bag's frame 0 is stamped (KITTI 00 was recorded on 2011-10-03);
/// frames follow at the scanner's 10 Hz.
const START_NS: u64 = 1_317_646_800_000_000_000;
const FRAME_NS: u64 = 100_000_000;

/// One frame as the bag records it.
struct Frame {
    number: u32,
    objects: ObjectSet,
    /// True pose of the LiDAR in the bag's map frame (ENU at the origin).
    truth: Pose,
    /// The fix the vehicle's GNSS gives.
    fix: (f64, f64),
}

/// Runs `objloc bag`.
pub fn run(args: Args) -> Result<()> {
    if !(args.gps_noise_m.is_finite() && args.gps_noise_m >= 0.0) {
        bail!("--gps-noise-m {}: a σ is ≥ 0", args.gps_noise_m);
    }
    if !(args.fix_accuracy_m.is_finite() && args.fix_accuracy_m > 0.0) {
        bail!("--fix-accuracy-m {}: a stated accuracy is > 0", args.fix_accuracy_m);
    }
    let (origin, frames, source) = if args.demo { demo_frames(&args)? } else { dataset_frames(&args)? };
    if frames.is_empty() {
        bail!("no frames to write: --frames names none of the dataset's");
    }
    let file = std::fs::File::create(&args.output).with_context(|| format!("creating {}", args.output.display()))?;
    let mut bag = BagWriter::new(std::io::BufWriter::new(file))?;
    bag.ros2_channel(topics::OBJECTS, &msgs::POINT_CLOUD2_SCHEMA)?;
    bag.ros2_channel(topics::FIX, &msgs::NAV_SAT_FIX_SCHEMA)?;
    bag.ros2_channel(topics::ODOMETRY, &msgs::ODOMETRY_SCHEMA)?;
    bag.ros2_channel(topics::GROUND_TRUTH, &msgs::POSE_STAMPED_SCHEMA)?;
    if args.scans.is_some() {
        bag.ros2_channel(topics::SCAN, &msgs::POINT_CLOUD2_SCHEMA)?;
    }
    bag.metadata(
        "objloc",
        BTreeMap::from([
            ("origin_lat".to_string(), format!("{}", origin.lat0)),
            ("origin_lon".to_string(), format!("{}", origin.lon0)),
            ("source".to_string(), source),
            ("gps_noise_m".to_string(), format!("{}", args.gps_noise_m)),
            ("seed".to_string(), format!("{}", args.seed)),
        ]),
    )?;
    let first_inv = frames[0].truth.inverse();
    let mut with_scans = 0;
    for f in &frames {
        let ns = START_NS + u64::from(f.number) * FRAME_NS;
        let header = |frame_id: &str| Header { stamp: Time::from_ns(ns), frame_id: frame_id.into() };
        let s2 = args.fix_accuracy_m * args.fix_accuracy_m;
        bag.write_cdr(
            topics::FIX,
            ns,
            &msgs::NavSatFix {
                header: header("gps"),
                status: msgs::NavSatStatus { status: 0, service: 1 },
                latitude: f.fix.0,
                longitude: f.fix.1,
                altitude: f.truth.translation.vector.z,
                position_covariance: Fixed([s2, 0.0, 0.0, 0.0, s2, 0.0, 0.0, 0.0, 4.0 * s2]),
                position_covariance_type: msgs::COVARIANCE_TYPE_DIAGONAL_KNOWN,
            },
        )?;
        bag.write_cdr(
            topics::ODOMETRY,
            ns,
            &msgs::Odometry {
                header: header("odom"),
                child_frame_id: "velodyne".into(),
                pose: msgs::PoseWithCovariance {
                    pose: msgs::Pose::from_isometry(&(first_inv * f.truth)),
                    covariance: Fixed::default(),
                },
                twist: msgs::TwistWithCovariance::default(),
            },
        )?;
        bag.write_cdr(
            topics::GROUND_TRUTH,
            ns,
            &msgs::PoseStamped { header: header("map"), pose: msgs::Pose::from_isometry(&f.truth) },
        )?;
        if let Some(dir) = &args.scans {
            if let Some(cloud) = labelled_scan(dir, f.number, header("velodyne"))? {
                bag.write_cdr(topics::SCAN, ns, &cloud)?;
                with_scans += 1;
            }
        }
        bag.write_cdr(topics::OBJECTS, ns, &objects_cloud(&f.objects, header("velodyne")))?;
    }
    bag.finish()?;
    println!(
        "{} frames ({} with a labelled scan) → {}: {}, {}, {}, {}{}",
        frames.len(),
        with_scans,
        args.output.display(),
        topics::OBJECTS,
        topics::FIX,
        topics::ODOMETRY,
        topics::GROUND_TRUTH,
        if args.scans.is_some() { format!(", {}", topics::SCAN) } else { String::new() }
    );
    Ok(())
}

/// The demo's queries in the demo's ENU frame, with `objloc demo`'s fixes.
fn demo_frames(args: &Args) -> Result<(Enu, Vec<Frame>, String)> {
    let demo = Demo::load();
    let mut frames = Vec::new();
    for (i, q) in demo.queries.iter().enumerate() {
        let truth = demo.t_enu_from_query(q).with_context(|| format!("demo query {}: no pose", q.frame))?;
        frames.push(Frame {
            number: q.frame,
            objects: q.objects.clone(),
            truth,
            fix: demo.noisy_fix(i, args.gps_noise_m, args.seed),
        });
    }
    Ok((
        Enu { lat0: DEMO_ORIGIN.0, lon0: DEMO_ORIGIN.1 },
        frames,
        "objloc demo queries (KITTI 00, second drive)".into(),
    ))
}

/// A dataset's frames in its world frame (poses.csv) taken as ENU at the origin.
fn dataset_frames(args: &Args) -> Result<(Enu, Vec<Frame>, String)> {
    use crate::eval_map::{in_ranges, simulated_fix};
    let dir = args.dataset.as_ref().expect("clap requires --dataset without --demo");
    let (lat0, lon0) = match &args.origin {
        Some(o) => crate::localize::parse_lat_lon(o)?,
        None => crate::eval_map::WORLD_ORIGIN,
    };
    let origin = Enu { lat0, lon0 };
    let ranges = args.frames.as_deref().map(crate::eval_map::parse_ranges).transpose()?;
    let poses = read_poses_csv(&dir.join("poses.csv"))
        .with_context(|| format!("{}: a bag needs the dataset's poses.csv (DESIGN.md)", dir.display()))?;
    let mut frames = Vec::new();
    for (number, objects) in Dataset::read_all_frames(dir)? {
        if ranges.as_ref().is_some_and(|r| !in_ranges(r, number)) {
            continue;
        }
        let Some(truth) = poses.get(&number) else { continue };
        let p = truth.translation.vector;
        // eval-map's fix of this frame and seed: a bag replays what eval-map measures.
        let (east, north) = simulated_fix(args.seed, number, (p.x, p.y), args.gps_noise_m, None, 0.0);
        let fix = origin.to_geodetic(east, north);
        frames.push(Frame { number, objects, truth: *truth, fix });
    }
    Ok((origin, frames, format!("{} frames {}", dir.display(), args.frames.as_deref().unwrap_or("all"))))
}

/// An object set as a cloud: one point per object, x y z (float32) and
/// `class` (uint16, the SemanticKITTI id), 16 bytes a point.
pub fn objects_cloud(set: &ObjectSet, header: Header) -> PointCloud2 {
    let mut data = Vec::with_capacity(set.len() * 16);
    for o in &set.objects {
        for v in o.position_m {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&o.class.id().to_le_bytes());
        data.extend_from_slice(&[0, 0]);
    }
    let fields =
        [("x", datatype::FLOAT32), ("y", datatype::FLOAT32), ("z", datatype::FLOAT32), ("class", datatype::UINT16)];
    row_cloud(header, &fields, 16, data)
}

/// Frame `number`'s labelled scan in `dir`, if there is one, as a cloud of
/// x y z intensity (float32) and `label` (uint32, as the `.label` file).
fn labelled_scan(dir: &Path, number: u32, header: Header) -> Result<Option<PointCloud2>> {
    let find = |ext: &str| {
        [format!("{number:06}.{ext}"), format!("{number:06}.{ext}.zst")]
            .into_iter()
            .map(|n| dir.join(n))
            .find(|p| p.exists())
    };
    let (Some(bin), Some(label)) = (find("bin"), find("label")) else { return Ok(None) };
    let points = crate::extract::read_maybe_zstd(&bin)?;
    let labels = crate::extract::read_maybe_zstd(&label)?;
    let scan = parse_scan(&bin, &points)?;
    // Checks the labels' length against the scan's (the values go through as they are).
    parse_labels(&label, &labels, scan.points_m.len(), LabelFormat::Raw)?;
    let n = scan.points_m.len();
    let mut data = Vec::with_capacity(n * 20);
    for i in 0..n {
        data.extend_from_slice(&points[i * 16..i * 16 + 16]);
        data.extend_from_slice(&labels[i * 4..i * 4 + 4]);
    }
    let fields = [
        ("x", datatype::FLOAT32),
        ("y", datatype::FLOAT32),
        ("z", datatype::FLOAT32),
        ("intensity", datatype::FLOAT32),
        ("label", datatype::UINT32),
    ];
    Ok(Some(row_cloud(header, &fields, 20, data)))
}

/// An unordered (one-row) little-endian cloud of `fields` packed from
/// offset 0 in their order (4 bytes each: float32, uint32, or a uint16 and
/// its padding), `step` bytes a point.
fn row_cloud(header: Header, fields: &[(&str, u8)], step: u32, data: Vec<u8>) -> PointCloud2 {
    let width = data.len() as u32 / step;
    PointCloud2 {
        header,
        height: 1,
        width,
        fields: fields
            .iter()
            .enumerate()
            .map(|(i, (name, datatype))| PointField {
                name: (*name).into(),
                offset: 4 * i as u32,
                datatype: *datatype,
                count: 1,
            })
            .collect(),
        is_bigendian: false,
        point_step: step,
        row_step: step * width,
        data: Bytes(data),
        is_dense: true,
    }
}
