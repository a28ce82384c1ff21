//! `objloc bench-city --km N`: a city of N km of real drives, uploaded as a
//! fleet uploads and then queried, measured as it grows (issue 25).
//!
//! The city is copies of the bundled KITTI 00 first drive (the demo map's
//! keyframes, one per 2 m, 0.59 km), each its own drive, laid on a grid of
//! blocks 2 km apart (each copy in its own local frame, so distances and
//! headings are the real drive's). A real `objloc-server --map-kind
//! landmarks` child process on a fresh store takes them from `--uploaders`
//! concurrent clients (`objloc upload`'s calls: batches of 50, then a request
//! that ends the drive, timed on its own: that is the fusion). At each size
//! step the real second-drive frames of the demo, placed with a copy drawn
//! at random, are localised with a fix N(0, 3 m) off (ground truth known:
//! wrong answers are counted), and the server's RSS and store bytes read.
//! At the end the server is restarted and timed to ready. With `--cluster`,
//! a fresh node with an empty copy is timed until it has caught up, and a
//! regional node (`--region`) following the zoom-14 cells of the first
//! `--region-fraction` of the copies is measured: its catch-up, store bytes
//! against the full node's, its answers inside and its refusals outside.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use objloc_client::{keyframe_message, ObjlocClient};
use objloc_core::codec::{Codec, CompactParams};
use objloc_core::degrade::gaussian;
use objloc_core::geo::{Enu, TileKey};
use objloc_core::io::pose_from_row_major;
use objloc_core::metrics::{median, percentile, pose_error};
use objloc_demo::{Demo, DEMO_ORIGIN};
use objloc_proto::v1 as pb;
use rand::{Rng, SeedableRng};
use serde_json::json;

/// Arguments of `objloc bench-city`.
#[derive(clap::Args)]
pub struct Args {
    /// Kilometres of road in the city (copies of a 0.59 km drive).
    #[arg(long)]
    km: f64,
    /// Map sizes to measure at, km (those below --km, then --km itself).
    #[arg(long, default_value = "10,30,100,300,1000", value_delimiter = ',')]
    steps: Vec<f64>,
    /// Concurrent uploaders (a fleet's vehicles).
    #[arg(long, default_value_t = 2)]
    uploaders: usize,
    /// Queries localised at each step (the p99 of 1 000 is their 10th
    /// slowest; of 200, the 2nd, which one scheduling hiccup moves).
    #[arg(long, default_value_t = 1000)]
    queries: usize,
    /// Seed of the copies queried and the fix noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The server's store folder (default: a temporary one).
    #[arg(long)]
    data: Option<PathBuf>,
    /// The objloc-server binary [default: beside this one].
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// JSON report.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Each figure against map size (PNG).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// NATS of a cluster (nats://HOST:PORT): the server under test is a
    /// cluster node (on a bucket of this run's own), and at the end a fresh
    /// node with an empty copy is timed until it has caught up.
    #[arg(long)]
    cluster: Option<String>,
    /// With --cluster: the share of the city's copies a regional node
    /// follows (0: no regional node).
    #[arg(long, default_value_t = 0.1)]
    region_fraction: f64,
    /// After the city: one drive this long (km; copies of the 0.59 km
    /// drive end to end under one name, beyond the city's blocks) uploaded
    /// by one client and ended, the end timed (0: none). On a cluster its
    /// end is one write bigger than a NATS message from ~7 km on.
    #[arg(long, default_value_t = 0.0)]
    long_drive_km: f64,
}

const TOKEN: &str = "bench-city-token";
/// Spacing of the city's blocks, metres: copies do not see each other.
const BLOCK_M: f64 = 2_000.0;

/// The server under test, a child process.
struct Server {
    bin: PathBuf,
    data: PathBuf,
    extra: Vec<String>,
    grpc: u16,
    http: u16,
    child: Option<Child>,
}

