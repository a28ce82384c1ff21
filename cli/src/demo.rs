//! `objloc demo`: the whole system on loopback. Starts the server in-process
//! over an embedded sled store, uploads the bundled real KITTI 00 map over
//! gRPC as an operator would, then replays real second-drive queries as a
//! vehicle would (GPS fix = truth + noise, no heading) and scores every
//! answer against the refined ground truth.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use objloc_client::{keyframe_message, ObjlocClient};
use objloc_core::geo::{Enu, TileKey};
use objloc_core::io::pose_from_row_major;
use objloc_core::metrics::{median, percentile, pose_error, PoseError};
use objloc_demo::{Demo, DEMO_ORIGIN};
use objloc_proto::v1 as pb;
use objloc_server::service::Service;
use objloc_server::settings::Settings;
use objloc_server::store::SledStore;

/// Arguments of `objloc demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Store folder (a temporary one by default).
    #[arg(long)]
    data: Option<PathBuf>,
    /// σ of the GPS noise added to each query's true position, metres.
    #[arg(long, default_value_t = 3.0)]
    gps_noise_m: f64,
    /// Seed of the GPS noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Codec of the query sets.
    #[arg(long, value_enum, default_value = "compact")]
    codec: crate::localize::CodecArg,
    /// The map the server keeps: `landmarks` (the uploaded keyframes fused
    /// on the server) or `keyframes`.
    #[arg(long, value_enum, default_value = "landmarks")]
    map: crate::eval_map::MapKindArg,
    /// Keep every Nth map keyframe (the bundled map has one per 2 m): measures
    /// what sparser maps cost in recall.
    #[arg(long, default_value_t = 1)]
    map_every: usize,
    /// Write the summary as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Draw the map, the queries and the estimates to this PNG.
    #[arg(long)]
    plot: Option<PathBuf>,
}

const DEMO_TOKEN: &str = "objloc-demo-token";

struct Row {
    bytes: usize,
    response_bytes: usize,
    compact_answer_bytes: usize,
    latency_ms: f64,
    status: String,
    error: Option<PoseError>,
    estimate_enu: Option<(f64, f64)>,
}

/// Runs `objloc demo`.
pub fn run(args: Args) -> Result<()> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(run_async(args))
}

