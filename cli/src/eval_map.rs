//! `objloc eval-map`: build a map from some frames of a dataset folder and
//! localise other frames against it with a simulated GPS fix, through the
//! server's own code: an in-process [`Service`] on a sled store in a
//! temporary folder, served on loopback; the map uploaded as an operator
//! uploads it — `objloc upload`'s client code over gRPC, in requests of
//! `--upload-batch`, each drive ended after its last request (a landmark
//! map fuses it then) — and each query sent to `Service::localize` (one
//! query's own time, no transport).
//!
//! The dataset's world frame (`poses.csv`) is taken as east/north/up of a
//! fixed origin ([`WORLD_ORIGIN`]); answers come back in WGS84 and tile
//! frames and are moved into it to be scored.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Point3;
use objloc_client::local_map::LocalMap;
use objloc_client::upload::{upload_drives, AckLog};
use objloc_client::{keyframe_message, ObjlocClient};
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::degrade::gaussian;
use objloc_core::geo::Enu;
use objloc_core::io::{read_poses_csv, Dataset};
use objloc_core::keyframe::KeyframeUpload;
use objloc_core::metrics::{median, percentile, pose_error, recall, PoseError, THRESHOLDS};
use objloc_core::world_change::WorldChange;
use objloc_core::{ObjectSet, Pose};
use objloc_server::service::{
    heading_deg, Attitude, Caller, Fix, JsonObject, LocalizeRequest, ObjectsPayload, QueryWindow, Service,
};
use objloc_server::settings::{MapKind, Settings};
use objloc_server::store::{MapStore, SledStore};
use rand::SeedableRng;
use serde_json::json;

/// A frame of the dataset with its pose.
type PosedFrame<'a> = (u32, Pose, &'a ObjectSet);

/// WGS84 of the dataset world frame's origin (any point works: the frame is
/// a local tangent plane; this one is in Karlsruhe, where KITTI drove).
pub const WORLD_ORIGIN: (f64, f64) = (49.011, 8.4237);
/// A query within this of a map frame's position is on the map, metres…
const ON_MAP_M: f64 = 5.0;
/// …and off it beyond this from all of them.
const OFF_MAP_M: f64 = 30.0;

/// Arguments of `objloc eval-map`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder with frames/ and poses.csv.
    #[arg(long)]
    dataset: PathBuf,
    /// Frames that make the map: A-B[,C-D…], inclusive.
    #[arg(long)]
    map_frames: String,
    /// Frames to localise: A-B[,C-D…], inclusive.
    #[arg(long)]
    query_frames: String,
    /// Map kind.
    #[arg(long, value_enum, default_value = "landmarks")]
    map: MapKindArg,
    /// Keyframes per upload request (through `objloc upload`'s client code).
    #[arg(long, default_value_t = crate::map::DEFAULT_UPLOAD_BATCH)]
    upload_batch: usize,
    /// Each comma-separated range of `--map-frames` is a drive of its own,
    /// uploaded and ended in the order given (a fleet's drives of the same
    /// streets); without it, the map frames are one drive.
    #[arg(long)]
    drive_per_range: bool,
    /// Keyframe map: one keyframe per this much travel, metres.
    #[arg(long, default_value_t = 2.0)]
    keyframe_spacing_m: f64,
    /// σ of the simulated fix, per axis, metres (also the fix's stated accuracy).
    #[arg(long, default_value_t = 3.0)]
    gps_sigma_m: f64,
    /// Every query's fix exactly this far from its true x, y, metres, in a
    /// direction drawn from (seed, frame) — a fix that lies; its stated
    /// accuracy stays `--gps-sigma-m`. Without it: truth + N(0, σ) per axis.
    #[arg(long)]
    fix_error_m: Option<f64>,
    /// This share of the queries (drawn from seed and frame) get a fix
    /// 15–80 m off instead (multipath in an urban canyon), still stating
    /// `--gps-sigma-m`.
    #[arg(long, default_value_t = 0.0)]
    fix_outlier_rate: f64,
    /// Each query carries the vehicle's roll and pitch (from poses.csv +
    /// N(0, S) degrees each, drawn from seed and frame), as an IMU gives them.
    #[arg(long)]
    attitude_sigma_deg: Option<f64>,
    /// Each fix carries the vehicle's heading (a GNSS course over ground, as
    /// a moving vehicle's receiver gives it): from poses.csv + N(0, S)
    /// degrees, drawn from seed and frame; the server refuses a pose turned
    /// more than 3 of its `heading_sigma_deg` from it.
    #[arg(long)]
    fix_heading_sigma_deg: Option<f64>,
    /// Change the query frames' world: `vehicles_dropped=P`, `vehicles_moved=P`
    /// (`vehicles_moved_m=A-B`), `row_shift=P`, `dropout=P`, `spurious=P`,
    /// comma-separated (DESIGN.md; drawn per physical object from the seed).
    #[arg(long)]
    world_change: Option<String>,
    /// The same for the map frames (the map drive's world).
    #[arg(long)]
    map_world_change: Option<String>,
    /// Each query is the local map its vehicle builds from its drive's frames
    /// within the last L metres of travel (objloc-client's `LocalMap`), sent
    /// with its window; the answer is the latest frame's pose.
    #[arg(long)]
    query_window_m: Option<f64>,
    /// The window's odometry error, % of distance: a scan d metres behind
    /// the latest is placed off by P % of d (a direction drawn per query)
    /// and P/100 °/m of d in heading (a sign drawn per query).
    #[arg(long, default_value_t = 1.0)]
    odometry_drift_pct: f64,
    /// Seed of the fix noise (each frame's noise derives from seed and frame).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Localise at most this many query frames (the first ones).
    #[arg(long)]
    limit: Option<usize>,
    /// Queries in flight at once (ms per query is one query's own time).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Server settings (TOML, keys of the server's Settings) to evaluate with.
    #[arg(long)]
    settings: Option<PathBuf>,
    /// Plot of the map, the queries and the answers.
    #[arg(long)]
    plot: Option<PathBuf>,
    /// JSON report.
    #[arg(long)]
    json: Option<PathBuf>,
    /// One CSV row per query (frame, where it is, the answer or the server's
    /// reason, errors, support, stages, time): which frames a change loses.
    #[arg(long)]
    queries_out: Option<PathBuf>,
}

