//! `objloc cluster-demo`: a three-node cluster on loopback, for real — a
//! `nats-server -js` and three `objloc-server --cluster` nodes (child
//! processes, own data folders and ports). The demo map is uploaded to node
//! 1 in batches, each batch's replication lag to nodes 2 and 3 measured
//! (acknowledged on node 1 → applied on the node, its `/readyz` polled
//! every millisecond); the demo queries are localised on every node; node 3
//! is killed with -9 while a second drive streams in and restarted; then
//! every node's map is compared, keyframe id by keyframe id (lost:
//! acknowledged but missing; duplicated: present twice). Last, a load test
//! over the three nodes and over one, with each node's CPU time per
//! request (from /proc). Prints a summary; `--json` writes it.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use objloc_client::{keyframe_message, ObjlocClient};
use objloc_core::codec::{Codec, CompactParams};
use objloc_core::metrics::percentile;
use objloc_demo::Demo;
use objloc_server::cluster::local::{nats_server_binary, Nats, Node};
use serde_json::{json, Value};

const TOKEN: &str = "cluster-demo-token";

/// Arguments of `objloc cluster-demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Nodes to start.
    #[arg(long, default_value_t = 3)]
    nodes: usize,
    /// Keyframes per upload (one cluster write each).
    #[arg(long, default_value_t = 10)]
    batch: usize,
    /// Localisations of the load test (0: none).
    #[arg(long, default_value_t = 20000)]
    load_requests: usize,
    /// The objloc-server binary [default: beside this one].
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// The nats-server binary [default: OBJLOC_NATS_SERVER, else .nats/bin from scripts/setup-nats.sh].
    #[arg(long)]
    nats_server: Option<PathBuf>,
    /// Write the summary as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// The second drive of step 3 (the same frames under new ids).
const SECOND_DRIVE: &str = "kitti00-demo-second";

fn server_bin(args: &Args) -> Result<PathBuf> {
    if let Some(p) = &args.server_bin {
        return Ok(p.clone());
    }
    let exe = std::env::current_exe()?;
    let p = exe.with_file_name("objloc-server");
    if !p.is_file() {
        bail!("no objloc-server beside {} (build it: cargo build --release -p objloc-server)", exe.display());
    }
    Ok(p)
}

async fn readyz(http: &reqwest::Client, node: &Node) -> Option<Value> {
    http.get(format!("{}/readyz", node.url())).send().await.ok()?.json().await.ok()
}

fn applied(r: &Value) -> u64 {
    r["cluster"]["applied_sequence"].as_u64().unwrap_or(0)
}