impl Server {
    /// Starts one on `data` with `extra` flags (a cluster node's).
    fn start(bin: &Path, data: &Path, extra: Vec<String>) -> Result<Server> {
        let grpc = objloc_server::cluster::local::free_port();
        let http = objloc_server::cluster::local::free_port();
        let mut s = Server { bin: bin.into(), data: data.into(), extra, grpc, http, child: None };
        s.restart()?;
        Ok(s)
    }

    /// (Re)starts it; seconds until `/readyz` answers ready.
    fn restart(&mut self) -> Result<f64> {
        let t = Instant::now();
        let child = Command::new(&self.bin)
            .args(["--data", &self.data.display().to_string(), "--map-kind", "landmarks", "--token", TOKEN])
            .args(["--grpc", &format!("127.0.0.1:{}", self.grpc), "--http", &format!("127.0.0.1:{}", self.http)])
            .args(&self.extra)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .with_context(|| format!("starting {}", self.bin.display()))?;
        self.child = Some(child);
        loop {
            if readyz(self.http).is_some_and(|r| r["ready"] == true) {
                return Ok(t.elapsed().as_secs_f64());
            }
            if let Some(status) = self.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                bail!("objloc-server exited: {status}");
            }
            if t.elapsed() > Duration::from_secs(120) {
                bail!("objloc-server not ready after 120 s");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SIGTERM: a clean shutdown, as an operator's restart.
            let _ = Command::new("kill").arg(c.id().to_string()).status();
            let _ = c.wait();
        }
    }

    /// (RSS, peak RSS) of the process, MiB.
    fn rss_mib(&self) -> (f64, f64) {
        let Some(c) = &self.child else { return (0.0, 0.0) };
        (crate::process::status_mib(c.id(), "VmRSS:"), crate::process::status_mib(c.id(), "VmHWM:"))
    }

    fn url(&self) -> String {
        format!("http://127.0.0.1:{}", self.grpc)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop();
    }
}

/// `GET /readyz` on 127.0.0.1:`port`, its JSON body (plain HTTP/1.1).
fn readyz(port: u16) -> Option<serde_json::Value> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(b"GET /readyz HTTP/1.1\r\nHost: bench\r\nConnection: close\r\n\r\n").ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    serde_json::from_str(text.split_once("\r\n\r\n")?.1).ok()
}

/// Where copy `i` of the drive lies: its own local frame, on the grid.
fn copy_frame(i: usize, side: usize) -> Enu {
    let demo = Enu { lat0: DEMO_ORIGIN.0, lon0: DEMO_ORIGIN.1 };
    let (lat0, lon0) = demo.to_geodetic((i % side) as f64 * BLOCK_M, (i / side) as f64 * BLOCK_M);
    Enu { lat0, lon0 }
}

/// Copy `i`'s keyframes as upload messages (drive `city-{i}`).
fn copy_keyframes(base: &[objloc_core::keyframe::KeyframeUpload], i: usize, side: usize) -> Vec<pb::Keyframe> {
    let (origin, here) = (Enu { lat0: DEMO_ORIGIN.0, lon0: DEMO_ORIGIN.1 }, copy_frame(i, side));
    base.iter()
        .map(|k| {
            let (e, n) = origin.to_enu(k.lat, k.lon);
            let (lat, lon) = here.to_geodetic(e, n);
            let mut m = keyframe_message(k);
            m.drive = format!("city-{i}");
            (m.lat, m.lon) = (lat, lon);
            m
        })
        .collect()
}

/// What one size step measured.
struct Step {
    map_km: f64,
    keyframes_per_s: f64,
    fusion_ms_per_keyframe: f64,
    p50_ms: f64,
    p99_ms: f64,
    localised: usize,
    queries: usize,
    wrong: usize,
    rss_mib: f64,
    store_bytes: u64,
}