/// `--map`.
#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum MapKindArg {
    Landmarks,
    Keyframes,
}

impl MapKindArg {
    /// The server's kind.
    pub fn kind(self) -> MapKind {
        match self {
            MapKindArg::Landmarks => MapKind::Landmarks,
            MapKindArg::Keyframes => MapKind::Keyframes,
        }
    }
}

/// Parses `A-B[,C-D…]` (or single frames `A`) into inclusive ranges.
///
/// # Errors
/// A range that is not two numbers with A ≤ B.
pub fn parse_ranges(text: &str) -> Result<Vec<(u32, u32)>> {
    text.split(',')
        .map(|part| {
            let part = part.trim();
            let (a, b) = part.split_once('-').unwrap_or((part, part));
            let (a, b): (u32, u32) = (
                a.trim().parse().with_context(|| format!("frame range {part:?}: {a:?} is not a frame number"))?,
                b.trim().parse().with_context(|| format!("frame range {part:?}: {b:?} is not a frame number"))?,
            );
            if a > b {
                bail!("frame range {part:?}: {a} > {b}");
            }
            Ok((a, b))
        })
        .collect()
}

pub(crate) fn in_ranges(ranges: &[(u32, u32)], f: u32) -> bool {
    ranges.iter().any(|&(a, b)| (a..=b).contains(&f))
}

/// One scored query.
struct Outcome {
    frame: u32,
    truth_xy: (f64, f64),
    place: Place,
    error: Option<PoseError>,
    estimate_xy: Option<(f64, f64)>,
    /// How far the simulated fix was from the truth, metres.
    fix_error_m: f64,
    /// Why not localised (the server's reason).
    reason: Option<String>,
    /// The answer said the fix was off by more than it stated.
    fix_inconsistent: bool,
    /// Inliers of the answer (diagnostics of misses and wrong answers).
    inliers: u32,
    /// Stages the search made.
    stages: u32,
    /// log₁₀ NFA of the answer's support.
    log10_nfa: f64,
    ms: f64,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Place {
    OnMap,
    OffMap,
    Between,
}

/// Runs `objloc eval-map`.
pub fn run(args: Args) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(run_async(args))
}