async fn run_async(args: Args) -> Result<()> {
    let tmp = tempfile::tempdir()?;
    let dir = args.data.clone().unwrap_or_else(|| tmp.path().to_owned());
    let settings = Settings {
        data_dir: dir.clone(),
        tokens: vec![DEMO_TOKEN.into()],
        map_kind: Some(args.map.kind()),
        ..Settings::default()
    };
    let store = SledStore::open(&dir).with_context(|| format!("opening store {}", dir.display()))?;
    let service = Arc::new(Service::new(Arc::new(store), settings).map_err(|e| anyhow::anyhow!("{e}"))?);
    let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let http = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let (grpc_addr, http_addr) = (grpc.local_addr()?, http.local_addr()?);
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(objloc_server::run(grpc, http, service, async move {
        let _ = stopped.await;
    }));
    println!("objloc-server on gRPC {grpc_addr}, HTTP {http_addr}, store {}", dir.display());

    let demo = Demo::load();
    let mut client =
        ObjlocClient::connect(&format!("http://{grpc_addr}"), Duration::from_secs(5)).await?.with_token(DEMO_TOKEN);
    let keyframes: Vec<_> = demo.keyframes().into_iter().step_by(args.map_every.max(1)).collect();
    let bar = ProgressBar::new(keyframes.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("upload map [{bar:40}] {pos}/{len} keyframes").expect("static template"),
    );
    let messages: Vec<_> = keyframes.iter().map(keyframe_message).collect();
    let mut log = objloc_client::upload::AckLog::in_memory();
    objloc_client::upload::upload_drives(&mut client, &messages, 40, &mut log, |n| bar.inc(n as u64)).await?;
    bar.finish_and_clear();
    let stats = client.stats().await?;
    if stats.map_kind == "landmarks" {
        println!(
            "map: {} keyframes (KITTI 00, first drive) fused into {} landmarks in {} tiles: {} B, {:.0} B per km of road ({:.2} km)",
            keyframes.len(),
            stats.landmarks,
            stats.tiles,
            stats.map_bytes,
            stats.map_bytes_per_km,
            stats.mapped_km
        );
    } else {
        println!(
            "map: {} keyframes (KITTI 00, first drive) in {} tiles, {:.0} B per keyframe stored, {:.0} B per km of road",
            stats.keyframes,
            stats.tiles,
            stats.bytes as f64 / stats.keyframes.max(1) as f64,
            stats.map_bytes_per_km
        );
    }

    let codec = args.codec.codec();
    let origin = Enu { lat0: DEMO_ORIGIN.0, lon0: DEMO_ORIGIN.1 };
    let mut rows = Vec::new();
    println!(
        "{:>6} {:>7} {:>7} {:>7} {:>9} {:>14} {:>9} {:>8}",
        "query", "query B", "full B", "cmpct B", "latency", "status", "err xy m", "err yaw°"
    );
    for (i, q) in demo.queries.iter().enumerate() {
        let (lat, lon) = demo.noisy_fix(i, args.gps_noise_m, args.seed);
        let fix = pb::GpsFix { lat, lon, accuracy_m: Some(10.0), heading_deg: None };
        let req = ObjlocClient::localize_request(&q.objects, codec, fix, format!("demo-{}", q.frame))?;
        // The same query once more for the compact answer a vehicle would ask for.
        let compact_answer_bytes =
            client.localize(pb::LocalizeRequest { compact_answer: true, ..req.clone() }).await?.response_bytes;
        let t = Instant::now();
        let a = client.localize(req).await?;
        let latency_ms = t.elapsed().as_secs_f64() * 1e3;
        let r = &a.response;
        let localised = r.status == pb::localize_response::Status::Localised as i32;
        let error = match (localised, stats.map_kind.as_str()) {
            (false, _) => None,
            // A landmark answer is in its tile's frame: scored in the demo's
            // ENU frame against the refined truth carried along the first drive.
            (true, "landmarks") => {
                let t_tile = pose_from_row_major(&r.t_tile_from_vehicle).map_err(anyhow::Error::msg)?;
                let tile = TileKey::parse(&r.tile).map_err(anyhow::Error::msg)?;
                let est = tile.enu().moved_pose(&t_tile, &origin);
                demo.t_enu_from_query(q).map(|truth| pose_error(&est, &truth))
            }
            (true, _) => {
                let est = pose_from_row_major(&r.t_keyframe_from_vehicle).map_err(anyhow::Error::msg)?;
                demo.t_keyframe_from_query(q, r.keyframe as u32).map(|truth| pose_error(&est, &truth))
            }
        };
        let estimate_enu = localised.then(|| origin.to_enu(r.lat, r.lon));
        let status = if localised { "localised".to_string() } else { "not_localised".to_string() };
        println!(
            "{:>6} {:>7} {:>7} {:>7} {:>7.2}ms {:>14} {:>9} {:>8}",
            q.frame,
            a.request_bytes,
            a.response_bytes,
            compact_answer_bytes,
            latency_ms,
            status,
            error.map_or("—".into(), |e| format!("{:.3}", e.rte_planar_m)),
            error.map_or("—".into(), |e| format!("{:.2}", e.rre_yaw_deg)),
        );
        rows.push(Row {
            bytes: a.request_bytes,
            response_bytes: a.response_bytes,
            compact_answer_bytes,
            latency_ms,
            status,
            error,
            estimate_enu,
        });
    }
    let _ = stop.send(());
    server.await??;

    let n = rows.len();
    let localised = rows.iter().filter(|r| r.status == "localised").count();
    let errors: Vec<PoseError> = rows.iter().filter_map(|r| r.error).collect();
    let within = |t: f64, d: f64| errors.iter().filter(|e| e.within_planar(t, d)).count() as f64 * 100.0 / n as f64;
    let wrong = errors.iter().filter(|e| e.is_wrong_planar()).count();
    let lat: Vec<f64> = rows.iter().map(|r| r.latency_ms).collect();
    let summary = DemoSummary {
        queries: n,
        localised,
        wrong_confident: wrong,
        rr_planar_0_3m_1deg: within(0.3, 1.0),
        rr_planar_0_5m_5deg: within(0.5, 5.0),
        rr_planar_2m_5deg: within(2.0, 5.0),
        rte_planar_m_median: median(&errors.iter().map(|e| e.rte_planar_m).collect::<Vec<_>>()),
        bytes_per_query_mean: rows.iter().map(|r| r.bytes).sum::<usize>() as f64 / n as f64,
        bytes_per_response_mean: rows.iter().map(|r| r.response_bytes).sum::<usize>() as f64 / n as f64,
        bytes_per_compact_answer_mean: rows.iter().map(|r| r.compact_answer_bytes).sum::<usize>() as f64 / n as f64,
        objects_per_query_mean: demo.queries.iter().map(|q| q.objects.len()).sum::<usize>() as f64 / n as f64,
        latency_ms_p50: median(&lat),
        latency_ms_p99: percentile(&lat, 99.0),
        codec: codec.name().to_string(),
        gps_noise_m: args.gps_noise_m,
        map_kind: stats.map_kind.clone(),
        map_keyframes: stats.keyframes,
        map_landmarks: stats.landmarks,
        map_tiles: stats.tiles,
        map_bytes_per_keyframe: stats.bytes as f64 / stats.keyframes.max(1) as f64,
        map_bytes: stats.map_bytes,
        map_km: stats.mapped_km,
        map_bytes_per_km: stats.map_bytes_per_km,
    };
    println!(
        "\n{localised}/{n} localised · planar RR 0.5 m/5° {:.1} % · wrong-confident {wrong} · {:.0} B/query ({}, {:.1} objects) · answers {:.0} B full, {:.0} B compact · latency p50 {:.2} ms, p99 {:.2} ms (loopback gRPC, client-measured)",
        within(0.5, 5.0),
        summary.bytes_per_query_mean,
        codec.name(),
        summary.objects_per_query_mean,
        summary.bytes_per_response_mean,
        summary.bytes_per_compact_answer_mean,
        summary.latency_ms_p50,
        summary.latency_ms_p99,
    );
    if let Some(p) = &args.json {
        crate::write_json(p, &serde_json::to_value(&summary)?)?;
    }
    if let Some(p) = &args.plot {
        let map_points: Vec<(f64, f64)> = demo
            .map
            .iter()
            .flat_map(|(f, set)| {
                let t = *demo.t_enu_from_lidar(*f).expect("map frame has a pose");
                set.objects.iter().map(move |o| {
                    let q = t * o.point();
                    (q.x, q.y)
                })
            })
            .collect();
        let truth: Vec<(f64, f64)> = demo
            .queries
            .iter()
            .filter_map(|q| demo.t_enu_from_lidar(q.frame))
            .map(|t| (t.translation.x, t.translation.y))
            .collect();
        let est: Vec<(f64, f64)> = rows.iter().filter_map(|r| r.estimate_enu).collect();
        crate::plot::demo_map(
            p,
            "objloc demo: KITTI 00 map (first drive) and second-drive queries",
            "map keyframes' objects",
            &map_points,
            &truth,
            &est,
        )?;
        println!("plot: {}", p.display());
    }
    Ok(())
}

