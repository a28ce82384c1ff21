//! `objloc replay`: a ROS 2 recording (MCAP) localised scan by scan against
//! a server, as the vehicle would have been — over gRPC with objloc-client,
//! single scans or the road just driven (`--window-m`, with the bag's
//! odometry) — and written back out: the input's messages, a
//! `PoseWithCovarianceStamped` per answer, every answer with its reason
//! (`objloc.Answer`), and Foxglove's scene and fix messages to see the drive.
//! A summary on stdout and in JSON (DESIGN.md).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use objloc_client::{ClientError, LocalMap, ObjlocClient};
use objloc_core::class::Permanence;
use objloc_core::extract::{extract_objects, ExtractParams};
use objloc_core::geo::{Enu, TileKey};
use objloc_core::io::{parse_labels, pose_from_row_major, Scan};
use objloc_core::metrics::{percentile, pose_error};
use objloc_core::{Class, Object, ObjectSet, Pose};
use objloc_proto::v1 as pb;
use serde_json::json;

use crate::ros2::msgs::{self, datatype, Fixed, Header, NavSatFix, PointCloud2};
use crate::ros2::{foxglove, topics, BagWriter};
use crate::LabelFormatArg;

/// Arguments of `objloc replay`.
#[derive(clap::Args)]
pub struct Args {
    /// The recording to replay (ROS 2 MCAP; read whole into memory).
    #[arg(long)]
    mcap: PathBuf,
    /// The server's gRPC endpoint.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    /// The MCAP to write: the input's messages and the answers.
    #[arg(long)]
    out: PathBuf,
    /// Write the summary as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Labelled scans to extract objects from (PointCloud2 with x, y, z and
    /// a label field). Default: the objects topic when the bag has it, else
    /// this topic's default.
    #[arg(long)]
    scan_topic: Option<String>,
    /// The label field of the scans (SemanticKITTI ids, or 0–18 training ids).
    #[arg(long, default_value = "label")]
    labels_field: String,
    /// How the label values are read.
    #[arg(long, value_enum, default_value = "auto")]
    label_format: LabelFormatArg,
    /// Object sets already extracted (PointCloud2: a point per object, x y z and `class`).
    #[arg(long, default_value = topics::OBJECTS)]
    objects_topic: String,
    /// GNSS fixes (sensor_msgs/msg/NavSatFix); each scan is sent with the latest.
    #[arg(long, default_value = topics::FIX)]
    fix_topic: String,
    /// Odometry (nav_msgs/msg/Odometry), for windows.
    #[arg(long, default_value = topics::ODOMETRY)]
    odometry_topic: String,
    /// Ground truth (geometry_msgs/msg/PoseStamped in the bag's `map`
    /// frame, as `objloc bag` writes it): answers are scored when present.
    #[arg(long, default_value = topics::GROUND_TRUTH)]
    truth_topic: String,
    /// Send the last this-many metres of scans as one local map (0: single scans).
    #[arg(long, default_value_t = 0.0)]
    window_m: f64,
    /// The odometry's error the window states, % of distance.
    #[arg(long, default_value_t = 1.0)]
    odometry_sigma_pct: f64,
    /// Token (for a server that requires one for reads).
    #[arg(long, env = "OBJLOC_TOKEN")]
    token: Option<String>,
    /// Codec of the query sets.
    #[arg(long, value_enum, default_value = "compact")]
    codec: crate::localize::CodecArg,
}

/// What the replay reads of one message.
enum Input {
    Cloud(PointCloud2),
    Fix(NavSatFix),
    Odometry(Pose),
    Truth(Pose),
    Other,
}

/// The channels' roles: which topic is what.
struct Roles {
    cloud: String,
    /// The cloud topic holds labelled scans (else object sets).
    scans: bool,
    fix: String,
    odometry: String,
    truth: String,
}

/// Where each scan ended.
#[derive(Default)]
struct Tally {
    scans: usize,
    localised: usize,
    reasons: BTreeMap<String, usize>,
    errors: BTreeMap<String, usize>,
    skipped: BTreeMap<String, usize>,
    bytes: Vec<f64>,
    latency_ms: Vec<f64>,
    objects: Vec<f64>,
    scored: usize,
    wrong: usize,
    within_0_5m_5deg: usize,
}