async fn run_async(args: Args) -> Result<()> {
    if args.fix_error_m.is_some_and(|d| !(d.is_finite() && d >= 0.0)) {
        bail!("--fix-error-m must be a distance ≥ 0");
    }
    if !(0.0..=1.0).contains(&args.fix_outlier_rate) {
        bail!("--fix-outlier-rate must be a share in [0, 1]");
    }
    if args.fix_heading_sigma_deg.is_some_and(|s| !(s.is_finite() && s >= 0.0)) {
        bail!("--fix-heading-sigma-deg must be an angle ≥ 0");
    }
    let parse_change = |spec: &Option<String>, flag: &str| -> Result<WorldChange> {
        spec.as_deref()
            .map_or(Ok(WorldChange::default()), |s| WorldChange::parse(s).map_err(|e| anyhow::anyhow!("{flag}: {e}")))
    };
    let world_change = parse_change(&args.world_change, "--world-change")?;
    let map_world_change = parse_change(&args.map_world_change, "--map-world-change")?;
    if args.query_window_m.is_some_and(|l| !(l.is_finite() && l > 0.0 && l <= 200.0)) {
        bail!("--query-window-m must be a length in (0, 200] m");
    }
    if !(0.0..=10.0).contains(&args.odometry_drift_pct) {
        bail!("--odometry-drift-pct must be within [0, 10]");
    }
    let map_ranges = parse_ranges(&args.map_frames)?;
    let query_ranges = parse_ranges(&args.query_frames)?;
    let poses_path = args.dataset.join("poses.csv");
    if !poses_path.exists() {
        bail!("{}: eval-map needs the dataset's poses.csv (DESIGN.md)", poses_path.display());
    }
    let poses = read_poses_csv(&poses_path)?;
    let frames = Dataset::read_all_frames(&args.dataset)?;
    // Each frame as the world of its drive shows it: the map frames' world
    // and the query frames' (a re-parked car is re-parked in every frame
    // that sees it).
    let frames: std::collections::BTreeMap<u32, ObjectSet> = frames
        .iter()
        .map(|(f, set)| {
            let change = if in_ranges(&query_ranges, *f) { &world_change } else { &map_world_change };
            let changed = poses.get(f).map_or_else(|| set.clone(), |p| change.apply(args.seed, *f, p, set));
            (*f, changed)
        })
        .collect();
    let posed = |ranges: &[(u32, u32)]| -> Vec<(u32, Pose, &ObjectSet)> {
        frames
            .iter()
            .filter(|(f, _)| in_ranges(ranges, **f))
            .filter_map(|(f, set)| poses.get(f).map(|p| (*f, *p, set)))
            .collect()
    };
    let map_frames = posed(&map_ranges);
    let mut query_frames = posed(&query_ranges);
    if let Some(n) = args.limit {
        query_frames.truncate(n);
    }
    if map_frames.is_empty() || query_frames.is_empty() {
        bail!("no map or no query frames with a pose in {}", args.dataset.display());
    }
    let map_km = trajectory_km(&map_frames.iter().map(|(_, p, _)| *p).collect::<Vec<_>>());
    let world = Enu { lat0: WORLD_ORIGIN.0, lon0: WORLD_ORIGIN.1 };

    let tmp = tempfile::tempdir()?;
    let mut settings = match &args.settings {
        Some(p) => Settings::from_toml_file(p).map_err(anyhow::Error::msg)?,
        None => Settings::default(),
    };
    let kind = args.map.kind();
    settings.data_dir = tmp.path().to_owned();
    settings.map_kind = Some(kind);
    settings.deadline_ms = settings.deadline_ms.max(60_000);
    settings.tokens = vec![UPLOAD_TOKEN.to_string()];
    let store = Arc::new(SledStore::open(tmp.path())?);
    let service = Arc::new(Service::new(store.clone(), settings.clone()).map_err(|e| anyhow::anyhow!("{e}"))?);

    // The map's keyframes, drive by drive: a keyframe every S m, or every
    // frame for fusion.
    let drives: Vec<(String, Vec<PosedFrame>)> = if args.drive_per_range {
        map_ranges.iter().map(|&r| (format!("eval-map-{}-{}", r.0, r.1), posed(&[r]))).collect()
    } else {
        vec![(format!("eval-map-{}", args.map_frames.replace(',', "_")), map_frames.clone())]
    };
    let mut messages = Vec::new();
    let mut keyframe_objects = 0u64;
    for (drive, frames) in &drives {
        let mut last: Option<Point3<f64>> = None;
        for (f, pose, set) in frames {
            let at = Point3::from(pose.translation.vector);
            if kind == MapKind::Landmarks || last.is_none_or(|l| (at - l).norm() >= args.keyframe_spacing_m) {
                messages.push(keyframe_message(&keyframe(drive, *f, pose, set, &world)?));
                keyframe_objects += set.len() as u64;
                last = Some(at);
            }
        }
    }
    let uploaded = messages.len();
    let (url, stop, server) = serve_loopback(Arc::clone(&service)).await?;
    let mut client = ObjlocClient::connect(&url, std::time::Duration::from_secs(120)).await?.with_token(UPLOAD_TOKEN);
    let t_build = std::time::Instant::now();
    let up = upload_drives(&mut client, &messages, args.upload_batch, &mut AckLog::in_memory(), |_| {}).await?;
    if !up.conflicts.is_empty() {
        bail!("the map's upload was refused: {}", up.conflicts.join("; "));
    }
    let _ = stop.send(());
    server.await??;
    let build_s = t_build.elapsed().as_secs_f64();
    let bytes = store.map_bytes()?;
    let tiles = store.tiles()?;
    let map_objects: u64 = match kind {
        MapKind::Landmarks => tiles.iter().map(|t| u64::from(t.landmarks)).sum(),
        MapKind::Keyframes => keyframe_objects,
    };
    let map_bytes = bytes.keyframes + bytes.landmarks;
    let by_class = landmarks_by_class(store.as_ref(), &tiles, &settings.fusion)?;
    eprintln!(
        "map: {} from {} frames ({:.2} km): {} {}, {} B ({:.0} B/km){} in {:.1} s",
        kind.as_str(),
        map_frames.len(),
        map_km,
        map_objects,
        if kind == MapKind::Landmarks { "landmarks" } else { "keyframe objects" },
        map_bytes,
        map_bytes as f64 / map_km,
        if kind == MapKind::Landmarks {
            format!(" + {} B fusion bookkeeping", bytes.bookkeeping)
        } else {
            String::new()
        },
        build_s
    );

    // Each query's set: its frame, or the local map of its drive's last L m.
    let queries: Vec<(ObjectSet, Option<QueryWindow>)> = query_frames
        .iter()
        .enumerate()
        .map(|(j, (frame, _, set))| match args.query_window_m {
            None => ((*set).clone(), None),
            Some(l) => {
                let range = query_ranges.iter().find(|&&(a, b)| (a..=b).contains(frame));
                let same_drive = |f: u32| range.is_some_and(|&(a, b)| (a..=b).contains(&f));
                let map = local_map(&query_frames[..=j], same_drive, l, args.odometry_drift_pct, args.seed);
                let w = map.window();
                let window =
                    QueryWindow { window_m: w.window_m, scans: w.scans, odometry_sigma_pct: w.odometry_sigma_pct };
                (map.query(), Some(window))
            }
        })
        .collect();
    let query_objects: Vec<f64> = queries.iter().map(|(s, _)| s.len() as f64).collect();
    let query_bytes: Vec<f64> = queries
        .iter()
        .map(|(s, _)| encode(s, Codec::Compact(CompactParams::query())).map_or(f64::NAN, |b| b.len() as f64))
        .collect();
    let map_xy: Vec<(f64, f64)> =
        map_frames.iter().map(|(_, p, _)| (p.translation.vector.x, p.translation.vector.y)).collect();
    let bar = ProgressBar::new(query_frames.len() as u64);
    bar.set_style(ProgressStyle::with_template("localise [{bar:40}] {pos}/{len} queries {eta}").expect("static"));
    let jobs = query_frames.iter().zip(&queries).map(|((f, truth, _), (set, window))| {
        let service = Arc::clone(&service);
        let (frame, truth, set, window) = (*f, *truth, set.clone(), *window);
        let map_xy = &map_xy;
        let bar = &bar;
        let sigma = args.gps_sigma_m;
        let seed = args.seed;
        let (fix_error_m, fix_outlier_rate) = (args.fix_error_m, args.fix_outlier_rate);
        let attitude_sigma = args.attitude_sigma_deg;
        let heading_sigma = args.fix_heading_sigma_deg;
        async move {
            let t = truth.translation.vector;
            let d = map_xy.iter().map(|&(x, y)| (x - t.x).hypot(y - t.y)).fold(f64::INFINITY, f64::min);
            let place = if d <= ON_MAP_M {
                Place::OnMap
            } else if d > OFF_MAP_M {
                Place::OffMap
            } else {
                Place::Between
            };
            let (fe, fn_) = simulated_fix(seed, frame, (t.x, t.y), sigma, fix_error_m, fix_outlier_rate);
            let (lat, lon) = world.to_geodetic(fe, fn_);
            let request = LocalizeRequest {
                objects: json_objects(&set),
                fix: Some(Fix {
                    lat,
                    lon,
                    accuracy_m: Some(sigma),
                    heading_deg: heading_sigma.map(|s| fix_heading_deg(seed, frame, &truth, s)),
                }),
                request_id: format!("eval-map-{frame}"),
                timestamp_ns: None,
                extraction_fingerprint: None,
                prior: None,
                attitude: attitude_sigma.map(|s| imu_attitude(seed, frame, &truth, s)),
                window,
                odometry: None,
                return_matches: false,
            };
            let a = service.localize(&Caller::default(), request).await;
            bar.inc(1);
            let a = a.map_err(|e| anyhow::anyhow!("frame {frame}: {e}"))?;
            let estimate = a
                .t_tile_from_vehicle
                .zip(a.tile)
                .filter(|_| a.localised)
                .map(|(t_tile, tile)| tile.enu().moved_pose(&t_tile, &world));
            Ok::<_, anyhow::Error>(Outcome {
                frame,
                truth_xy: (t.x, t.y),
                place,
                error: estimate.map(|e| pose_error(&e, &truth)),
                estimate_xy: estimate.map(|e| (e.translation.vector.x, e.translation.vector.y)),
                fix_error_m: (fe - t.x).hypot(fn_ - t.y),
                reason: a.reason.clone(),
                fix_inconsistent: a.fix_inconsistent,
                inliers: a.inliers,
                stages: a.region.map_or(0, |r| r.stages),
                log10_nfa: a.log10_nfa,
                ms: a.times.total_ms,
            })
        }
    });
    let outcomes: Vec<Outcome> = futures::StreamExt::collect::<Vec<_>>(futures::StreamExt::buffered(
        futures::stream::iter(jobs),
        args.threads.max(1),
    ))
    .await
    .into_iter()
    .collect::<Result<_>>()?;
    bar.finish_and_clear();

    let on: Vec<&Outcome> = outcomes.iter().filter(|o| o.place == Place::OnMap).collect();
    let off: Vec<&Outcome> = outcomes.iter().filter(|o| o.place == Place::OffMap).collect();
    let on_errors: Vec<PoseError> = on.iter().filter_map(|o| o.error).collect();
    let wrong = on_errors.iter().filter(|e| e.is_wrong_planar()).count();
    let off_localised = off.iter().filter(|o| o.error.is_some()).count();
    let off_wrong = off.iter().filter_map(|o| o.error).filter(|e| e.is_wrong_planar()).count();
    let rr = |planar: bool| -> serde_json::Value {
        let r = recall(&on_errors, on.len(), planar);
        serde_json::Value::Object(THRESHOLDS.iter().zip(r).map(|((_, _, k), v)| (k.to_string(), json!(v))).collect())
    };
    let ms: Vec<f64> = outcomes.iter().map(|o| o.ms).collect();
    let ms_on: Vec<f64> = on.iter().map(|o| o.ms).collect();
    let missed: Vec<serde_json::Value> = on
        .iter()
        .filter(|o| o.error.is_none_or(|e| !e.within_planar(0.5, 5.0)))
        .map(|o| {
            json!({"frame": o.frame, "fix_error_m": o.fix_error_m, "reason": o.reason, "error": o.error,
                   "inliers": o.inliers, "stages": o.stages,
                   "log10_nfa": o.log10_nfa.is_finite().then_some(o.log10_nfa)})
        })
        .collect();
    let off_wrong_list: Vec<serde_json::Value> = off
        .iter()
        .filter(|o| o.error.is_some_and(|e| e.is_wrong_planar()))
        .map(|o| {
            json!({"frame": o.frame, "fix_error_m": o.fix_error_m, "error": o.error, "inliers": o.inliers,
                   "stages": o.stages, "log10_nfa": o.log10_nfa})
        })
        .collect();
    let widened_nfa: Vec<f64> = on.iter().filter(|o| o.error.is_some() && o.stages > 1).map(|o| o.log10_nfa).collect();
    let inliers: Vec<f64> = on.iter().filter(|o| o.error.is_some()).map(|o| f64::from(o.inliers)).collect();
    let stages: Vec<f64> = outcomes.iter().map(|o| f64::from(o.stages)).collect();
    let widened_ms: Vec<f64> = outcomes.iter().filter(|o| o.stages > 1).map(|o| o.ms).collect();
    let mut reasons: std::collections::BTreeMap<String, usize> = Default::default();
    for o in &on {
        if let Some(r) = &o.reason {
            *reasons.entry(reason_kind(r)).or_default() += 1;
        }
    }
    let rte: Vec<f64> = on_errors.iter().map(|e| e.rte_planar_m).collect();
    let dataset = args
        .dataset
        .file_name()
        .map_or_else(|| args.dataset.display().to_string(), |n| n.to_string_lossy().into_owned());
    let report = json!({
        "dataset": dataset,
        "map": kind.as_str(),
        "map_frames": map_frames.len(),
        "map_keyframes_uploaded": uploaded,
        "keyframe_spacing_m": (kind == MapKind::Keyframes).then_some(args.keyframe_spacing_m),
        "queries": outcomes.len(),
        "on_map": on.len(),
        "off_map": off.len(),
        "localised": on_errors.len(),
        "wrong_confident": wrong,
        "off_map_localised": off_localised,
        "off_map_wrong": off_wrong,
        "rr": {"3d": rr(false), "planar": rr(true)},
        "map_objects": map_objects,
        "landmarks_by_class": by_class,
        "map_bytes": map_bytes,
        "fusion_bytes": bytes.bookkeeping,
        "map_km": map_km,
        "map_bytes_per_km": map_bytes as f64 / map_km,
        "map_build_s": build_s,
        "ms_per_query_median": median(&ms),
        "ms_per_query_p99": percentile(&ms, 99.0),
        "ms_per_on_map_query_median": median(&ms_on),
        "on_map_not_localised_reasons": reasons,
        "on_map_missed_at_0.5m_5deg": missed,
        "off_map_wrong_answers": off_wrong_list,
        "on_map_inliers_median": if inliers.is_empty() { serde_json::Value::Null } else { json!(median(&inliers)) },
        "on_map_widened_log10_nfa": widened_nfa,
        "search_stages_mean": stages.iter().sum::<f64>() / stages.len().max(1) as f64,
        "widened_queries": widened_ms.len(),
        "ms_per_widened_query_median": if widened_ms.is_empty() { serde_json::Value::Null } else { json!(median(&widened_ms)) },
        "ms_per_widened_query_p99": if widened_ms.is_empty() { serde_json::Value::Null } else { json!(percentile(&widened_ms, 99.0)) },
        "rte_planar_m_median": if rte.is_empty() { serde_json::Value::Null } else { json!(median(&rte)) },
        "gps_sigma_m": args.gps_sigma_m,
        "fix_error_m": args.fix_error_m,
        "fix_outlier_rate": args.fix_outlier_rate,
        "attitude_sigma_deg": args.attitude_sigma_deg,
        "fix_heading_sigma_deg": args.fix_heading_sigma_deg,
        "on_map_fix_inconsistent": on.iter().filter(|o| o.fix_inconsistent).count(),
        "seed": args.seed,
    });
    let mut report = report;
    // How the world and the queries were changed (issue 30).
    for (k, v) in [
        ("query_window_m", json!(args.query_window_m)),
        ("odometry_drift_pct", json!(args.query_window_m.map(|_| args.odometry_drift_pct))),
        ("query_objects_median", json!(median(&query_objects))),
        ("query_bytes_median", json!(median(&query_bytes))),
        ("world_change", json!(args.world_change.as_ref().map(|_| world_change))),
        ("map_world_change", json!(args.map_world_change.as_ref().map(|_| map_world_change))),
    ] {
        report[k] = v;
    }
    // The operator's path the map came by (issue 24).
    for (k, v) in [
        ("upload_batch", json!(args.upload_batch)),
        ("upload_requests", json!(up.requests)),
        ("upload_keyframes_per_s", json!(uploaded as f64 / build_s.max(1e-9))),
        ("drives", json!(up.drives)),
        // The server's road length (each stretch once: drives of the same
        // streets count it once), and the map's bytes per km of it.
        ("served_mapped_km", json!(service.mapped_m()? / 1000.0)),
        ("map_bytes_per_mapped_km", json!(map_bytes as f64 * 1000.0 / service.mapped_m()?.max(1e-9))),
        ("map_digest", json!(format!("{:016x}", objloc_server::store::served_digest(store.as_ref())?))),
    ] {
        report[k] = v;
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    if let Some(p) = &args.queries_out {
        std::fs::write(p, queries_csv(&outcomes)).with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)? + "\n").with_context(|| p.display().to_string())?;
    }
    if let Some(p) = &args.plot {
        let truth: Vec<(f64, f64)> =
            outcomes.iter().filter(|o| o.place != Place::Between).map(|o| o.truth_xy).collect();
        let est: Vec<(f64, f64)> = outcomes.iter().filter_map(|o| o.estimate_xy).collect();
        let caption = format!("objloc eval-map: {} map of {dataset} and its queries", kind.as_str());
        let (label, points) = match kind {
            MapKind::Landmarks => ("map landmarks (served)", served_landmarks_xy(store.as_ref(), &tiles, &world)?),
            MapKind::Keyframes => ("map keyframes' positions", map_xy.clone()),
        };
        crate::plot::demo_map(p, &caption, label, &points, &truth, &est)?;
    }
    Ok(())
}