async fn wait_ready(http: &reqwest::Client, node: &mut Node) -> Result<()> {
    let start = Instant::now();
    loop {
        if readyz(http, node).await.is_some_and(|r| r["ready"] == true) {
            return Ok(());
        }
        if let Some(status) = node.exited() {
            bail!("a node exited ({status}):\n{}", node.log_tail());
        }
        if start.elapsed() > Duration::from_secs(60) {
            bail!("a node did not get ready in 60 s:\n{}", node.log_tail());
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// Waits until `node` has applied `sequence`; how long that took, ms.
async fn wait_applied(http: &reqwest::Client, node: &Node, sequence: u64, from: Instant) -> Result<f64> {
    loop {
        if readyz(http, node).await.is_some_and(|r| applied(&r) >= sequence) {
            return Ok(from.elapsed().as_secs_f64() * 1e3);
        }
        if from.elapsed() > Duration::from_secs(60) {
            bail!("a node did not apply sequence {sequence} in 60 s:\n{}", node.log_tail());
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
}

/// Keyframe ids per node, with how often each is there.
async fn ids(http: &reqwest::Client, node: &Node) -> Result<BTreeMap<u64, usize>> {
    let tiles: Value = http.get(format!("{}/v1/tiles", node.url())).send().await?.json().await?;
    let mut out = BTreeMap::new();
    for t in tiles["tiles"].as_array().context("a tile list")? {
        let key = t["key"].as_str().context("a tile key")?;
        let d: Value = http.get(format!("{}/v1/tiles/{key}", node.url())).send().await?.json().await?;
        for k in d["keyframe_list"].as_array().context("a keyframe list")? {
            *out.entry(k["id"].as_u64().context("an id")?).or_default() += 1;
        }
    }
    Ok(out)
}

/// CPU seconds (user + system) a process has used, from /proc.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the command's closing parenthesis; utime and stime are 14th and 15th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0 // USER_HZ: 100 on Linux
}

/// Runs `objloc cluster-demo`.
pub fn run(args: Args) -> Result<()> {
    if args.nodes < 2 {
        bail!("a cluster needs at least 2 nodes");
    }
    let server = server_bin(&args)?;
    let nats_bin = match &args.nats_server {
        Some(p) => p.clone(),
        None => nats_server_binary()?,
    };
    let dir = tempfile::tempdir()?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let summary = rt.block_on(demo(&args, &server, &nats_bin, dir.path()))?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    if let Some(p) = &args.json {
        crate::write_json(p, &summary)?;
    }
    if summary["converged"] != true || summary["lost"] != 0 || summary["duplicated"] != 0 {
        bail!("the cluster did not converge to one map with every acknowledged keyframe once");
    }
    Ok(())
}

async fn demo(
    args: &Args,
    server: &std::path::Path,
    nats_bin: &std::path::Path,
    dir: &std::path::Path,
) -> Result<Value> {
    let http = reqwest::Client::builder().timeout(Duration::from_secs(10)).build()?;
    let nats = Nats::start(nats_bin, &dir.join("nats")).context("starting nats-server")?;
    println!("nats-server -js on {}", nats.url());
    let mut nodes = Vec::new();
    for i in 1..=args.nodes {
        let mut n =
            Node::start(server, &dir.join(format!("node{i}")), &nats.url(), &format!("node{i}"), &["--token", TOKEN])?;
        wait_ready(&http, &mut n).await?;
        nodes.push(n);
    }
    println!("{} nodes ready (HTTP ports {:?})", nodes.len(), nodes.iter().map(|n| n.http).collect::<Vec<_>>());
    let demo = Demo::load();
    let keyframes = demo.keyframes();
    let grpc = |n: &Node| format!("http://127.0.0.1:{}", n.grpc);
    let mut writer = ObjlocClient::connect(&grpc(&nodes[0]), Duration::from_secs(5)).await?.with_token(TOKEN);

    // 1. The demo map, uploaded to node 1 a batch at a time; each batch's lag to every other node.
    let mut lags = Vec::new();
    let mut expected: Vec<u64> = Vec::new();
    let n_chunks = keyframes.len().div_ceil(args.batch.max(1));
    for (i, chunk) in keyframes.chunks(args.batch.max(1)).enumerate() {
        let msgs: Vec<_> = chunk.iter().map(keyframe_message).collect();
        // The last batch ends the drive: a landmark map fuses it then.
        let close = if i + 1 == n_chunks { vec![objloc_demo::DEMO_DRIVE.to_string()] } else { Vec::new() };
        let answer = writer.upload(msgs, close).await?;
        let acked = Instant::now();
        expected.extend(chunk.iter().map(|k| k.id));
        for n in &nodes[1..] {
            lags.push(wait_applied(&http, n, answer.map_sequence, acked).await?);
        }
    }
    println!(
        "demo map: {} keyframes in {} uploads to node 1; replication lag p50 {:.2} ms, p99 {:.2} ms ({} samples)",
        keyframes.len(),
        keyframes.len().div_ceil(args.batch.max(1)),
        percentile(&lags, 50.0),
        percentile(&lags, 99.0),
        lags.len()
    );

    // 2. The demo queries on every node.
    let codec = Codec::Compact(CompactParams::query());
    let queries: Vec<_> = demo.queries.iter().map(|q| (q.objects.clone(), q.lat, q.lon)).collect();
    let reqs = Arc::new(crate::bench_load::requests_of(&queries, codec, 5.0)?);
    let mut localised_per_node = Vec::new();
    for n in &nodes {
        let mut c = ObjlocClient::connect(&grpc(n), Duration::from_secs(5)).await?;
        let mut ok = 0;
        for r in reqs.iter() {
            if c.localize(r.clone()).await?.response.status
                == objloc_proto::v1::localize_response::Status::Localised as i32
            {
                ok += 1;
            }
        }
        localised_per_node.push(ok);
    }
    println!("localised per node (of {}): {localised_per_node:?}", reqs.len());

    // 3. A second drive streams in (the same frames under new ids); the last node is killed -9 in the middle and restarted.
    let last = nodes.len() - 1;
    let second: Vec<_> = keyframes
        .iter()
        .map(|k| {
            let mut k = k.clone();
            k.id += 1_000_000;
            k.drive = SECOND_DRIVE.to_string();
            k
        })
        .collect();
    let chunks: Vec<_> = second.chunks(args.batch.max(1)).collect();
    let mut killed_at = None;
    for (i, chunk) in chunks.iter().enumerate() {
        let close = if i + 1 == chunks.len() { vec![SECOND_DRIVE.to_string()] } else { Vec::new() };
        writer.upload(chunk.iter().map(keyframe_message).collect(), close).await?;
        expected.extend(chunk.iter().map(|k| k.id));
        if i == chunks.len() / 3 {
            killed_at = readyz(&http, &nodes[last]).await.map(|r| applied(&r));
            nodes[last].kill9();
        }
        if i == 2 * chunks.len() / 3 {
            nodes[last].restart()?;
        }
    }
    wait_ready(&http, &mut nodes[last]).await?;
    let target = applied(&readyz(&http, &nodes[0]).await.context("node 1 answers")?);
    for n in &nodes {
        wait_applied(&http, n, target, Instant::now()).await?;
    }
    println!("node {} killed -9 at applied sequence {killed_at:?}, restarted; all at sequence {target}", last + 1);

    // 4. One map everywhere, every acknowledged keyframe once.
    let mut lost = 0;
    let mut duplicated = 0;
    let mut maps = Vec::new();
    for n in &nodes {
        let have = ids(&http, n).await?;
        lost += expected.iter().filter(|id| !have.contains_key(id)).count();
        duplicated += have.values().filter(|&&c| c > 1).count();
        maps.push(have);
    }
    let converged = maps.windows(2).all(|w| w[0] == w[1]);
    let (records, stream_last) = objloc_server::cluster::local::stream_state(&nats.url(), "objloc_map").await?;

    // 5. Load over all nodes, then over node 1 alone: throughput and CPU per request.
    let mut load = Value::Null;
    if args.load_requests > 0 {
        let all: Vec<String> = nodes.iter().map(grpc).collect();
        let mut runs = Vec::new();
        for servers in [all.clone(), vec![all[0].clone()]] {
            let pids: Vec<u32> = nodes.iter().filter_map(Node::pid).collect();
            let before: Vec<f64> = pids.iter().map(|&p| cpu_s(p)).collect();
            let r = crate::bench_load::load(&servers, Arc::clone(&reqs), 8 * servers.len(), args.load_requests, 120)
                .await?;
            let cpu: Vec<f64> = pids.iter().zip(&before).map(|(&p, b)| cpu_s(p) - b).collect();
            let cpu_ms_per_request: Vec<f64> = cpu
                .iter()
                .zip(r.per_server.iter().chain(std::iter::repeat(&0)))
                .map(|(c, &n)| if n > 0 { c * 1e3 / n as f64 } else { 0.0 })
                .take(servers.len())
                .collect();
            let rps = r.requests() as f64 / r.wall_s;
            println!(
                "load over {} node(s): {rps:.0} req/s, p50 {:.2} ms, p99 {:.2} ms, CPU ms per request per node {cpu_ms_per_request:.3?}, errors {:?}",
                servers.len(),
                percentile(&r.latencies_ms, 50.0),
                percentile(&r.latencies_ms, 99.0),
                r.errors
            );
            runs.push(json!({"nodes": servers.len(), "requests": r.requests(), "rps": rps,
                "p50_ms": percentile(&r.latencies_ms, 50.0), "p99_ms": percentile(&r.latencies_ms, 99.0),
                "per_node": r.per_server, "cpu_ms_per_request_per_node": cpu_ms_per_request, "errors": r.errors}));
        }
        load = json!({"cores": std::thread::available_parallelism().map_or(0, |n| n.get()), "runs": runs});
    }
    Ok(json!({
        "nodes": nodes.len(),
        "records": records,
        "converged": converged,
        "replication_lag_ms_p50": percentile(&lags, 50.0),
        "replication_lag_ms_p99": percentile(&lags, 99.0),
        "replication_lag_samples": lags.len(),
        "localised_per_node": localised_per_node,
        "queries": reqs.len(),
        "keyframes_acknowledged": expected.len(),
        "map_sequence": target,
        "stream_sequence": stream_last,
        "killed_node_at_sequence": killed_at,
        "lost": lost,
        "duplicated": duplicated,
        "load": load,
    }))
}