/// Runs `objloc replay`.
pub fn run(args: Args) -> Result<()> {
    if !(args.window_m.is_finite() && args.window_m >= 0.0) {
        bail!("--window-m {}: metres ≥ 0 (0: single scans)", args.window_m);
    }
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(replay(args))
}

/// What a bag says of one topic: its schema and its messages' encoding
/// (read to check the topic's type, and copied to the output).
struct ChannelInfo {
    schema_name: String,
    schema_encoding: String,
    schema_data: Vec<u8>,
    message_encoding: String,
}

impl ChannelInfo {
    fn of(ch: &mcap::Channel<'_>) -> ChannelInfo {
        let (schema_name, schema_encoding, schema_data) =
            ch.schema.as_ref().map_or_else(Default::default, |s| (s.name.clone(), s.encoding.clone(), s.data.to_vec()));
        ChannelInfo { schema_name, schema_encoding, schema_data, message_encoding: ch.message_encoding.clone() }
    }
}

/// Checks that `topic`, when the bag has it, carries `schema` in CDR.
fn check_type(channels: &BTreeMap<String, ChannelInfo>, topic: &str, schema: &str) -> Result<()> {
    if let Some(c) = channels.get(topic) {
        let (name, encoding) = (&c.schema_name, &c.message_encoding);
        let short = schema.replace("/msg/", "/");
        if (name != schema && *name != short) || encoding != "cdr" {
            bail!("{topic} carries {name} in {encoding:?}; objloc replay reads {schema} in CDR there");
        }
    }
    Ok(())
}

fn roles(args: &Args, channels: &BTreeMap<String, ChannelInfo>) -> Result<Roles> {
    let (cloud, scans) = match &args.scan_topic {
        Some(t) => (t.clone(), true),
        None if channels.contains_key(&args.objects_topic) => (args.objects_topic.clone(), false),
        None => (topics::SCAN.to_string(), true),
    };
    if !channels.contains_key(&cloud) {
        let have: Vec<String> = channels.iter().map(|(t, c)| format!("{t} ({})", c.schema_name)).collect();
        bail!(
            "the bag has no {cloud} (nor {}): name the scans with --scan-topic or the object sets with --objects-topic; it has {}",
            args.objects_topic,
            have.join(", ")
        );
    }
    if !channels.contains_key(&args.fix_topic) {
        bail!("the bag has no {} (sensor_msgs/msg/NavSatFix): name the fixes with --fix-topic", args.fix_topic);
    }
    if args.window_m > 0.0 && !channels.contains_key(&args.odometry_topic) {
        bail!("--window-m needs odometry: the bag has no {} (name it with --odometry-topic)", args.odometry_topic);
    }
    check_type(channels, &cloud, "sensor_msgs/msg/PointCloud2")?;
    check_type(channels, &args.fix_topic, "sensor_msgs/msg/NavSatFix")?;
    check_type(channels, &args.odometry_topic, "nav_msgs/msg/Odometry")?;
    check_type(channels, &args.truth_topic, "geometry_msgs/msg/PoseStamped")?;
    Ok(Roles {
        cloud,
        scans,
        fix: args.fix_topic.clone(),
        odometry: args.odometry_topic.clone(),
        truth: args.truth_topic.clone(),
    })
}

fn read(roles: &Roles, topic: &str, data: &[u8]) -> Result<Input> {
    let context = || format!("a message on {topic} does not decode");
    Ok(if topic == roles.cloud {
        Input::Cloud(msgs::from_cdr(data).with_context(context)?)
    } else if topic == roles.fix {
        Input::Fix(msgs::from_cdr(data).with_context(context)?)
    } else if topic == roles.odometry {
        let o: msgs::Odometry = msgs::from_cdr(data).with_context(context)?;
        Input::Odometry(o.pose.pose.to_isometry().map_err(anyhow::Error::msg).with_context(context)?)
    } else if topic == roles.truth {
        let p: msgs::PoseStamped = msgs::from_cdr(data).with_context(context)?;
        Input::Truth(p.pose.to_isometry().map_err(anyhow::Error::msg).with_context(context)?)
    } else {
        Input::Other
    })
}