/// Runs `objloc bench-city`.
pub fn run(args: Args) -> Result<()> {
    if !(args.km.is_finite() && args.km > 0.0) || args.uploaders == 0 {
        bail!("--km must be > 0 and --uploaders ≥ 1");
    }
    let bin = match &args.server_bin {
        Some(b) => b.clone(),
        None => std::env::current_exe()?.with_file_name("objloc-server"),
    };
    let tmp = tempfile::tempdir()?;
    let data = args.data.clone().unwrap_or_else(|| tmp.path().join("store"));
    let demo = Arc::new(Demo::load());
    let base = Arc::new(demo.keyframes());
    let origin = Enu { lat0: DEMO_ORIGIN.0, lon0: DEMO_ORIGIN.1 };
    let drive_km = base
        .windows(2)
        .map(|w| {
            let (a, b) = (origin.to_enu(w[0].lat, w[0].lon), origin.to_enu(w[1].lat, w[1].lon));
            (a.0 - b.0).hypot(a.1 - b.1)
        })
        .sum::<f64>()
        / 1000.0;
    let copies = (args.km / drive_km).ceil() as usize;
    let side = (copies as f64).sqrt().ceil() as usize;
    let mut steps: Vec<f64> = args.steps.iter().copied().filter(|s| *s < args.km).collect();
    steps.push(args.km);
    // A cluster node writes to a bucket of this run's own (a real cluster's
    // map is not touched), named in a settings file every node reads (a
    // regional node's with its cells).
    let cluster_args = |node: &str, region: &[String]| -> Result<Vec<String>> {
        let Some(url) = &args.cluster else { return Ok(Vec::new()) };
        let config = tmp.path().join(format!("{node}.toml"));
        let mut settings = format!("cluster_bucket = \"bench_city_{}\"\n", std::process::id());
        if !region.is_empty() {
            settings.push_str(&format!("cluster_region = {}\n", serde_json::to_string(region)?));
        }
        std::fs::write(&config, settings)?;
        Ok(["--cluster", url, "--node", node, "--config", &config.display().to_string()].map(String::from).to_vec())
    };
    let mut server = Server::start(&bin, &data, cluster_args("city-1", &[])?)?;
    eprintln!(
        "bench-city: {copies} copies of a {drive_km:.2} km drive ({} keyframes each) on a {side}×{side} grid of {} km \
         blocks; {} uploaders; server {}",
        base.len(),
        BLOCK_M / 1000.0,
        args.uploaders,
        bin.display()
    );
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let bar = ProgressBar::new(copies as u64);
    bar.set_style(
        ProgressStyle::with_template("city [{bar:40}] {pos}/{len} drives, {msg} {eta} left").expect("static template"),
    );
    let mut results: Vec<Step> = Vec::new();
    let mut done = 0usize;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    for &step in &steps {
        let target = ((step / drive_km).ceil() as usize).min(copies);
        let todo: Vec<usize> = (done..target).collect();
        let t = Instant::now();
        let fusion_s: f64 = rt.block_on(upload_copies(&server.url(), &base, &todo, side, args.uploaders, &bar))?;
        let wall = t.elapsed().as_secs_f64();
        let keyframes = todo.len() * base.len();
        done = target;
        bar.set_message(format!("{:.0} km,", done as f64 * drive_km));
        let all: Vec<usize> = (0..done).collect();
        let q = rt.block_on(query(&server.url(), &demo, &all, side, args.queries, &mut rng))?;
        let (p50, p99, localised, wrong, n) = (q.p50_ms, q.p99_ms, q.localised, q.wrong, q.answered);
        let (rss, _) = server.rss_mib();
        results.push(Step {
            map_km: done as f64 * drive_km,
            keyframes_per_s: keyframes as f64 / wall.max(1e-9),
            fusion_ms_per_keyframe: fusion_s * 1e3 / keyframes.max(1) as f64,
            p50_ms: p50,
            p99_ms: p99,
            localised,
            queries: n,
            wrong,
            rss_mib: rss,
            store_bytes: dir_bytes(&data),
        });
    }
    bar.finish_and_clear();
    let stats =
        rt.block_on(async { ObjlocClient::connect(&server.url(), Duration::from_secs(60)).await?.stats().await })?;
    let (_, rss_peak) = server.rss_mib();
    server.stop();
    let restart_ready_s = server.restart()?;
    let (rss_after_restart, _) = server.rss_mib();
    // A fresh node: an empty copy, caught up when it has applied the whole stream.
    let (catch_up_s, stream_records, regional) = match &args.cluster {
        None => (None, None, None),
        Some(_) => {
            let (s, r, fresh_bytes) = catch_up(&bin, &tmp.path().join("fresh"), cluster_args("city-fresh", &[])?)?;
            if args.region_fraction <= 0.0 {
                (Some(s), r, None)
            } else {
                let regional = regional_node(&RegionalRun {
                    bin: &bin,
                    data: &tmp.path().join("regional"),
                    base: &base,
                    demo: &demo,
                    copies,
                    side,
                    fraction: args.region_fraction,
                    queries: args.queries,
                    full_bytes: fresh_bytes,
                    full_tiles: stats.tiles,
                    full_record_bytes: stats.map_bytes + stats.bookkeeping_bytes,
                    rt: &rt,
                    args: &|region: &[String]| cluster_args("city-regional", region),
                })?;
                (Some(s), r, Some(regional))
            }
        }
    };
    let long_drive = if args.long_drive_km > 0.0 {
        let n = (args.long_drive_km / drive_km).ceil() as usize;
        Some(rt.block_on(long_drive(&server.url(), &base, copies, n, side, drive_km))?)
    } else {
        None
    };
    server.stop();
    for s in &results {
        eprintln!(
            "{:>7.1} km: ingest {:>6.0} keyframes/s, fusion {:.3} ms/keyframe; queries p50 {:.2} ms p99 {:.2} ms, \
             {}/{} localised, {} wrong; RSS {:.0} MiB; store {:.1} MB ({:.1} KB/km)",
            s.map_km,
            s.keyframes_per_s,
            s.fusion_ms_per_keyframe,
            s.p50_ms,
            s.p99_ms,
            s.localised,
            s.queries,
            s.wrong,
            s.rss_mib,
            s.store_bytes as f64 / 1e6,
            s.store_bytes as f64 / 1e3 / s.map_km.max(1e-9)
        );
    }
    let report = json!({
        "km": args.km,
        "copies": copies,
        "drive_km": drive_km,
        "keyframes": copies * base.len(),
        "uploaders": args.uploaders,
        "landmarks": stats.landmarks,
        "map_bytes": stats.map_bytes,
        "map_bytes_per_km": stats.map_bytes_per_km,
        "mapped_km": stats.mapped_km,
        "bookkeeping_bytes": stats.bookkeeping_bytes,
        "ingest": results.iter().map(|s| json!({"map_km": s.map_km, "keyframes_per_s": s.keyframes_per_s,
            "fusion_ms_per_keyframe": s.fusion_ms_per_keyframe})).collect::<Vec<_>>(),
        "query": results.iter().map(|s| json!({"map_km": s.map_km, "p50_ms": s.p50_ms, "p99_ms": s.p99_ms,
            "wrong": s.wrong, "localised": s.localised, "queries": s.queries})).collect::<Vec<_>>(),
        "rss_mb": results.iter().map(|s| json!({"map_km": s.map_km, "rss_mb": s.rss_mib})).collect::<Vec<_>>(),
        // What an operator provisions disk by: sled's files per km of road
        // (with a floor of a few MB whatever the map).
        "store": results.iter().map(|s| json!({"map_km": s.map_km, "store_bytes": s.store_bytes,
            "store_bytes_per_km": s.store_bytes as f64 / s.map_km.max(1e-9)})).collect::<Vec<_>>(),
        "rss_mb_peak": rss_peak,
        "rss_mb_after_restart": rss_after_restart,
        "store_bytes": results.last().map_or(0, |s| s.store_bytes),
        "restart_ready_s": restart_ready_s,
        "catch_up_s": catch_up_s,
        "stream_records": stream_records,
        "regional": regional,
        "long_drive": long_drive,
        "machine": format!("{} cores", std::thread::available_parallelism().map_or(0, usize::from)),
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&report)? + "\n").with_context(|| p.display().to_string())?;
    }
    if let Some(p) = &args.plot {
        let series = |f: &dyn Fn(&Step) -> f64| results.iter().map(|s| (s.map_km, f(s))).collect::<Vec<_>>();
        crate::plot::against_map_size(
            p,
            &format!("objloc bench-city --km {}: each figure against map size", args.km),
            &[
                ("ingest (keyframes/s)", series(&|s| s.keyframes_per_s)),
                ("fusion (ms per keyframe)", series(&|s| s.fusion_ms_per_keyframe)),
                ("query p99 (ms)", series(&|s| s.p99_ms)),
                ("RSS (MiB)", series(&|s| s.rss_mib)),
                ("store (MB)", series(&|s| s.store_bytes as f64 / 1e6)),
                ("wrong answers", series(&|s| s.wrong as f64)),
            ],
        )?;
    }
    Ok(())
}

