//! `objloc map build` and `objloc upload`: an operator's map, from a dataset
//! folder and its poses to keyframes on a server.
//!
//! A map file is JSON lines, one keyframe a line, in the shape of the HTTP
//! upload (`POST /v1/keyframes`): `{"drive", "id", "lat", "lon",
//! "height_m", "q_wxyz", "objects": [{"x", "y", "z", "class"}]}`. A build is
//! one drive: its name is the dataset's, the frame range and a hash of what
//! was built (the same build names the same drive; another, another), or
//! `--drive`. Uploads are resumable per server: acknowledged keyframes are
//! appended to `MAP.acked` with the server's map id
//! (`objloc_client::upload`), and ended drives are fused by the server.

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use objloc_client::ObjlocClient;
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_core::extract::ExtractParams;
use objloc_core::geo::Enu;
use objloc_core::io::{kitti_enu_from_lidar, read_calib_tr, read_poses, Dataset};
use objloc_core::{Class, Object, ObjectSet};
use objloc_proto::v1 as pb;
use serde::{Deserialize, Serialize};

/// One object of a map file.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapObject {
    x: f32,
    y: f32,
    z: f32,
    class: u16,
}

/// One keyframe of a map file.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapKeyframe {
    /// The drive (absent in files from before drives: the unnamed one).
    #[serde(default)]
    drive: String,
    id: u64,
    lat: f64,
    lon: f64,
    height_m: f64,
    q_wxyz: [f64; 4],
    /// Extraction-parameter fingerprint (16 hex digits), when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    extraction_fingerprint: Option<String>,
    objects: Vec<MapObject>,
}

/// Arguments of `objloc map demo`.
#[derive(clap::Args)]
pub struct DemoArgs {
    /// The map file to write (one keyframe per line, as `map build` writes).
    #[arg(short = 'o', long, default_value = "demo-map.jsonl")]
    out: PathBuf,
    /// Also write the demo's queries here: one `POST /v1/localize` JSON body
    /// per line, the fix at the true position with `accuracy_m` 10.
    #[arg(long)]
    queries: Option<PathBuf>,
}

fn map_objects(set: &ObjectSet) -> Vec<MapObject> {
    set.objects
        .iter()
        .map(|o| MapObject { x: o.position_m[0], y: o.position_m[1], z: o.position_m[2], class: o.class.id() })
        .collect()
}

