//! `objloc soak`: a real `objloc-server --demo` (child process) under mixed
//! load for M minutes — gRPC and HTTP localisations, gRPC streams, uploads
//! and tile deletes (one writer, so the expected map is exact), tile reads,
//! plus hostile clients: fixes a kilometre wide anywhere on Earth, sets of
//! the largest accepted size, undecodable bodies, wrong tokens, request
//! heads that never finish, connections held idle, gRPC peers that send
//! nothing, made-up tokens (issue 26), connections that say hello and then
//! only ping, and a flood of map-wide reads (issue 34). It reports requests,
//! errors by kind, p50/p99 per operation, the server's RSS at start, end and
//! peak, and whether the map equals what was acknowledged: the demo tiles
//! untouched, the soak's own tiles holding exactly the acknowledged
//! keyframes minus the deleted tiles. An error is any answer a well-behaved
//! client did not expect: a 5xx, a refused normal request, a hostile
//! request answered otherwise than refused.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use objloc_client::{keyframe_message, ObjlocClient};
use objloc_core::codec::{Codec, CompactParams};
use objloc_core::geo::TileKey;
use objloc_core::metrics::percentile;
use objloc_demo::Demo;
use objloc_proto::v1 as pb;
use objloc_server::cluster::local::Node;
use serde_json::{json, Value};

const TOKEN: &str = "soak-test-token";
/// The soak's own uploads: the demo drive moved this far north (other tiles).
const SOAK_NORTH_DEG: f64 = 0.02;

/// Arguments of `objloc soak`.
#[derive(clap::Args)]
pub struct Args {
    /// Minutes of load.
    #[arg(long, default_value_t = 10.0)]
    minutes: f64,
    /// The objloc-server binary [default: beside this one].
    #[arg(long)]
    server_bin: Option<PathBuf>,
    /// Write the summary as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
}

#[derive(Default)]
struct Op {
    latencies_ms: Vec<f64>,
    errors: BTreeMap<String, usize>,
}

#[derive(Default)]
struct Tally {
    ops: BTreeMap<&'static str, Op>,
}

type Shared = Arc<Mutex<Tally>>;

fn record(t: &Shared, op: &'static str, start: Instant, outcome: Result<(), String>) {
    let mut t = t.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let o = t.ops.entry(op).or_default();
    match outcome {
        Ok(()) => o.latencies_ms.push(start.elapsed().as_secs_f64() * 1e3),
        Err(kind) => *o.errors.entry(kind).or_default() += 1,
    }
}

fn rss_mib(pid: u32) -> f64 {
    crate::process::status_mib(pid, "VmRSS:")
}

/// Status as an error kind unless it is one of `expected`.
fn expect(status: reqwest::StatusCode, expected: &[u16]) -> Result<(), String> {
    if expected.contains(&status.as_u16()) {
        Ok(())
    } else {
        Err(format!("http {}", status.as_u16()))
    }
}

fn transport(e: impl std::fmt::Display) -> String {
    let s = e.to_string();
    format!("transport: {}", s.chars().take(60).collect::<String>())
}

/// Runs `objloc soak`.
pub fn run(args: Args) -> Result<()> {
    if args.minutes.is_nan() || args.minutes <= 0.0 {
        bail!("--minutes must be > 0");
    }
    let server = match &args.server_bin {
        Some(p) => p.clone(),
        None => std::env::current_exe()?.with_file_name("objloc-server"),
    };
    if !server.is_file() {
        bail!("no objloc-server at {} (build it: cargo build --release -p objloc-server)", server.display());
    }
    let dir = tempfile::tempdir()?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let summary = rt.block_on(soak(&args, &server, dir.path()))?;
    println!("{}", serde_json::to_string_pretty(&summary)?);
    if let Some(p) = &args.json {
        crate::write_json(p, &summary)?;
    }
    if summary["map_equals_acknowledged"] != true || summary["errors"] != 0 {
        bail!("the soak found errors or a map that differs from what was acknowledged");
    }
    Ok(())
}