/// Uploads the copies `todo` from `uploaders` concurrent clients; returns
/// the seconds the drive-ending (fusing) requests took, summed.
async fn upload_copies(
    url: &str,
    base: &Arc<Vec<objloc_core::keyframe::KeyframeUpload>>,
    todo: &[usize],
    side: usize,
    uploaders: usize,
    bar: &ProgressBar,
) -> Result<f64> {
    let queue = Arc::new(std::sync::Mutex::new(todo.to_vec()));
    let mut tasks = Vec::new();
    for _ in 0..uploaders {
        let (queue, base, bar, url) = (Arc::clone(&queue), Arc::clone(base), bar.clone(), url.to_string());
        tasks.push(tokio::spawn(async move {
            let mut client = ObjlocClient::connect(&url, Duration::from_secs(120)).await?.with_token(TOKEN);
            let mut fusion_s = 0.0;
            loop {
                let next = queue.lock().unwrap_or_else(std::sync::PoisonError::into_inner).pop();
                let Some(i) = next else { break };
                fusion_s += upload_drive(&mut client, &copy_keyframes(&base, i, side), &format!("city-{i}")).await?.1;
                bar.inc(1);
            }
            anyhow::Ok(fusion_s)
        }));
    }
    let mut total = 0.0;
    for t in tasks {
        total += t.await??;
    }
    Ok(total)
}

