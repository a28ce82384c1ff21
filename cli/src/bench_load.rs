//! `objloc bench-load`: a bounded, loopback load test of `Localize` over
//! gRPC — with the bundled demo queries (they match `objloc-server --demo`),
//! or with every frame of a dataset folder, each with a fix made from the
//! folder's `poses.csv` (its world x, y as east, north of `--origin`).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use objloc_client::ObjlocClient;
use objloc_core::geo::Enu;
use objloc_core::io::{read_poses_csv, Dataset};
use objloc_core::metrics::percentile;
use objloc_core::ObjectSet;
use objloc_demo::{Demo, DEMO_ORIGIN};
use objloc_proto::v1 as pb;
use serde_json::json;

/// Every frame of `dir` with the WGS84 fix of its `poses.csv` pose (x, y
/// east, north of `origin`), or `origin` itself without a `poses.csv`.
fn dataset_queries(dir: &std::path::Path, origin: (f64, f64)) -> Result<Vec<(ObjectSet, f64, f64)>> {
    let frames = Dataset::read_all_frames(dir)?;
    let poses_path = dir.join("poses.csv");
    let poses = if poses_path.is_file() { Some(read_poses_csv(&poses_path)?) } else { None };
    let enu = Enu { lat0: origin.0, lon0: origin.1 };
    let mut out = Vec::with_capacity(frames.len());
    for (frame, set) in frames {
        let (lat, lon) = match &poses {
            None => origin,
            Some(p) => match p.get(&frame) {
                Some(t) => enu.to_geodetic(t.translation.x, t.translation.y),
                None => continue, // no pose, no fix: skipped
            },
        };
        out.push((set, lat, lon));
    }
    println!(
        "{} queries from {} (fixes {})",
        out.len(),
        dir.display(),
        if poses.is_some() { "from poses.csv" } else { "all at --origin: no poses.csv" }
    );
    Ok(out)
}

/// Arguments of `objloc bench-load`.
#[derive(clap::Args)]
pub struct Args {
    /// gRPC endpoint of a server holding the demo map (`objloc-server --demo`);
    /// several, comma-separated (the nodes of a cluster): the clients are
    /// spread over them in turn.
    #[arg(long, value_delimiter = ',', required = true)]
    server: Vec<String>,
    /// Query folder (`frames/*.csv`; fixes from its `poses.csv` when present,
    /// else every fix is `--origin`) [default: the bundled demo queries].
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// WGS84 "lat,lon" of a dataset's world origin [default: the demo map's origin].
    #[arg(long)]
    origin: Option<String>,
    /// Fix accuracy sent with each query, metres.
    #[arg(long, default_value_t = 10.0)]
    accuracy_m: f64,
    /// Clients sending at once.
    #[arg(long, default_value_t = 16)]
    concurrency: usize,
    /// Requests in all.
    #[arg(long, default_value_t = 2000)]
    requests: usize,
    /// Stop after this many seconds whatever is left.
    #[arg(long, default_value_t = 60)]
    max_seconds: u64,
    /// Query codec.
    #[arg(long, value_enum, default_value = "compact")]
    codec: crate::localize::CodecArg,
    /// Write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The server's process id (on this machine): its CPU time per request
    /// (user + system, from /proc, over the run) is reported beside the rate.
    #[arg(long)]
    server_pid: Option<u32>,
}

/// What a load run measured.
pub struct LoadResult {
    /// Latencies of the answered requests, ms.
    pub latencies_ms: Vec<f64>,
    /// Refused or failed requests by kind.
    pub errors: BTreeMap<String, usize>,
    /// Requests sent to each server (in `servers` order).
    pub per_server: Vec<usize>,
    /// Seconds it took.
    pub wall_s: f64,
}

impl LoadResult {
    /// Requests sent.
    pub fn requests(&self) -> usize {
        self.per_server.iter().sum()
    }
}

/// Sends `requests` requests (cycling through `reqs`) from `concurrency`
/// clients spread over `servers` in turn, for at most `max_seconds`.
///
/// # Errors
/// A server that cannot be reached.
pub async fn load(
    servers: &[String],
    reqs: Arc<Vec<pb::LocalizeRequest>>,
    concurrency: usize,
    requests: usize,
    max_seconds: u64,
) -> Result<LoadResult> {
    let mut clients = Vec::new();
    for s in servers {
        clients.push(ObjlocClient::connect(s, Duration::from_secs(5)).await?);
    }
    let next = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let stop_at = Instant::now() + Duration::from_secs(max_seconds);
    let start = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..concurrency.max(1) {
        let server = c % clients.len();
        let (mut client, reqs, next) = (clients[server].clone(), Arc::clone(&reqs), Arc::clone(&next));
        client.retries = 0;
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut errors: BTreeMap<String, usize> = BTreeMap::new();
            loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= requests || Instant::now() > stop_at {
                    break;
                }
                let t = Instant::now();
                match client.localize(reqs[i % reqs.len()].clone()).await {
                    Ok(_) => lat.push(t.elapsed().as_secs_f64() * 1e3),
                    Err(objloc_client::ClientError::Server { code, .. }) => {
                        *errors.entry(format!("{code:?}")).or_default() += 1
                    }
                    Err(e) => *errors.entry(e.to_string()).or_default() += 1,
                }
            }
            (server, lat, errors)
        }));
    }
    let mut out = LoadResult {
        latencies_ms: Vec::new(),
        errors: BTreeMap::new(),
        per_server: vec![0; clients.len()],
        wall_s: 0.0,
    };
    for t in tasks {
        let (server, l, e) = t.await?;
        out.per_server[server] += l.len() + e.values().sum::<usize>();
        out.latencies_ms.extend(l);
        for (k, v) in e {
            *out.errors.entry(k).or_default() += v;
        }
    }
    out.wall_s = start.elapsed().as_secs_f64();
    Ok(out)
}