/// Served landmarks per class and their median spread (m), from the store's
/// bookkeeping: `{"pole": {"landmarks": 40, "spread_m_median": 0.05}, …}`.
fn landmarks_by_class(
    store: &dyn MapStore,
    tiles: &[objloc_server::store::TileStats],
    fusion: &objloc_core::landmark::FusionParams,
) -> Result<serde_json::Value> {
    let mut spreads: std::collections::BTreeMap<&'static str, Vec<f64>> = Default::default();
    for t in tiles {
        if let Some(book) = store.landmark_record(t.key, true)? {
            let all = objloc_core::landmark::decode_tile(&book, true)?;
            let mask = objloc_core::landmark::served_mask(&all, fusion);
            for (l, _) in all.iter().zip(mask).filter(|(_, served)| *served) {
                spreads.entry(l.class.name()).or_default().push(l.spread_m);
            }
        }
    }
    Ok(serde_json::Value::Object(
        spreads
            .into_iter()
            .map(|(k, v)| (k.to_string(), json!({"landmarks": v.len(), "spread_m_median": median(&v)})))
            .collect(),
    ))
}

/// `--queries-out`: a header and one row per query, in frame order.
fn queries_csv(outcomes: &[Outcome]) -> String {
    use std::fmt::Write as _;
    let mut s = String::from(
        "frame,place,localised,reason,rte_m,rre_deg,rte_planar_m,rre_yaw_deg,fix_error_m,fix_inconsistent,inliers,stages,log10_nfa,ms\n",
    );
    for o in outcomes {
        let place = match o.place {
            Place::OnMap => "on_map",
            Place::OffMap => "off_map",
            Place::Between => "between",
        };
        let e = o.error.map_or(",,,".to_string(), |e| {
            format!("{:.4},{:.4},{:.4},{:.4}", e.rte_3d_m, e.rre_3d_deg, e.rte_planar_m, e.rre_yaw_deg)
        });
        // A reason is prose (commas included): quoted, its quotes doubled (RFC 4180).
        let reason = o.reason.as_deref().map_or(String::new(), |r| format!("\"{}\"", r.replace('"', "\"\"")));
        let nfa = if o.log10_nfa.is_finite() { format!("{:.3}", o.log10_nfa) } else { String::new() };
        let _ = writeln!(
            s,
            "{},{place},{},{reason},{e},{:.2},{},{},{},{nfa},{:.3}",
            o.frame,
            o.error.is_some(),
            o.fix_error_m,
            o.fix_inconsistent,
            o.inliers,
            o.stages,
            o.ms
        );
    }
    s
}