/// Uploads drive `name`'s keyframes in the CLI's batches, then ends it:
/// (seconds uploading, seconds the end took — its fusion). Every keyframe
/// must be fused.
async fn upload_drive(client: &mut ObjlocClient, msgs: &[pb::Keyframe], name: &str) -> Result<(f64, f64)> {
    let t = Instant::now();
    for chunk in msgs.chunks(crate::map::DEFAULT_UPLOAD_BATCH) {
        client.upload(chunk.to_vec(), Vec::new()).await?;
    }
    let upload_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let r = client.upload(Vec::new(), vec![name.to_string()]).await?;
    let end_s = t.elapsed().as_secs_f64();
    if r.fused as usize != msgs.len() {
        bail!("drive {name}: {} of {} keyframes fused", r.fused, msgs.len());
    }
    Ok((upload_s, end_s))
}

/// One drive `long` of `n` copies (grid places from `first` on, beyond the
/// city), uploaded in the CLI's batches by one client, then ended: its
/// report (upload rate, the end's seconds).
async fn long_drive(
    url: &str,
    base: &[objloc_core::keyframe::KeyframeUpload],
    first: usize,
    n: usize,
    side: usize,
    drive_km: f64,
) -> Result<serde_json::Value> {
    let mut client = ObjlocClient::connect(url, Duration::from_secs(600)).await?.with_token(TOKEN);
    let mut msgs = Vec::with_capacity(n * base.len());
    for copy in 0..n {
        for (i, mut m) in copy_keyframes(base, first + copy, side).into_iter().enumerate() {
            (m.drive, m.id) = ("long".into(), (copy * base.len() + i) as u64);
            msgs.push(m);
        }
    }
    let (upload_s, end_s) = upload_drive(&mut client, &msgs, "long").await?;
    eprintln!(
        "long drive: {:.1} km, {} keyframes, uploaded at {:.0} keyframes/s, ended (fused) in {end_s:.2} s",
        n as f64 * drive_km,
        msgs.len(),
        msgs.len() as f64 / upload_s.max(1e-9)
    );
    Ok(json!({"km": n as f64 * drive_km, "keyframes": msgs.len(), "upload_keyframes_per_s":
        msgs.len() as f64 / upload_s.max(1e-9), "end_s": end_s}))
}