/// The `objloc demo` summary (keys of the design notes, and more).
#[derive(Debug, serde::Serialize)]
pub struct DemoSummary {
    /// Queries sent.
    pub queries: usize,
    /// Answered with a pose.
    pub localised: usize,
    /// Localised but wrong (`objloc_core::metrics`' rule).
    pub wrong_confident: usize,
    /// Planar recall at 0.3 m / 1°, % of queries.
    #[serde(rename = "rr_planar_0.3m_1deg")]
    pub rr_planar_0_3m_1deg: f64,
    /// At 0.5 m / 5°.
    #[serde(rename = "rr_planar_0.5m_5deg")]
    pub rr_planar_0_5m_5deg: f64,
    /// At 2 m / 5°.
    #[serde(rename = "rr_planar_2m_5deg")]
    pub rr_planar_2m_5deg: f64,
    /// Median planar error of the localised, m.
    pub rte_planar_m_median: f64,
    /// Request message bytes (protobuf + gRPC frame).
    pub bytes_per_query_mean: f64,
    /// Response message bytes (the full answer).
    pub bytes_per_response_mean: f64,
    /// Response message bytes of the compact answer (protobuf + gRPC frame).
    pub bytes_per_compact_answer_mean: f64,
    /// Objects per query.
    pub objects_per_query_mean: f64,
    /// Client-measured round trip, ms.
    pub latency_ms_p50: f64,
    /// …
    pub latency_ms_p99: f64,
    /// Query codec.
    pub codec: String,
    /// σ of the simulated GPS noise, m.
    pub gps_noise_m: f64,
    /// `landmarks` or `keyframes`.
    pub map_kind: String,
    /// Map size: keyframes stored (a keyframe map)…
    pub map_keyframes: u64,
    /// …landmarks served (a landmark map)…
    pub map_landmarks: u64,
    /// …tiles.
    pub map_tiles: u64,
    /// Stored bytes per keyframe (a keyframe map).
    pub map_bytes_per_keyframe: f64,
    /// Keys + values localisation reads.
    pub map_bytes: u64,
    /// Km of road the map covers, as the server measures it.
    pub map_km: f64,
    /// `map_bytes` per km.
    pub map_bytes_per_km: f64,
}