/// A reader of one numeric field of a cloud's points.
struct FieldReader {
    offset: usize,
    datatype: u8,
    big_endian: bool,
}

impl FieldReader {
    fn of(cloud: &PointCloud2, name: &str) -> Result<FieldReader> {
        let f = cloud.fields.iter().find(|f| f.name.0 == name).with_context(|| {
            let names: Vec<&str> = cloud.fields.iter().map(|f| f.name.0.as_str()).collect();
            format!("the cloud has no field {name:?} (it has {names:?})")
        })?;
        let size = match f.datatype {
            datatype::INT8 | datatype::UINT8 => 1,
            datatype::INT16 | datatype::UINT16 => 2,
            datatype::INT32 | datatype::UINT32 | datatype::FLOAT32 => 4,
            datatype::FLOAT64 => 8,
            other => bail!("field {name:?}: unknown PointField datatype {other}"),
        };
        if f.offset as usize + size > cloud.point_step as usize {
            bail!("field {name:?} ends past the point step {}", cloud.point_step);
        }
        Ok(FieldReader { offset: f.offset as usize, datatype: f.datatype, big_endian: cloud.is_bigendian })
    }

    fn get(&self, point: &[u8]) -> f64 {
        let b = &point[self.offset..];
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().expect("checked against the point step");
                if self.big_endian {
                    <$t>::from_be_bytes(a) as f64
                } else {
                    <$t>::from_le_bytes(a) as f64
                }
            }};
        }
        match self.datatype {
            datatype::INT8 => num!(i8, 1),
            datatype::UINT8 => num!(u8, 1),
            datatype::INT16 => num!(i16, 2),
            datatype::UINT16 => num!(u16, 2),
            datatype::INT32 => num!(i32, 4),
            datatype::UINT32 => num!(u32, 4),
            datatype::FLOAT32 => num!(f32, 4),
            _ => num!(f64, 8),
        }
    }
}

/// The points of a cloud, each as its bytes (rows and columns, checked against the data).
fn points(cloud: &PointCloud2) -> Result<Vec<&[u8]>> {
    let (w, h, step, row) =
        (cloud.width as usize, cloud.height as usize, cloud.point_step as usize, cloud.row_step as usize);
    if step == 0
        || w.checked_mul(step).is_none_or(|n| n > row)
        || row.checked_mul(h).is_none_or(|n| n > cloud.data.0.len())
    {
        bail!("cloud {w}×{h}, point step {step}, row step {row} does not fit its {} bytes of data", cloud.data.0.len());
    }
    Ok((0..h).flat_map(|r| (0..w).map(move |c| r * row + c * step)).map(|o| &cloud.data.0[o..o + step]).collect())
}

/// A cloud of object centroids (x, y, z, class) as an object set.
fn objects_of(cloud: &PointCloud2) -> Result<ObjectSet> {
    let [x, y, z, class] = ["x", "y", "z", "class"].map(|n| FieldReader::of(cloud, n));
    let (x, y, z, class) = (x?, y?, z?, class?);
    let mut objects = Vec::new();
    for (i, p) in points(cloud)?.into_iter().enumerate() {
        let id = class.get(p);
        let class = u16::try_from(id as i64)
            .ok()
            .and_then(Class::from_id)
            .with_context(|| format!("object {i}: class {id} is not a SemanticKITTI id of the label set"))?;
        objects.push(Object { position_m: [x.get(p) as f32, y.get(p) as f32, z.get(p) as f32], class });
    }
    Ok(ObjectSet::new(objects))
}