async fn soak(args: &Args, server: &std::path::Path, dir: &std::path::Path) -> Result<Value> {
    let mut node = Node::alone(server, &dir.join("store"), &["--token", TOKEN, "--demo"])?;
    let http = reqwest::Client::builder().timeout(Duration::from_secs(10)).build()?;
    let url = node.url();
    let start_wait = Instant::now();
    while http.get(format!("{url}/readyz")).send().await.map_or(true, |r| !r.status().is_success()) {
        if node.exited().is_some() || start_wait.elapsed() > Duration::from_secs(60) {
            bail!("the server did not start:\n{}", node.log_tail());
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let pid = node.pid().context("the server runs")?;
    let demo = Arc::new(Demo::load());
    let demo_tiles: Value = http.get(format!("{url}/v1/tiles")).send().await?.json().await?;
    let rss_start = rss_mib(pid);
    let grpc = format!("http://127.0.0.1:{}", node.grpc);
    let stop_at = Instant::now() + Duration::from_secs_f64(args.minutes * 60.0);
    let tally: Shared = Arc::default();
    let codec = Codec::Compact(CompactParams::query());
    let queries: Vec<_> = demo.queries.iter().map(|q| (q.objects.clone(), q.lat, q.lon)).collect();
    let reqs = Arc::new(crate::bench_load::requests_of(&queries, codec, 5.0)?);
    let mut tasks = Vec::new();
    println!("soak: {} min on {url} (pid {pid}), RSS {rss_start:.0} MiB at start", args.minutes);

    // Normal vehicles over gRPC (4) and HTTP (2).
    for w in 0..4 {
        let (tally, reqs) = (Arc::clone(&tally), Arc::clone(&reqs));
        let mut c = ObjlocClient::connect(&grpc, Duration::from_secs(5)).await?;
        c.retries = 0;
        tasks.push(tokio::spawn(async move {
            let mut i = w;
            while Instant::now() < stop_at {
                let t = Instant::now();
                let r = c.localize(reqs[i % reqs.len()].clone()).await.map(|_| ()).map_err(|e| format!("grpc: {e}"));
                record(&tally, "grpc_localize", t, r);
                i += 4;
            }
        }));
    }
    for w in 0..2 {
        let (tally, demo, http, url) = (Arc::clone(&tally), Arc::clone(&demo), http.clone(), url.clone());
        tasks.push(tokio::spawn(async move {
            let mut i = w;
            while Instant::now() < stop_at {
                let q = &demo.queries[i % demo.queries.len()];
                let body = objloc_core::io::http_json::localize_body(&q.objects, q.lat, q.lon, 5.0);
                let t = Instant::now();
                let r = match http.post(format!("{url}/v1/localize")).json(&body).send().await {
                    Ok(r) => expect(r.status(), &[200]),
                    Err(e) => Err(transport(e)),
                };
                record(&tally, "http_localize", t, r);
                i += 2;
            }
        }));
    }
    // A vehicle streaming: 20 queries per stream, one stream after another.
    {
        let (tally, reqs, grpc) = (Arc::clone(&tally), Arc::clone(&reqs), grpc.clone());
        tasks.push(tokio::spawn(async move {
            let Ok(mut client) = pb::localizer_client::LocalizerClient::connect(grpc).await else {
                record(&tally, "grpc_stream", Instant::now(), Err("connect".into()));
                return;
            };
            let mut i = 0usize;
            while Instant::now() < stop_at {
                let items: Vec<pb::LocalizeRequest> = (0..20).map(|k| reqs[(i + k) % reqs.len()].clone()).collect();
                i += 20;
                let t = Instant::now();
                let r = match client.localize_stream(futures::stream::iter(items)).await {
                    Ok(resp) => {
                        let mut s = resp.into_inner();
                        let mut n = 0;
                        let mut bad = None;
                        while let Ok(Some(item)) = s.message().await {
                            n += 1;
                            if item.error.is_some() {
                                bad = Some("item error".to_string());
                            }
                        }
                        match bad {
                            Some(b) => Err(b),
                            None if n == 20 => Ok(()),
                            None => Err(format!("{n} of 20 answers")),
                        }
                    }
                    Err(e) => Err(format!("grpc: {}", e.code())),
                };
                record(&tally, "grpc_stream", t, r);
            }
        }));
    }
    // One writer: uploads of the demo drive moved north (new ids, own tiles) and, every fifth
    // write, a delete of one of those tiles; the expected map follows each acknowledgement.
    let writer = {
        let (tally, demo, http, url) = (Arc::clone(&tally), Arc::clone(&demo), http.clone(), url.clone());
        let mut client = ObjlocClient::connect(&grpc, Duration::from_secs(5)).await?.with_token(TOKEN);
        client.retries = 0;
        tokio::spawn(async move {
            let base = demo.keyframes();
            let mut expected: BTreeMap<TileKey, BTreeSet<u64>> = BTreeMap::new();
            let (mut acked, mut deleted) = (0usize, 0usize);
            let mut round = 0u64;
            while Instant::now() < stop_at {
                round += 1;
                if round.is_multiple_of(5) && !expected.is_empty() {
                    let tile = *expected.keys().nth((round as usize / 5) % expected.len()).expect("a tile");
                    let t = Instant::now();
                    let r = match http.delete(format!("{url}/v1/tiles/{tile}")).bearer_auth(TOKEN).send().await {
                        Ok(r) if r.status().is_success() => {
                            expected.remove(&tile);
                            deleted += 1;
                            Ok(())
                        }
                        Ok(r) => Err(format!("http {}", r.status().as_u16())),
                        Err(e) => Err(transport(e)),
                    };
                    record(&tally, "delete_tile", t, r);
                } else {
                    let chunk: Vec<_> = (0..10)
                        .map(|i| {
                            let mut k = base[((round as usize) * 10 + i) % base.len()].clone();
                            k.id = 5_000_000 + round * 100 + i as u64;
                            k.lat += SOAK_NORTH_DEG;
                            k
                        })
                        .collect();
                    let t = Instant::now();
                    // (A keyframe map stores each upload as it comes: no drive to end.)
                    let r = match client.upload(chunk.iter().map(keyframe_message).collect(), Vec::new()).await {
                        Ok(_) => {
                            for k in &chunk {
                                expected.entry(TileKey::of(k.lat, k.lon)).or_default().insert(k.id);
                            }
                            acked += chunk.len();
                            Ok(())
                        }
                        Err(e) => Err(format!("grpc upload: {e}")),
                    };
                    record(&tally, "upload", t, r);
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            (expected, acked, deleted)
        })
    };
    // An operator's reads.
    {
        let (tally, http, url) = (Arc::clone(&tally), http.clone(), url.clone());
        tasks.push(tokio::spawn(async move {
            while Instant::now() < stop_at {
                let t = Instant::now();
                let r = async {
                    let tiles: Value = http
                        .get(format!("{url}/v1/tiles"))
                        .send()
                        .await
                        .map_err(transport)?
                        .json()
                        .await
                        .map_err(transport)?;
                    if let Some(key) = tiles["tiles"].as_array().and_then(|a| a.first()).and_then(|t| t["key"].as_str())
                    {
                        for path in [format!("/v1/tiles/{key}"), format!("/v1/tiles/{key}/view")] {
                            let r = http.get(format!("{url}{path}")).send().await.map_err(transport)?;
                            // A tile the writer just deleted is a 404: expected.
                            expect(r.status(), &[200, 404])?;
                        }
                    }
                    for path in ["/readyz", "/metrics"] {
                        expect(http.get(format!("{url}{path}")).send().await.map_err(transport)?.status(), &[200])?;
                    }
                    // Where vehicles were needs a token (the operator's here).
                    for path in ["/v1/recent", "/v1/trajectory"] {
                        let r = http.get(format!("{url}{path}")).bearer_auth(TOKEN).send().await.map_err(transport)?;
                        expect(r.status(), &[200])?;
                    }
                    Ok(())
                }
                .await;
                record(&tally, "reads", t, r);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }));
    }
    // Hostile clients, about one request in ten, from another address (127.0.0.2): limits
    // that are per client (failed authentications, connections) are theirs, not the
    // operator's. (Behind a load balancer every client has its address: deploy/README.md.)
    {
        let hostile_ip = std::net::IpAddr::from([127, 0, 0, 2]);
        let http = reqwest::Client::builder().timeout(Duration::from_secs(10)).local_address(hostile_ip).build()?;
        let (tally, url) = (Arc::clone(&tally), url.clone());
        let http_port = node.http;
        tasks.push(tokio::spawn(async move {
            let mut seed = 0x9e37_79b9_7f4a_7c15u64;
            let mut next = move || {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                seed
            };
            let big: Vec<Value> = (0..512)
                .map(|i| json!({"x": (i % 37) as f64 * 1.7 - 30.0, "y": (i / 37) as f64 * 2.3 - 15.0, "z": 0.5, "class": 80}))
                .collect();
            // Idle connections held for the whole soak (well within the per-client bound).
            let mut idle = Vec::new();
            let grpc_port = node.grpc;
            let connect_to = move |port: u16| async move {
                let sock = tokio::net::TcpSocket::new_v4()?;
                sock.bind((hostile_ip, 0).into())?;
                sock.connect(([127, 0, 0, 1], port).into()).await
            };
            let connect = move || connect_to(http_port);
            for _ in 0..24 {
                if let Ok(s) = connect().await {
                    idle.push(s);
                }
            }
            while Instant::now() < stop_at {
                let kind = next() % 8;
                let t = Instant::now();
                let r: Result<(), String> = match kind {
                    // A fix a kilometre wide anywhere: refused (search area) or answered.
                    0 => {
                        let lat = (next() % 16_000) as f64 / 100.0 - 80.0;
                        let lon = (next() % 36_000) as f64 / 100.0 - 180.0;
                        let body = json!({"lat": lat, "lon": lon, "accuracy_m": 1000.0, "objects": big[..20].to_vec()});
                        match http.post(format!("{url}/v1/localize")).json(&body).send().await {
                            Ok(r) => expect(r.status(), &[200, 400]),
                            Err(e) => Err(transport(e)),
                        }
                    }
                    // The largest accepted set.
                    1 => {
                        let body = json!({"lat": 49.0107, "lon": 8.4235, "accuracy_m": 10.0, "objects": big});
                        match http.post(format!("{url}/v1/localize")).json(&body).send().await {
                            Ok(r) => expect(r.status(), &[200]),
                            Err(e) => Err(transport(e)),
                        }
                    }
                    // Undecodable bodies.
                    2 => {
                        let junk: Vec<u8> = (0..(next() % 2000)).map(|_| next() as u8).collect();
                        match http
                            .post(format!("{url}/v1/localize?lat=49.01&lon=8.42"))
                            .header("content-type", "application/octet-stream")
                            .body(junk)
                            .send()
                            .await
                        {
                            Ok(r) => expect(r.status(), &[400]),
                            Err(e) => Err(transport(e)),
                        }
                    }
                    3 => match http.post(format!("{url}/v1/localize")).header("content-type", "application/json").body("{\"lat\": [").send().await {
                        Ok(r) => expect(r.status(), &[400]),
                        Err(e) => Err(transport(e)),
                    },
                    // A wrong token: 401, then 429 once the failed-auth limit is reached.
                    4 => match http.delete(format!("{url}/v1/tiles/17-1-1")).bearer_auth("not-the-token-0000").send().await {
                        Ok(r) => expect(r.status(), &[401, 429]),
                        Err(e) => Err(transport(e)),
                    },
                    // A gRPC peer that connects and sends nothing (closed after the head bound).
                    6 => match connect_to(grpc_port).await {
                        Ok(s) => {
                            idle.push(s);
                            if idle.len() > 40 {
                                idle.drain(24..);
                            }
                            Ok(())
                        }
                        Err(e) => Err(transport(e)),
                    },
                    // A made-up token on a read: counted as no token (its address's budget).
                    7 => {
                        let body = json!({"lat": 49.0107, "lon": 8.4235, "accuracy_m": 10.0, "objects": big[..20].to_vec()});
                        let token = format!("made-up-{:016x}", next());
                        match http.post(format!("{url}/v1/localize")).bearer_auth(token).json(&body).send().await {
                            Ok(r) => expect(r.status(), &[200, 429]),
                            Err(e) => Err(transport(e)),
                        }
                    }
                    // A request head that never finishes (the server drops it after its header timeout).
                    _ => match connect().await {
                        Ok(mut s) => {
                            use tokio::io::AsyncWriteExt;
                            let _ = s.write_all(b"POST /v1/localize HTTP/1.1\r\nHost: x\r\nContent-Le").await;
                            idle.push(s);
                            if idle.len() > 40 {
                                idle.drain(24..);
                            }
                            Ok(())
                        }
                        Err(e) => Err(transport(e)),
                    },
                };
                let op = [
                    "hostile_wide_fix",
                    "hostile_max_set",
                    "hostile_junk_bytes",
                    "hostile_bad_json",
                    "hostile_wrong_token",
                    "hostile_slow_head",
                    "hostile_silent_grpc",
                    "hostile_made_up_token",
                ][kind as usize];
                record(&tally, op, t, r);
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            drop(idle);
        }));
    }
    // Issue 34's floods, from a third address (127.0.0.3): connections that say hello (the
    // HTTP/2 preface and SETTINGS) and then only ping, reconnecting whenever the server
    // closes or pushes one out; and map-wide reads (gRPC Stats, /readyz, /metrics) as fast
    // as two clients can ask. Neither may cost a well-behaved client an answer.
    let flood_ip = std::net::IpAddr::from([127, 0, 0, 3]);
    for _ in 0..32 {
        let (tally, port) = (Arc::clone(&tally), node.grpc);
        tasks.push(tokio::spawn(async move {
            while Instant::now() < stop_at {
                let t = Instant::now();
                let held = hello_and_ping(flood_ip, port, stop_at).await;
                // Refused, closed or pushed out are all this client's due; only a
                // connection the server answered with an error would be an error.
                record(&tally, "hostile_hello_ping", t, held);
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }));
    }
    for _ in 0..2 {
        let (tally, grpc, http_url) = (Arc::clone(&tally), grpc.clone(), url.clone());
        tasks.push(tokio::spawn(async move {
            let http = reqwest::Client::builder().timeout(Duration::from_secs(10)).local_address(flood_ip).build();
            let channel = tonic::transport::Endpoint::from_shared(grpc)
                .map(|e| e.local_address(Some(flood_ip)).connect_timeout(Duration::from_secs(5)));
            let (Ok(http), Ok(endpoint)) = (http, channel) else { return };
            let Ok(channel) = endpoint.connect().await else { return };
            let mut admin = pb::map_admin_client::MapAdminClient::new(channel);
            while Instant::now() < stop_at {
                let t = Instant::now();
                let r = match admin.stats(pb::StatsRequest {}).await {
                    Ok(_) => Ok(()),
                    Err(e) if e.code() == tonic::Code::ResourceExhausted => Ok(()),
                    Err(e) => Err(format!("grpc stats: {}", e.code())),
                };
                record(&tally, "hostile_stats_flood", t, r);
                for path in ["/readyz", "/metrics"] {
                    let t = Instant::now();
                    let r = match http.get(format!("{http_url}{path}")).send().await {
                        Ok(r) => expect(r.status(), &[200, 429]),
                        Err(e) => Err(transport(e)),
                    };
                    record(&tally, "hostile_stats_flood", t, r);
                }
            }
        }));
    }
    // RSS every second, and a progress line.
    let mut rss_max = rss_start;
    let total = Duration::from_secs_f64(args.minutes * 60.0);
    let began = Instant::now();
    while Instant::now() < stop_at {
        tokio::time::sleep(Duration::from_secs(1)).await;
        rss_max = rss_max.max(rss_mib(pid));
        let n: usize = tally
            .lock()
            .map(|t| t.ops.values().map(|o| o.latencies_ms.len() + o.errors.values().sum::<usize>()).sum())
            .unwrap_or(0);
        print!(
            "\r  {:>4.0}/{:.0} s  {n} requests  RSS {:.0} MiB   ",
            began.elapsed().as_secs_f64(),
            total.as_secs_f64(),
            rss_mib(pid)
        );
        let _ = std::io::stdout().flush();
    }
    println!();
    for t in tasks {
        t.await?;
    }
    let (expected, acked, deleted) = writer.await?;
    let rss_end = rss_mib(pid);
    if let Some(status) = node.exited() {
        bail!("the server died during the soak ({status}):\n{}", node.log_tail());
    }

    // The map against what was acknowledged.
    let tiles: Value = http.get(format!("{url}/v1/tiles")).send().await?.json().await?;
    let demo_keys: BTreeSet<String> = demo_tiles["tiles"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|t| t["key"].as_str().map(String::from))
        .collect();
    let mut soak_found: BTreeMap<TileKey, BTreeSet<u64>> = BTreeMap::new();
    let mut demo_now = Vec::new();
    for t in tiles["tiles"].as_array().context("a tile list")? {
        let key = t["key"].as_str().context("a key")?;
        if demo_keys.contains(key) {
            demo_now.push(t.clone());
            continue;
        }
        let d: Value = http.get(format!("{url}/v1/tiles/{key}")).send().await?.json().await?;
        let ids = d["keyframe_list"].as_array().context("keyframes")?.iter().filter_map(|k| k["id"].as_u64()).collect();
        soak_found.insert(TileKey::parse(key).map_err(anyhow::Error::msg)?, ids);
    }
    let demo_untouched = demo_now == demo_tiles["tiles"].as_array().cloned().unwrap_or_default();
    let map_ok = demo_untouched && soak_found == expected;

    let t = tally.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let mut by_op = serde_json::Map::new();
    let mut errors_by_kind: BTreeMap<String, usize> = BTreeMap::new();
    let (mut requests, mut errors) = (0usize, 0usize);
    for (op, o) in &t.ops {
        let e: usize = o.errors.values().sum();
        requests += o.latencies_ms.len() + e;
        errors += e;
        for (k, v) in &o.errors {
            *errors_by_kind.entry(format!("{op}: {k}")).or_default() += v;
        }
        by_op.insert(
            op.to_string(),
            json!({"requests": o.latencies_ms.len() + e, "errors": e,
                "p50_ms": percentile(&o.latencies_ms, 50.0), "p99_ms": percentile(&o.latencies_ms, 99.0)}),
        );
    }
    let localise: Vec<f64> = ["grpc_localize", "http_localize"]
        .iter()
        .filter_map(|op| t.ops.get(op))
        .flat_map(|o| o.latencies_ms.iter().copied())
        .collect();
    Ok(json!({
        "minutes": args.minutes,
        "requests": requests,
        "errors": errors,
        "errors_by_kind": errors_by_kind,
        "p50_ms": percentile(&localise, 50.0),
        "p99_ms": percentile(&localise, 99.0),
        "by_op": by_op,
        "rss_mib_start": rss_start,
        "rss_mib_end": rss_end,
        "rss_mib_max": rss_max,
        "keyframes_acknowledged": acked,
        "tiles_deleted": deleted,
        "demo_tiles_untouched": demo_untouched,
        "map_equals_acknowledged": map_ok,
    }))
}

/// One connection from `from` to the gRPC port that sends the HTTP/2
/// preface, SETTINGS and its ACK, then a PING every 100 ms until the server
/// closes it or `stop` passes. Its end is this client's due either way.
async fn hello_and_ping(from: std::net::IpAddr, port: u16, stop: Instant) -> Result<(), String> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    const HELLO: &[u8] =
        b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00\x00\x00\x00\x04\x01\x00\x00\x00\x00";
    const PING: &[u8] = b"\x00\x00\x08\x06\x00\x00\x00\x00\x00\x01\x02\x03\x04\x05\x06\x07\x08";
    let socket = tokio::net::TcpSocket::new_v4().map_err(transport)?;
    socket.bind((from, 0).into()).map_err(transport)?;
    let Ok(mut peer) = socket.connect(([127, 0, 0, 1], port).into()).await else { return Ok(()) };
    if peer.write_all(HELLO).await.is_err() {
        return Ok(());
    }
    let mut buf = [0u8; 512];
    while Instant::now() < stop {
        match tokio::time::timeout(Duration::from_millis(100), peer.read(&mut buf)).await {
            Ok(Ok(0) | Err(_)) => return Ok(()),
            Ok(Ok(_)) => {}
            Err(_) => {
                if peer.write_all(PING).await.is_err() {
                    return Ok(());
                }
            }
        }
    }
    Ok(())
}