/// A reason's kind: its text with every number replaced by `N`, so that
/// reasons of one kind count together.
fn reason_kind(reason: &str) -> String {
    let mut out = String::new();
    for c in reason.chars() {
        if c.is_ascii_digit() || (c == '.' && out.ends_with('N')) {
            if !out.ends_with('N') {
                out.push('N');
            }
        } else {
            out.push(c);
        }
    }
    out.replace("N.", "N")
}

/// The served landmarks' positions in the world frame.
fn served_landmarks_xy(
    store: &dyn MapStore,
    tiles: &[objloc_server::store::TileStats],
    world: &Enu,
) -> Result<Vec<(f64, f64)>> {
    let mut out = Vec::new();
    for t in tiles {
        if let Some(served) = store.landmark_record(t.key, false)? {
            for l in objloc_core::landmark::decode_tile(&served, false)? {
                let (lat, lon) = t.key.enu().to_geodetic(l.position.x, l.position.y);
                out.push(world.to_enu(lat, lon));
            }
        }
    }
    Ok(out)
}

/// A query's simulated fix (world east, north), from (seed, frame) alone:
/// truth + N(0, σ) per axis; or exactly `error_m` off in a random direction;
/// or, for an `outlier_rate` share of the frames, 15–80 m off. (`objloc bag`
/// gives its frames the same fixes.)
pub(crate) fn simulated_fix(
    seed: u64,
    frame: u32,
    truth: (f64, f64),
    sigma_m: f64,
    error_m: Option<f64>,
    outlier_rate: f64,
) -> (f64, f64) {
    use rand::Rng;
    let mut rng = frame_rng(seed, frame);
    let noise = (sigma_m * gaussian(&mut rng), sigma_m * gaussian(&mut rng));
    // Drawn whatever the flags, so a frame's draws never depend on them.
    let (outlier, outlier_m, bearing) = (
        rng.random::<f64>() < outlier_rate,
        rng.random_range(15.0..80.0),
        rng.random_range(0.0..std::f64::consts::TAU),
    );
    let off = if outlier { Some(outlier_m) } else { error_m };
    match off {
        Some(d) => (truth.0 + d * bearing.cos(), truth.1 + d * bearing.sin()),
        None => (truth.0 + noise.0, truth.1 + noise.1),
    }
}