/// A labelled scan's objects, extracted with the defaults (as `objloc extract`).
fn extract_cloud(cloud: &PointCloud2, labels_field: &str, format: LabelFormatArg) -> Result<ObjectSet> {
    let [x, y, z, label] = ["x", "y", "z", labels_field].map(|n| FieldReader::of(cloud, n));
    let (x, y, z, label) = (x?, y?, z?, label?);
    let pts = points(cloud)?;
    let mut scan = Scan { points_m: Vec::with_capacity(pts.len()), remission: vec![0.0; pts.len()] };
    let mut raw = Vec::with_capacity(pts.len() * 4);
    for p in &pts {
        scan.points_m.push([x.get(p) as f32, y.get(p) as f32, z.get(p) as f32]);
        raw.extend_from_slice(&(label.get(p) as u32).to_le_bytes());
    }
    let labels = parse_labels(std::path::Path::new(labels_field), &raw, pts.len(), format.into())?;
    Ok(extract_objects(&scan, &labels, &ExtractParams::default()))
}

/// The metadata `objloc bag` writes: the origin of the bag's map frame.
fn bag_origin(buf: &[u8]) -> Result<Option<Enu>> {
    let Some(summary) = mcap::Summary::read(buf)? else { return Ok(None) };
    for index in summary.metadata_indexes.iter().filter(|m| m.name == "objloc") {
        let m = mcap::read::metadata(buf, index)?;
        let get = |k: &str| m.metadata.get(k).and_then(|v| v.parse::<f64>().ok());
        if let (Some(lat0), Some(lon0)) = (get("origin_lat"), get("origin_lon")) {
            return Ok(Some(Enu { lat0, lon0 }));
        }
    }
    Ok(None)
}

fn colour(class: Class) -> [f64; 4] {
    match class.permanence() {
        Permanence::Lasting => [0.2, 0.8, 0.3, 1.0],
        Permanence::SemiStatic => [0.25, 0.5, 1.0, 0.9],
        Permanence::Dynamic => [0.9, 0.3, 0.3, 0.9],
    }
}