/// `objloc map demo`.
///
/// # Errors
/// A file that cannot be written.
pub fn demo(args: DemoArgs) -> Result<()> {
    let demo = objloc_demo::Demo::load();
    let mut out = std::io::BufWriter::new(
        std::fs::File::create(&args.out).with_context(|| format!("creating {}", args.out.display()))?,
    );
    let keyframes = demo.keyframes();
    for k in &keyframes {
        let set = objloc_core::codec::decode(&k.objects).context("the bundled demo keyframe")?;
        let line = MapKeyframe {
            drive: k.drive.clone(),
            id: k.id,
            lat: k.lat,
            lon: k.lon,
            height_m: k.height_m,
            q_wxyz: k.q_wxyz,
            extraction_fingerprint: k.extraction_fingerprint.map(|f| format!("{f:016x}")),
            objects: map_objects(&set),
        };
        serde_json::to_writer(&mut out, &line)?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    println!("{} demo keyframes → {}", keyframes.len(), args.out.display());
    if let Some(path) = &args.queries {
        let mut q = std::io::BufWriter::new(
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
        );
        for (i, query) in demo.queries.iter().enumerate() {
            let body = serde_json::json!({
                "lat": query.lat, "lon": query.lon, "accuracy_m": 10.0,
                "request_id": format!("demo-{i}-frame-{}", query.frame),
                "objects": map_objects(&query.objects),
            });
            serde_json::to_writer(&mut q, &body)?;
            q.write_all(b"\n")?;
        }
        q.flush()?;
        println!("{} demo queries → {}", demo.queries.len(), path.display());
    }
    Ok(())
}

/// Arguments of `objloc map build`.
#[derive(clap::Args)]
pub struct BuildArgs {
    /// Dataset folder (frames/NNNNNN.csv).
    #[arg(long)]
    dataset: PathBuf,
    /// KITTI poses file (cam0, one line per frame); with `--calib`. Without
    /// both, the dataset's own `poses.csv` (LiDAR to world, DESIGN.md).
    #[arg(long, requires = "calib")]
    poses: Option<PathBuf>,
    /// KITTI calibration with the velodyne→cam0 `Tr` line.
    #[arg(long, requires = "poses")]
    calib: Option<PathBuf>,
    /// Key of the `Tr_<key>:` line in a shared calibration file (plain `Tr:` when absent).
    #[arg(long)]
    calib_key: Option<String>,
    /// WGS84 "LAT,LON" of frame 0's LiDAR; frame 0's forward is taken as north.
    #[arg(long)]
    origin: String,
    /// Keep one keyframe per this much travel, metres.
    #[arg(long, default_value_t = 2.0)]
    min_spacing_m: f64,
    /// Output map file.
    #[arg(short = 'o', long, default_value = "map.jsonl")]
    output: PathBuf,
    /// The drive the keyframes name (letters, digits, . _ - :). Default:
    /// `<dataset folder>-<first frame>-<last frame>-<hash of the build>`.
    #[arg(long)]
    drive: Option<String>,
    /// Fuse the frames offline into a landmark map (every frame, the
    /// server's fusion) and write its landmarks instead of keyframes:
    /// JSON lines `{"lat", "lon", "height_m", "class", "observations",
    /// "spread_m", "served"}`, with the map's bytes per km printed. To serve
    /// one, upload the keyframes (built without this flag, `--min-spacing-m 0`)
    /// to a server started with `--map-kind landmarks`: it fuses the same way.
    #[arg(long)]
    landmarks: bool,
    /// Fingerprint (16 hex digits, as `objloc extract` prints it) of the
    /// extraction parameters that made the frames; recorded in the map so the
    /// server refuses queries extracted differently. Unknown when absent.
    #[arg(long)]
    extraction_fingerprint: Option<String>,
}

/// Runs `objloc map build`.
pub fn build(args: BuildArgs) -> Result<()> {
    let (lat0, lon0) = crate::localize::parse_lat_lon(&args.origin)?;
    let origin = Enu { lat0, lon0 };
    let frames = Dataset::read_all_frames(&args.dataset)?;
    let poses = world_poses(&args, &frames)?;
    let mut out = std::io::BufWriter::new(
        std::fs::File::create(&args.output).with_context(|| format!("creating {}", args.output.display()))?,
    );
    if args.landmarks {
        return build_landmarks(&args, &origin, &poses, &frames, &mut out);
    }
    let mut kept: Vec<MapKeyframe> = Vec::new();
    let mut last: Option<nalgebra::Vector3<f64>> = None;
    for (frame, set) in &frames {
        let t = poses[frame];
        let pos = t.translation.vector;
        if last.is_some_and(|l| (l - pos).xy().norm() < args.min_spacing_m) {
            continue;
        }
        last = Some(pos);
        let (lat, lon) = origin.to_geodetic(pos.x, pos.y);
        let q = t.rotation.quaternion();
        kept.push(MapKeyframe {
            drive: String::new(),
            id: u64::from(*frame),
            lat,
            lon,
            height_m: pos.z,
            q_wxyz: [q.w, q.i, q.j, q.k],
            extraction_fingerprint: args.extraction_fingerprint.clone(),
            objects: map_objects(set),
        });
    }
    let drive = match &args.drive {
        Some(d) => d.clone(),
        None => default_drive(&args.dataset, &kept)?,
    };
    for k in &mut kept {
        k.drive.clone_from(&drive);
        serde_json::to_writer(&mut out, &*k)?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    println!(
        "{} keyframes of {} frames (one per {} m), drive {drive} → {}",
        kept.len(),
        frames.len(),
        args.min_spacing_m,
        args.output.display()
    );
    Ok(())
}

/// A build's drive name: the dataset folder's name, the frame range, and a
/// hash of the keyframes (positions, objects): the same build names the same
/// drive, a build of other frames or poses another.
fn default_drive(dataset: &Path, keyframes: &[MapKeyframe]) -> Result<String> {
    let stem: String = dataset
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') { c } else { '_' })
        .take(32)
        .collect();
    let mut bytes = Vec::new();
    for k in keyframes {
        serde_json::to_writer(&mut bytes, k)?;
    }
    let hash = objloc_core::hash::fnv1a64(&bytes);
    let (first, last) = (keyframes.first().map_or(0, |k| k.id), keyframes.last().map_or(0, |k| k.id));
    Ok(format!("{}-{first}-{last}-{:08x}", if stem.is_empty() { "drive" } else { &stem }, hash >> 32))
}

/// Each frame's LiDAR pose in the local ENU frame at `--origin`: from KITTI
/// poses and calibration, or the dataset's `poses.csv` (its world frame taken
/// as that ENU frame).
fn world_poses(
    args: &BuildArgs,
    frames: &std::collections::BTreeMap<u32, ObjectSet>,
) -> Result<std::collections::BTreeMap<u32, nalgebra::Isometry3<f64>>> {
    let mut out = std::collections::BTreeMap::new();
    if let (Some(poses_path), Some(calib)) = (&args.poses, &args.calib) {
        let poses = read_poses(poses_path)?;
        let tr = read_calib_tr(calib, args.calib_key.as_deref())?;
        for frame in frames.keys() {
            let p = poses
                .get(*frame as usize)
                .with_context(|| format!("frame {frame}: no line {} in {}", frame + 1, poses_path.display()))?;
            out.insert(*frame, kitti_enu_from_lidar(p, &tr));
        }
    } else {
        let path = args.dataset.join("poses.csv");
        let poses = objloc_core::io::read_poses_csv(&path)
            .with_context(|| format!("no --poses/--calib given, and {} does not read", path.display()))?;
        for frame in frames.keys() {
            let p = poses.get(frame).with_context(|| format!("frame {frame}: not in {}", path.display()))?;
            out.insert(*frame, *p);
        }
    }
    Ok(out)
}

/// One landmark of a `map build --landmarks` file.
#[derive(Serialize)]
struct MapLandmark {
    lat: f64,
    lon: f64,
    height_m: f64,
    class: u16,
    observations: u32,
    spread_m: f64,
    served: bool,
}

/// `objloc map build --landmarks`: the server's fusion and served-map rule,
/// offline, over every frame (one pass).
fn build_landmarks(
    args: &BuildArgs,
    origin: &Enu,
    poses: &std::collections::BTreeMap<u32, nalgebra::Isometry3<f64>>,
    frames: &std::collections::BTreeMap<u32, ObjectSet>,
    out: &mut impl std::io::Write,
) -> Result<()> {
    use objloc_core::geo::TileKey;
    use objloc_core::landmark::{encode_tile, fuse_pass, served_mask, FusionParams, PosedFrame};
    let params = FusionParams::default();
    let mut posed = Vec::new();
    for (frame, set) in frames {
        posed.push(PosedFrame { t_map_from_frame: poses[frame], objects: set });
    }
    let mut landmarks = Vec::new();
    let report = fuse_pass(&mut landmarks, &posed, 1, &params);
    // Road length as the server measures it (each stretch once).
    let track: Vec<(u64, f64, f64)> = posed
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let p = f.t_map_from_frame.translation.vector;
            let (lat, lon) = origin.to_geodetic(p.x, p.y);
            (i as u64, lat, lon)
        })
        .collect();
    let km = objloc_core::coverage::added_length_m(&[], &track) / 1000.0;
    // Grouped by tile and served as the server does (positions in the tile's frame).
    let mut tiles: std::collections::BTreeMap<TileKey, Vec<objloc_core::landmark::Landmark>> = Default::default();
    for l in landmarks {
        let (lat, lon) = origin.to_geodetic(l.position.x, l.position.y);
        let tile = TileKey::of(lat, lon);
        let (e, n) = tile.enu().to_enu(lat, lon);
        tiles
            .entry(tile)
            .or_default()
            .push(objloc_core::landmark::Landmark { position: nalgebra::Point3::new(e, n, l.position.z), ..l });
    }
    let (mut served_n, mut bytes) = (0usize, 0usize);
    for (tile, ls) in &tiles {
        let mask = served_mask(ls, &params);
        let (served, _) = encode_tile(ls, &mask);
        bytes += tile.to_bytes().len() + served.len();
        for (l, serve) in ls.iter().zip(&mask) {
            let (lat, lon) = tile.enu().to_geodetic(l.position.x, l.position.y);
            let rec = MapLandmark {
                lat,
                lon,
                height_m: l.position.z,
                class: l.class.id(),
                observations: l.observations,
                spread_m: l.spread_m,
                served: *serve,
            };
            serde_json::to_writer(&mut *out, &rec)?;
            out.write_all(b"\n")?;
            served_n += usize::from(*serve);
        }
    }
    out.flush()?;
    println!(
        "{} frames, {} observations → {served_n} landmarks served ({} transient tracks dropped) in {} tiles: {bytes} B, {:.0} B per km over {km:.2} km → {}",
        frames.len(),
        report.observations,
        report.transient,
        tiles.len(),
        bytes as f64 / km.max(1e-9),
        args.output.display()
    );
    Ok(())
}