/// A frame's own random stream of `seed`: its draws depend on (seed, frame)
/// alone, whatever else a run draws or in which order frames run.
fn frame_rng(seed: u64, frame: u32) -> rand_chacha::ChaCha8Rng {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(u64::from(frame));
    rng
}

/// The roll and pitch an IMU would give of a frame's world pose, each +
/// N(0, σ) degrees from (seed, frame) — a stream of its own, so the fix's
/// draws stay as they are.
fn imu_attitude(seed: u64, frame: u32, t_world_from_lidar: &Pose, sigma_deg: f64) -> Attitude {
    let mut rng = frame_rng(seed ^ 0x1a77_17de, frame);
    let (roll, pitch, _) = t_world_from_lidar.rotation.euler_angles();
    Attitude {
        roll_deg: roll.to_degrees() + sigma_deg * gaussian(&mut rng),
        pitch_deg: pitch.to_degrees() + sigma_deg * gaussian(&mut rng),
        sigma_deg: Some(sigma_deg),
    }
}

/// The compass heading a GNSS receiver would give of a frame's world pose
/// (its course over ground), + N(0, σ) degrees from (seed, frame) — a
/// stream of its own, so the fix's and the attitude's draws stay as they are.
fn fix_heading_deg(seed: u64, frame: u32, t_world_from_lidar: &Pose, sigma_deg: f64) -> f64 {
    let mut rng = frame_rng(seed ^ 0x4ead_1e55, frame);
    (heading_deg(t_world_from_lidar) + sigma_deg * gaussian(&mut rng)).rem_euclid(360.0)
}