async fn replay(args: Args) -> Result<()> {
    let buf = std::fs::read(&args.mcap).with_context(|| format!("reading {}", args.mcap.display()))?;
    let mut messages = Vec::new();
    let mut channels: BTreeMap<String, ChannelInfo> = BTreeMap::new();
    for m in mcap::MessageStream::new(&buf).with_context(|| format!("{}: not an MCAP file", args.mcap.display()))? {
        let m = m.with_context(|| format!("{}: a damaged record", args.mcap.display()))?;
        let topic = m.channel.topic.clone();
        channels.entry(topic.clone()).or_insert_with(|| ChannelInfo::of(&m.channel));
        messages.push((m.log_time, topic, m.data.into_owned()));
    }
    // Stable: messages of one stamp keep the file's order (objloc bag writes a frame's fix first).
    messages.sort_by_key(|(t, _, _)| *t);
    let roles = roles(&args, &channels)?;
    let origin = bag_origin(&buf)?;
    let clouds = messages.iter().filter(|(_, t, _)| *t == roles.cloud).count();

    let file = std::fs::File::create(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let mut out = BagWriter::new(std::io::BufWriter::new(file))?;
    for (topic, c) in &channels {
        out.channel(topic, (&c.schema_name, &c.schema_encoding, &c.schema_data), &c.message_encoding)?;
    }
    out.ros2_channel("/objloc/pose", &msgs::POSE_WITH_COVARIANCE_STAMPED_SCHEMA)?;
    out.json_channel("/objloc/answer", "objloc.Answer", &foxglove::answer_schema())?;
    out.json_channel("/objloc/fix", "foxglove.LocationFix", &foxglove::location_fix_schema())?;
    out.json_channel("/objloc/answer_fix", "foxglove.LocationFix", &foxglove::location_fix_schema())?;
    out.json_channel("/objloc/scene", "foxglove.SceneUpdate", &foxglove::scene_update_schema())?;

    let mut client = ObjlocClient::connect(&args.server, Duration::from_secs(10)).await?;
    if let Some(t) = &args.token {
        client = client.with_token(t.clone());
    }
    let codec = args.codec.codec();
    let mut window =
        (args.window_m > 0.0).then(|| LocalMap::new(args.window_m).with_odometry_sigma_pct(args.odometry_sigma_pct));
    let (mut fix, mut odometry, mut truth): (Option<NavSatFix>, Option<Pose>, BTreeMap<u64, Pose>) =
        (None, None, BTreeMap::new());
    // The answers' map frame: the bag's (objloc bag), else ENU at the first fix.
    let mut frame_origin = origin;
    let mut tally = Tally::default();
    let bar = ProgressBar::new(clouds as u64);
    bar.set_style(ProgressStyle::with_template("replay [{bar:40}] {pos}/{len} scans {msg}").expect("static template"));
    let started = Instant::now();
    for (ns, topic, data) in &messages {
        out.write(topic, *ns, data)?;
        let cloud = match read(&roles, topic, data)? {
            Input::Fix(f) => {
                frame_origin.get_or_insert(Enu { lat0: f.latitude, lon0: f.longitude });
                fix = Some(f);
                continue;
            }
            Input::Odometry(p) => {
                odometry = Some(p);
                continue;
            }
            Input::Truth(p) => {
                truth.insert(*ns, p);
                continue;
            }
            Input::Other => continue,
            Input::Cloud(c) => c,
        };
        tally.scans += 1;
        bar.inc(1);
        let stamp = cloud.header.stamp;
        let set =
            if roles.scans { extract_cloud(&cloud, &args.labels_field, args.label_format) } else { objects_of(&cloud) };
        let set = match set {
            Ok(s) => s,
            Err(e) => {
                *tally.errors.entry("bad_cloud".into()).or_default() += 1;
                bar.println(format!("scan {}: {e:#}", tally.scans));
                continue;
            }
        };
        let Some(f) =
            fix.as_ref().filter(|f| f.status.status >= 0 && f.latitude.is_finite() && f.longitude.is_finite())
        else {
            *tally.skipped.entry("no_fix_yet".into()).or_default() += 1;
            continue;
        };
        let accuracy_m = (f.position_covariance_type != msgs::COVARIANCE_TYPE_UNKNOWN)
            .then(|| f.position_covariance.0[0].max(f.position_covariance.0[4]).sqrt())
            .filter(|s| s.is_finite() && *s > 0.0);
        let gps = pb::GpsFix { lat: f.latitude, lon: f.longitude, accuracy_m, heading_deg: None };
        let request_id = format!("replay-{}", tally.scans);
        let req = match window.as_mut() {
            Some(w) => {
                let Some(p) = odometry else {
                    *tally.skipped.entry("no_odometry_yet".into()).or_default() += 1;
                    continue;
                };
                w.add(&set, p);
                ObjlocClient::local_map_request(w, codec, gps, request_id)
            }
            None => ObjlocClient::localize_request(&set, codec, gps, request_id),
        };
        let mut req = req?;
        req.timestamp_ns = i64::try_from(stamp.ns()).ok();
        // The landmarks each answer matched, for the scene.
        req.return_matches = true;
        let sent_objects = req.objects.as_ref().map_or(0, |o| o.payload.len());
        let t = Instant::now();
        let answer = client.localize(req).await;
        let latency_ms = t.elapsed().as_secs_f64() * 1e3;
        let a = match answer {
            Ok(a) => a,
            Err(ClientError::Server { code, message }) => {
                *tally.errors.entry(format!("{code:?}")).or_default() += 1;
                let msg = json!({"timestamp": foxglove::time(*ns), "scan": tally.scans, "status": "error", "reason": message,
                    "objects": set.len(), "latency_ms": latency_ms});
                out.write_json("/objloc/answer", *ns, &msg)?;
                continue;
            }
            Err(e) => return Err(e).context("the server stopped answering"),
        };
        tally.bytes.push(a.request_bytes as f64);
        tally.latency_ms.push(latency_ms);
        tally.objects.push(set.len() as f64);
        let r = &a.response;
        let localised = r.status == pb::localize_response::Status::Localised as i32;
        let map_origin = frame_origin.expect("a fix was read before");
        out.write_json(
            "/objloc/fix",
            *ns,
            &foxglove::location_fix(*ns, f.latitude, f.longitude, accuracy_m, [1.0, 0.6, 0.1, 1.0]),
        )?;
        // Scored when the bag has the truth of this scan in the frame of its objloc metadata.
        let truth_here = truth.get(ns).filter(|_| origin.is_some());
        tally.scored += usize::from(truth_here.is_some());
        let mut error = None;
        if localised {
            tally.localised += 1;
            let t_tile = pose_from_row_major(&r.t_tile_from_vehicle).map_err(anyhow::Error::msg)?;
            let tile = TileKey::parse(&r.tile).map_err(anyhow::Error::msg)?;
            let est = tile.enu().moved_pose(&t_tile, &map_origin);
            let cov = if r.covariance.len() == 36 {
                Fixed(r.covariance.clone().try_into().expect("36"))
            } else {
                Fixed::default()
            };
            let header = Header { stamp, frame_id: "map".into() };
            out.write_cdr(
                "/objloc/pose",
                *ns,
                &msgs::PoseWithCovarianceStamped {
                    header,
                    pose: msgs::PoseWithCovariance { pose: msgs::Pose::from_isometry(&est), covariance: cov },
                },
            )?;
            let sigma = cov.0[0].max(cov.0[7]).sqrt();
            out.write_json(
                "/objloc/answer_fix",
                *ns,
                &foxglove::location_fix(*ns, r.lat, r.lon, Some(sigma), [0.1, 0.8, 0.3, 1.0]),
            )?;
            let centres: Vec<([f64; 3], [f64; 4])> =
                set.objects.iter().map(|o| ((est * o.point()).coords.into(), colour(o.class))).collect();
            out.write_json("/objloc/scene", *ns, &foxglove::spheres(*ns, "map", "objects", &centres, 0.8))?;
            // The map's side of the match: hollow-looking (translucent, larger) spheres around the landmarks.
            let matched: Vec<([f64; 3], [f64; 4])> = r
                .matches
                .iter()
                .map(|m| {
                    let p = tile.enu().moved(&nalgebra::Point3::new(m.x, m.y, m.z), &map_origin);
                    let c = u16::try_from(m.class).ok().and_then(Class::from_id).map_or([1.0; 4], colour);
                    (p.coords.into(), [c[0], c[1], c[2], 0.35])
                })
                .collect();
            out.write_json("/objloc/scene", *ns, &foxglove::spheres(*ns, "map", "matched_landmarks", &matched, 1.6))?;
            if let Some(truth) = truth_here {
                let e = pose_error(&est, truth);
                tally.wrong += usize::from(e.is_wrong_planar());
                tally.within_0_5m_5deg += usize::from(e.within_planar(0.5, 5.0));
                error = Some(e);
            }
        } else {
            let code = if r.reason_code.is_empty() { "other".to_string() } else { r.reason_code.clone() };
            *tally.reasons.entry(code).or_default() += 1;
        }
        let msg = json!({
            "timestamp": foxglove::time(*ns), "scan": tally.scans,
            "status": if localised { "localised" } else { "not_localised" },
            "reason": r.reason, "reason_code": r.reason_code, "lat": r.lat, "lon": r.lon, "heading_deg": r.heading_deg,
            "tile": r.tile, "inliers": r.inliers, "log10_nfa": r.log10_nfa, "fix_error_m": r.fix_error_m,
            "objects": set.len(), "matched_landmarks": r.matches.len(), "request_bytes": a.request_bytes, "payload_bytes": sent_objects, "latency_ms": latency_ms,
            "error_planar_m": error.map(|e| e.rte_planar_m), "error_yaw_deg": error.map(|e| e.rre_yaw_deg),
        });
        out.write_json("/objloc/answer", *ns, &msg)?;
        bar.set_message(format!("{} localised", tally.localised));
    }
    let elapsed = started.elapsed().as_secs_f64();
    bar.finish_and_clear();
    out.finish()?;
    report(&args, &roles, &tally, elapsed)
}

fn report(args: &Args, roles: &Roles, t: &Tally, elapsed_s: f64) -> Result<()> {
    let mean = |v: &[f64]| if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 };
    let nan_null = |v: f64| if v.is_finite() { json!(v) } else { json!(null) };
    let summary = json!({
        "scans": t.scans,
        "localised": t.localised,
        "not_localised_reasons": t.reasons,
        "errors": t.errors,
        "skipped": t.skipped,
        "bytes_sent_mean": nan_null(mean(&t.bytes)),
        "objects_per_query_mean": nan_null(mean(&t.objects)),
        "latency_ms_p50": nan_null(percentile(&t.latency_ms, 50.0)),
        "latency_ms_p99": nan_null(percentile(&t.latency_ms, 99.0)),
        "scans_per_s": nan_null(t.scans as f64 / elapsed_s),
        "window_m": args.window_m,
        "source_topic": roles.cloud,
        "extracted": roles.scans,
        "scored": t.scored,
        "wrong": t.wrong,
        "rr_planar_0_5m_5deg": if t.scored > 0 { json!(t.within_0_5m_5deg as f64 * 100.0 / t.scored as f64) } else { json!(null) },
        "server": args.server,
        "out": args.out.display().to_string(),
    });
    println!(
        "replayed {} scans from {} ({}): {} localised ({:.1} %), refused {:?}{}",
        t.scans,
        roles.cloud,
        if args.window_m > 0.0 { format!("{} m windows", args.window_m) } else { "single scans".into() },
        t.localised,
        t.localised as f64 * 100.0 / t.scans.max(1) as f64,
        t.reasons,
        if t.errors.is_empty() { String::new() } else { format!(", errors {:?}", t.errors) }
    );
    if t.scored > 0 {
        println!(
            "scored against {}: {} wrong (> 2 m or > 5°), {:.1} % within 0.5 m / 5°",
            roles.truth,
            t.wrong,
            t.within_0_5m_5deg as f64 * 100.0 / t.scored as f64
        );
    }
    println!(
        "{:.0} B per query, latency p50 {:.2} ms p99 {:.2} ms, {:.0} scans/s end to end → {}",
        mean(&t.bytes),
        percentile(&t.latency_ms, 50.0),
        percentile(&t.latency_ms, 99.0),
        t.scans as f64 / elapsed_s,
        args.out.display()
    );
    if let Some(path) = &args.json {
        crate::write_json(path, &summary)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bag::objects_cloud;

    fn set() -> ObjectSet {
        let o = |x: f32, id: u16| Object { position_m: [x, -x, 0.5], class: Class::from_id(id).expect("a class") };
        ObjectSet::new(vec![o(1.0, 10), o(2.5, 80), o(-7.25, 71)])
    }

    #[test]
    fn an_object_cloud_reads_back_as_the_set_it_was_written_from() {
        let cloud = objects_cloud(&set(), Header::default());
        let bytes = msgs::to_cdr(&cloud).expect("encodes");
        let back: PointCloud2 = msgs::from_cdr(&bytes).expect("decodes");
        assert_eq!(objects_of(&back).expect("reads"), set());
    }

    #[test]
    fn a_cloud_whose_sizes_lie_is_an_error_not_a_panic() {
        let good = objects_cloud(&set(), Header::default());
        for (width, height, step, row) in
            [(4, 1, 16, 64), (3, 2, 16, 48), (3, 1, 0, 48), (3, 1, 16, 32), (u32::MAX, 1, 16, 48)]
        {
            let c = PointCloud2 { width, height, point_step: step, row_step: row, ..good.clone() };
            assert!(objects_of(&c).is_err(), "{width}×{height} step {step} row {row}");
        }
        let mut c = good.clone();
        c.fields[3].offset = 15; // a uint16 that ends past the 16-byte point
        assert!(objects_of(&c).unwrap_err().to_string().contains("past the point step"));
        let mut c = good;
        c.fields.pop();
        assert!(objects_of(&c).unwrap_err().to_string().contains("no field \"class\""));
    }

    #[test]
    fn big_endian_fields_are_read_as_such() {
        let mut cloud = objects_cloud(&set(), Header::default());
        cloud.is_bigendian = true;
        for p in cloud.data.0.chunks_mut(16) {
            for f in p[..12].chunks_mut(4) {
                f.reverse();
            }
            p[12..14].reverse();
        }
        assert_eq!(objects_of(&cloud).expect("reads"), set());
    }
}