/// Arguments of `objloc upload`.
#[derive(clap::Args)]
pub struct UploadArgs {
    /// gRPC endpoint.
    #[arg(long)]
    server: String,
    /// Write token.
    #[arg(long, env = "OBJLOC_TOKEN")]
    token: String,
    /// Map file from `objloc map build`.
    map: PathBuf,
    /// Keyframes per request.
    #[arg(long, default_value_t = DEFAULT_UPLOAD_BATCH)]
    batch: usize,
    /// The drive of keyframes whose line names none (files from before
    /// drives); without it they are the unnamed drive, fused request by
    /// request.
    #[arg(long)]
    drive: Option<String>,
}

/// `objloc upload`'s keyframes per request (and `eval-map`'s, by default).
pub const DEFAULT_UPLOAD_BATCH: usize = 50;

fn acked_path(map: &Path) -> PathBuf {
    let mut p = map.as_os_str().to_owned();
    p.push(".acked");
    PathBuf::from(p)
}

/// Runs `objloc upload`.
pub fn upload(args: UploadArgs) -> Result<()> {
    if args.batch == 0 {
        bail!("--batch must be ≥ 1");
    }
    let text = std::fs::read_to_string(&args.map).with_context(|| format!("reading {}", args.map.display()))?;
    let mut messages = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let mut k: MapKeyframe =
            serde_json::from_str(line).with_context(|| format!("{} line {}", args.map.display(), i + 1))?;
        if k.drive.is_empty() {
            k.drive = args.drive.clone().unwrap_or_default();
        }
        messages.push(keyframe_message(&k)?);
    }
    let unnamed = messages.iter().filter(|k| k.drive.is_empty()).count();
    if unnamed > 0 {
        eprintln!(
            "warning: {unnamed} keyframes name no drive: a landmark map fuses each request of them on its own, so \
             the map depends on --batch (rebuild with `objloc map build`, or pass --drive NAME)"
        );
    }
    let acked_file = acked_path(&args.map);
    let mut log = objloc_client::upload::AckLog::open(&acked_file)
        .with_context(|| format!("reading {}", acked_file.display()))?;
    if log.legacy_lines > 0 {
        eprintln!(
            "note: {} lines of {} are from before per-map acknowledgements and are ignored (a server that holds \
             those keyframes answers them unchanged)",
            log.legacy_lines,
            acked_file.display()
        );
    }
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let mut client =
            ObjlocClient::connect(&args.server, Duration::from_secs(30)).await?.with_token(args.token.clone());
        let bar = ProgressBar::new(messages.len() as u64);
        bar.set_style(
            ProgressStyle::with_template("upload [{bar:40}] {pos}/{len} keyframes, {eta} left")
                .expect("static template"),
        );
        let started = std::time::Instant::now();
        let r = objloc_client::upload::upload_drives(&mut client, &messages, args.batch, &mut log, |n| {
            bar.inc(n as u64);
        })
        .await?;
        bar.finish_and_clear();
        println!(
            "uploaded {} keyframes in {} requests ({:.1} s) to map {}: {} stored, {} unchanged, {} fused ({} \
             acknowledged by this map before); drives {}: {}",
            r.sent,
            r.requests,
            started.elapsed().as_secs_f64(),
            if r.map_id.is_empty() { "(new)" } else { &r.map_id },
            r.stored,
            r.unchanged,
            r.fused,
            r.already_acknowledged,
            if r.ended { "ended" } else { "left open" },
            r.drives.join(", ")
        );
        if !r.conflicts.is_empty() {
            for c in &r.conflicts {
                eprintln!("conflict: {c}");
            }
            bail!(
                "{} of {} requests were refused as conflicts (nothing of them was written); the drives were left \
                 open and end after the server's drive_quiet_s",
                r.conflicts.len(),
                r.requests
            );
        }
        anyhow::Ok(())
    })
}