/// Waits for a fresh node on an empty `data` to catch up: (seconds, the
/// stream's records, its store bytes then).
fn catch_up(bin: &Path, data: &Path, extra: Vec<String>) -> Result<(f64, Option<u64>, u64)> {
    let t = Instant::now();
    let mut node = Server::start(bin, data, extra)?;
    let r = loop {
        match readyz(node.http) {
            Some(r) if r["ready"] == true && r["cluster"]["lag_records"] == 0 => break r,
            _ if t.elapsed() > Duration::from_secs(600) => bail!("the fresh node did not catch up in 600 s"),
            _ => std::thread::sleep(Duration::from_millis(20)),
        }
    };
    let s = t.elapsed().as_secs_f64();
    node.stop();
    Ok((s, r["cluster"]["stream_records"].as_u64(), dir_bytes(data)))
}

/// What the regional node's measurement needs.
struct RegionalRun<'a> {
    bin: &'a Path,
    data: &'a Path,
    base: &'a [objloc_core::keyframe::KeyframeUpload],
    demo: &'a Demo,
    copies: usize,
    side: usize,
    fraction: f64,
    queries: usize,
    full_bytes: u64,
    full_tiles: u64,
    /// The full copy's record bytes (served + bookkeeping, `Stats`).
    full_record_bytes: u64,
    rt: &'a tokio::runtime::Runtime,
    args: &'a dyn Fn(&[String]) -> Result<Vec<String>>,
}

/// A regional node following the zoom-14 cells of the first `fraction` of
/// the copies: caught up from empty, its store against a full copy's, its
/// answers inside and refusals outside (the report's `regional`).
fn regional_node(run: &RegionalRun<'_>) -> Result<serde_json::Value> {
    let inside = ((run.copies as f64 * run.fraction).round() as usize).clamp(1, run.copies);
    let mut cells: Vec<String> = (0..inside)
        .flat_map(|i| copy_keyframes(run.base, i, run.side))
        .map(|k| {
            let t = TileKey::of(k.lat, k.lon);
            format!("14/{}/{}", t.x >> 3, t.y >> 3)
        })
        .collect();
    cells.sort();
    cells.dedup();
    let t = Instant::now();
    let (catch_up_s, _, store_bytes) = catch_up(run.bin, run.data, (run.args)(&cells)?)?;
    let mut node = Server::start(run.bin, run.data, (run.args)(&cells)?)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let ins: Vec<usize> = (0..inside).collect();
    let outs: Vec<usize> = (inside..run.copies).collect();
    let a = run.rt.block_on(query(&node.url(), run.demo, &ins, run.side, run.queries, &mut rng))?;
    let b = run.rt.block_on(query(&node.url(), run.demo, &outs, run.side, run.queries.min(50), &mut rng))?;
    let stats =
        run.rt.block_on(async { ObjlocClient::connect(&node.url(), Duration::from_secs(60)).await?.stats().await })?;
    let tiles = stats.tiles;
    // What the node holds, beside its disk: sled's files have a floor of a
    // few MB whatever they hold, which a small region's copy is mostly.
    let record_bytes = stats.map_bytes + stats.bookkeeping_bytes;
    node.stop();
    let report = json!({
        "copies": inside,
        "copies_fraction": inside as f64 / run.copies as f64,
        "cells": cells.len(),
        "tiles": tiles,
        "tiles_fraction": tiles as f64 / run.full_tiles.max(1) as f64,
        "store_bytes": store_bytes,
        "full_store_bytes": run.full_bytes,
        "store_fraction": store_bytes as f64 / run.full_bytes.max(1) as f64,
        "record_bytes": record_bytes,
        "records_fraction": record_bytes as f64 / run.full_record_bytes.max(1) as f64,
        "catch_up_s": catch_up_s,
        "inside": {"queries": a.answered, "localised": a.localised, "wrong": a.wrong, "refused": a.refused,
            "p50_ms": a.p50_ms, "p99_ms": a.p99_ms},
        "outside": {"queries": b.answered + b.refused, "refused": b.refused, "localised": b.localised},
        "wall_s": t.elapsed().as_secs_f64(),
    });
    eprintln!(
        "regional node: {} cells ({} of {} copies), {} tiles; store {:.1} MB = {:.1} % of a full copy's, records {:.1} \
         %; caught up in {catch_up_s:.1} s; inside {}/{} localised, {} wrong; outside {}/{} refused",
        cells.len(),
        inside,
        run.copies,
        tiles,
        store_bytes as f64 / 1e6,
        100.0 * store_bytes as f64 / run.full_bytes.max(1) as f64,
        100.0 * record_bytes as f64 / run.full_record_bytes.max(1) as f64,
        a.localised,
        a.answered,
        a.wrong,
        b.refused,
        b.answered + b.refused
    );
    Ok(report)
}