/// The gRPC requests of demo or dataset queries, each with its fix.
///
/// # Errors
/// A dataset that cannot be read, or a set the codec refuses.
pub fn requests_of(
    queries: &[(ObjectSet, f64, f64)],
    codec: objloc_core::codec::Codec,
    accuracy_m: f64,
) -> Result<Vec<pb::LocalizeRequest>> {
    let fix = |lat, lon| pb::GpsFix { lat, lon, accuracy_m: Some(accuracy_m), heading_deg: None };
    Ok(queries
        .iter()
        .map(|(set, lat, lon)| ObjlocClient::localize_request(set, codec, fix(*lat, *lon), String::new()))
        .collect::<Result<_, _>>()?)
}

/// Runs `objloc bench-load`.
pub fn run(args: Args) -> Result<()> {
    for s in &args.server {
        if !(s.contains("127.0.0.1") || s.contains("localhost") || s.contains("[::1]")) {
            bail!("bench-load only targets loopback servers ({s} is not)");
        }
    }
    let codec = args.codec.codec();
    let queries = match &args.dataset {
        None => Demo::load().queries.into_iter().map(|q| (q.objects, q.lat, q.lon)).collect(),
        Some(dir) => {
            let origin = args.origin.as_deref().map(crate::localize::parse_lat_lon).transpose()?;
            dataset_queries(dir, origin.unwrap_or(DEMO_ORIGIN))?
        }
    };
    if queries.is_empty() {
        bail!("no queries to send");
    }
    let reqs = Arc::new(requests_of(&queries, codec, args.accuracy_m)?);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async {
        let cpu_before = args.server_pid.and_then(crate::process::cpu_s);
        let r = load(&args.server, reqs, args.concurrency, args.requests, args.max_seconds).await?;
        let cpu_after = args.server_pid.and_then(crate::process::cpu_s);
        let (lat, errors, wall) = (&r.latencies_ms, &r.errors, r.wall_s);
        let n_err: usize = errors.values().sum();
        let server_cpu_ms_per_request = match (cpu_before, cpu_after) {
            (Some(a), Some(b)) if lat.len() + n_err > 0 => Some((b - a) * 1e3 / (lat.len() + n_err) as f64),
            _ => None,
        };
        if args.server_pid.is_some() && server_cpu_ms_per_request.is_none() {
            bail!("cannot read /proc/{}/stat: is --server-pid a process on this machine?", args.server_pid.unwrap_or(0));
        }
        let v = json!({
            "server_cpu_ms_per_request": server_cpu_ms_per_request,
            "requests": lat.len() + n_err, "errors": n_err, "errors_by_kind": errors,
            "rps": (lat.len() + n_err) as f64 / wall,
            "p50_ms": percentile(lat, 50.0), "p90_ms": percentile(lat, 90.0), "p99_ms": percentile(lat, 99.0),
            "concurrency": args.concurrency, "codec": codec.name(), "wall_s": wall,
            "servers": args.server, "per_server": r.per_server,
        });
        println!(
            "{} requests in {wall:.2} s: {:.0} req/s · p50 {:.2} ms · p90 {:.2} ms · p99 {:.2} ms · errors {n_err} {:?}",
            v["requests"], v["rps"].as_f64().unwrap_or(0.0), v["p50_ms"].as_f64().unwrap_or(0.0), v["p90_ms"].as_f64().unwrap_or(0.0), v["p99_ms"].as_f64().unwrap_or(0.0), errors
        );
        if let Some(c) = server_cpu_ms_per_request {
            println!("server CPU {c:.3} ms per request (user + system, /proc/{}/stat)", args.server_pid.unwrap_or(0));
        }
        if args.server.len() > 1 {
            println!("per server: {:?}", args.server.iter().zip(&r.per_server).collect::<Vec<_>>());
        }
        if let Some(p) = &args.json {
            crate::write_json(p, &v)?;
        }
        Ok(())
    })
}