/// A map file's keyframe as an upload message.
fn keyframe_message(k: &MapKeyframe) -> Result<pb::Keyframe> {
    let mut objects = Vec::with_capacity(k.objects.len());
    for (j, o) in k.objects.iter().enumerate() {
        let class = Class::from_raw_label(o.class)
            .with_context(|| format!("keyframe {}: object {j}: unknown class {}", k.id, o.class))?;
        objects.push(Object { position_m: [o.x, o.y, o.z], class });
    }
    let payload = encode(&ObjectSet::new(objects), Codec::Compact(CompactParams::default()))
        .with_context(|| format!("keyframe {}", k.id))?;
    let [qw, qx, qy, qz] = k.q_wxyz;
    Ok(pb::Keyframe {
        drive: k.drive.clone(),
        id: k.id,
        objects: Some(pb::ObjectSet { payload: payload.into() }),
        lat: k.lat,
        lon: k.lon,
        height_m: k.height_m,
        qw,
        qx,
        qy,
        qz,
        extraction_fingerprint: k
            .extraction_fingerprint
            .as_deref()
            .map(ExtractParams::parse_fingerprint)
            .transpose()
            .map_err(|e| anyhow::anyhow!("keyframe {}: {e}", k.id))?,
    })
}

/// Arguments of `objloc stats`.
#[derive(clap::Args)]
pub struct StatsArgs {
    /// gRPC endpoint.
    #[arg(long)]
    server: String,
    /// Read token (servers that require one for reads).
    #[arg(long, env = "OBJLOC_TOKEN")]
    token: Option<String>,
}

/// Runs `objloc stats`: the server's `Stats`, as JSON on stdout.
pub fn stats(args: StatsArgs) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let s = rt.block_on(async {
        let mut client = ObjlocClient::connect(&args.server, Duration::from_secs(30)).await?;
        if let Some(t) = &args.token {
            client = client.with_token(t.clone());
        }
        anyhow::Ok(client.stats().await?)
    })?;
    let v = serde_json::json!({
        "map_kind": s.map_kind, "map_id": s.map_id, "map_digest": s.map_digest, "tiles": s.tiles,
        "keyframes": s.keyframes, "landmarks": s.landmarks, "mapped_km": s.mapped_km, "map_bytes": s.map_bytes,
        "map_bytes_per_km": s.map_bytes_per_km, "bookkeeping_bytes": s.bookkeeping_bytes, "drives": s.drives,
        "open_drives": s.open_drives, "staged_keyframes": s.staged_keyframes,
        "label_set_version": s.label_set_version, "extraction_fingerprint": s.extraction_fingerprint,
    });
    println!("{}", serde_json::to_string_pretty(&v)?);
    Ok(())
}