/// Length of a trajectory, km.
fn trajectory_km(poses: &[Pose]) -> f64 {
    poses.windows(2).map(|w| (w[1].translation.vector - w[0].translation.vector).norm()).sum::<f64>() / 1000.0
}

/// The local map the vehicle of the last of `frames` builds from its drive's
/// frames within `window_m` of travel before it, with odometry drifting by
/// `drift_pct` (see `--odometry-drift-pct`; drawn from seed and the frame).
fn local_map(
    frames: &[PosedFrame],
    same_drive: impl Fn(u32) -> bool,
    window_m: f64,
    drift_pct: f64,
    seed: u64,
) -> LocalMap {
    let (latest_frame, t_world_from_latest, _) = frames[frames.len() - 1];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x6f64_6f6d ^ (u64::from(latest_frame) << 20));
    let direction = rand::Rng::random_range(&mut rng, 0.0..std::f64::consts::TAU);
    let turn = if rand::Rng::random_bool(&mut rng, 0.5) { 1.0 } else { -1.0 };
    // Back from the latest frame while the drive goes on and the travel fits.
    let mut window: Vec<(f64, &PosedFrame)> = vec![(0.0, &frames[frames.len() - 1])];
    let mut travelled = 0.0;
    for pair in frames.windows(2).rev() {
        if !same_drive(pair[0].0) {
            break;
        }
        travelled += (pair[1].1.translation.vector - pair[0].1.translation.vector).norm();
        if travelled > window_m {
            break;
        }
        window.push((travelled, &pair[0]));
    }
    let mut map = LocalMap::new(window_m).with_odometry_sigma_pct(drift_pct);
    let t_latest_from_world = t_world_from_latest.inverse();
    for (d, (_, t_world_from_scan, set)) in window.into_iter().rev() {
        let true_rel = t_latest_from_world * t_world_from_scan;
        let e = drift_pct / 100.0 * d;
        let error = Pose::from_parts(
            nalgebra::Translation3::new(e * direction.cos(), e * direction.sin(), 0.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, turn * (drift_pct / 100.0 * d).to_radians()),
        );
        // The odometry frame is the latest scan's: only relative poses matter.
        map.add(set, error * true_rel);
    }
    map
}