/// What [`query`] measured.
struct Queried {
    p50_ms: f64,
    p99_ms: f64,
    localised: usize,
    wrong: usize,
    /// Answered (localised or not).
    answered: usize,
    /// Refused as outside a regional node's region.
    refused: usize,
}

/// Localises `n` demo queries, each placed with a random copy of `copies`,
/// fix N(0, 3 m) per axis stating 3 m.
async fn query(
    url: &str,
    demo: &Demo,
    copies: &[usize],
    side: usize,
    n: usize,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<Queried> {
    let mut client = ObjlocClient::connect(url, Duration::from_secs(30)).await?;
    let codec = Codec::Compact(CompactParams::query());
    let (mut ms, mut localised, mut wrong, mut refused) = (Vec::new(), 0, 0, 0);
    for k in 0..n {
        let q = &demo.queries[k % demo.queries.len()];
        let Some(truth) = demo.t_enu_from_query(q) else { continue };
        let Some(&copy) = copies.get(rng.random_range(0..copies.len().max(1))) else { break };
        let here = copy_frame(copy, side);
        let t = truth.translation.vector;
        let (lat, lon) = here.to_geodetic(t.x + 3.0 * gaussian(rng), t.y + 3.0 * gaussian(rng));
        let fix = pb::GpsFix { lat, lon, accuracy_m: Some(3.0), heading_deg: None };
        let req = ObjlocClient::localize_request(&q.objects, codec, fix, format!("city-{k}"))?;
        let started = Instant::now();
        let a = match client.localize(req).await {
            Err(objloc_client::ClientError::Server { code: tonic::Code::OutOfRange, .. }) => {
                refused += 1;
                continue;
            }
            a => a?,
        };
        ms.push(started.elapsed().as_secs_f64() * 1e3);
        let r = &a.response;
        if r.status != pb::localize_response::Status::Localised as i32 {
            continue;
        }
        localised += 1;
        let t_tile = pose_from_row_major(&r.t_tile_from_vehicle).map_err(anyhow::Error::msg)?;
        let tile = TileKey::parse(&r.tile).map_err(anyhow::Error::msg)?;
        let est = tile.enu().moved_pose(&t_tile, &here);
        let e = pose_error(&est, &truth);
        if e.is_wrong_planar() {
            // Named, so a wrong answer can be looked at (the JSON counts them).
            eprintln!(
                "wrong answer: query frame {} on copy {copy}: {:.2} m, {:.1}° off ({} inliers; {})",
                q.frame, e.rte_planar_m, e.rre_yaw_deg, r.inliers, r.reason
            );
            wrong += 1;
        }
    }
    let (p50_ms, p99_ms) = if ms.is_empty() { (0.0, 0.0) } else { (median(&ms), percentile(&ms, 99.0)) };
    Ok(Queried { p50_ms, p99_ms, localised, wrong, answered: ms.len(), refused })
}

/// Bytes of the files under `dir`.
fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    entries
        .flatten()
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => dir_bytes(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}