fn json_objects(set: &ObjectSet) -> ObjectsPayload {
    ObjectsPayload::Json(
        set.objects
            .iter()
            .map(|o| JsonObject {
                x: f64::from(o.position_m[0]),
                y: f64::from(o.position_m[1]),
                z: f64::from(o.position_m[2]),
                class: o.class.id(),
            })
            .collect(),
    )
}

/// The write token of eval-map's own loopback server.
const UPLOAD_TOKEN: &str = "eval-map-upload";

/// Serves `service` on loopback ports; returns its gRPC URL, the stop
/// signal and the server's task.
async fn serve_loopback(
    service: Arc<Service>,
) -> Result<(String, tokio::sync::oneshot::Sender<()>, tokio::task::JoinHandle<Result<()>>)> {
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let http = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let url = format!("http://{}", grpc.local_addr()?);
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(objloc_server::run(grpc, http, service, async move {
        let _ = stopped.await;
    }));
    Ok((url, stop, server))
}

/// A map frame as an upload keyframe of `drive`: its world pose as WGS84 +
/// ENU rotation, its objects in the compact codec (what `objloc upload` sends).
fn keyframe(
    drive: &str,
    frame: u32,
    t_world_from_lidar: &Pose,
    set: &ObjectSet,
    world: &Enu,
) -> Result<KeyframeUpload> {
    let objects = encode(set, Codec::Compact(CompactParams::default()))
        .with_context(|| format!("frame {frame}: encoding its objects"))?;
    Ok(KeyframeUpload::at_pose(drive, u64::from(frame), objects, t_world_from_lidar, world))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fix_heading_is_the_pose_s_compass_heading_with_its_noise() {
        use nalgebra::{Translation3, UnitQuaternion};
        // x axis (forward) pointing north-east: compass 45°.
        let pose = Pose::from_parts(
            Translation3::new(1.0, 2.0, 0.0),
            UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_4),
        );
        assert!((fix_heading_deg(7, 3600, &pose, 0.0) - 45.0).abs() < 1e-9);
        // Drawn from (seed, frame) alone: the same twice, another per frame.
        assert_eq!(fix_heading_deg(7, 3600, &pose, 10.0), fix_heading_deg(7, 3600, &pose, 10.0));
        let errors: Vec<f64> = (0..2000).map(|f| fix_heading_deg(7, f, &pose, 10.0) - 45.0).collect();
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        let sd = (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errors.len() as f64).sqrt();
        assert!(mean.abs() < 1.0 && (sd - 10.0).abs() < 1.0, "mean {mean:.2}°, σ {sd:.2}°");
        // Kept in [0, 360) across north.
        let north = Pose::identity() * UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert!((0..200).all(|f| (0.0..360.0).contains(&fix_heading_deg(1, f, &north, 10.0))));
    }

    #[test]
    fn ranges_parse_and_bad_ones_are_named() {
        assert_eq!(parse_ranges("628-1424,3578-4396").unwrap(), vec![(628, 1424), (3578, 4396)]);
        assert_eq!(parse_ranges("7").unwrap(), vec![(7, 7)]);
        assert!(parse_ranges("9-3").unwrap_err().to_string().contains("9 > 3"));
        assert!(parse_ranges("a-3").is_err());
    }

    #[test]
    fn the_queries_csv_has_a_row_per_query_and_quotes_the_reasons() {
        let answered = Outcome {
            frame: 3600,
            truth_xy: (1.0, 2.0),
            place: Place::OnMap,
            error: Some(PoseError { rte_3d_m: 0.2, rre_3d_deg: 0.5, rte_planar_m: 0.1, rre_yaw_deg: 0.25 }),
            estimate_xy: Some((1.1, 2.0)),
            fix_error_m: 2.5,
            reason: None,
            fix_inconsistent: false,
            inliers: 14,
            stages: 1,
            log10_nfa: -7.25,
            ms: 0.8,
        };
        let refused = Outcome {
            frame: 3814,
            error: None,
            estimate_xy: None,
            reason: Some("support could be \"chance\" (searched 2 stages, up to 134 m)".into()),
            log10_nfa: f64::INFINITY,
            place: Place::OffMap,
            ..answered
        };
        let csv = queries_csv(&[answered, refused]);
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows.len(), 3);
        let columns = rows[0].split(',').count();
        assert_eq!(columns, 14);
        assert_eq!(rows[1], "3600,on_map,true,,0.2000,0.5000,0.1000,0.2500,2.50,false,14,1,-7.250,0.800");
        assert_eq!(
            rows[2],
            "3814,off_map,false,\"support could be \"\"chance\"\" (searched 2 stages, up to 134 m)\",,,,,2.50,false,14,1,,0.800"
        );
    }
}
