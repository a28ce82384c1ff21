//! The whole round trip of a localisation, per transport and encoding, on a
//! real loopback connection: message bytes as sent (protobuf + the 5-byte
//! gRPC frame; HTTP bodies) and the TCP payload bytes per request after the
//! first (HTTP/2 headers after HPACK has learnt them; HTTP/1.1 headers), both
//! directions, counted by a relay between client and server.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use objloc_client::ObjlocClient;
use objloc_core::codec::answer::ANSWER_CONTENT_TYPE;
use objloc_core::codec::{encode, Codec, CompactParams};
use objloc_demo::Demo;
use objloc_proto::v1 as pb;
use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// One transport and encoding.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RoundTrip {
    /// Request message (protobuf + frame) or HTTP body, mean bytes.
    pub request_bytes: f64,
    /// Response message or HTTP body, mean bytes.
    pub response_bytes: f64,
    /// TCP payload bytes per request after the first, both directions.
    pub wire_bytes_per_request: f64,
    /// Of the queries sent, how many came back localised.
    pub localised_pct: f64,
}

/// The four the issue names, beside each other.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RoundTrips {
    /// gRPC, compact query (`CompactParams::query`), compact answer.
    pub grpc_compact: RoundTrip,
    /// gRPC, wire13 query, full answer (the paper's encoding).
    pub grpc_wire13: RoundTrip,
    /// HTTP/1.1 octet-stream compact query, compact answer.
    pub http_octet: RoundTrip,
    /// HTTP/1.1 JSON query and JSON answer.
    pub http_json: RoundTrip,
}

/// A relay 127.0.0.1:port → `target` counting the bytes it forwards.
async fn counting_relay(target: std::net::SocketAddr, counter: Arc<AtomicU64>) -> Result<std::net::SocketAddr> {
    let listener = TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    tokio::spawn(async move {
        while let Ok((client, _)) = listener.accept().await {
            let counter = Arc::clone(&counter);
            tokio::spawn(async move {
                let Ok(server) = TcpStream::connect(target).await else { return };
                let _ = client.set_nodelay(true);
                let _ = server.set_nodelay(true);
                let (cr, cw) = client.into_split();
                let (sr, sw) = server.into_split();
                tokio::join!(pump(cr, sw, Arc::clone(&counter)), pump(sr, cw, counter));
            });
        }
    });
    Ok(addr)
}

/// Copies `from` to `to` until either side closes, counting the bytes.
async fn pump(mut from: impl AsyncReadExt + Unpin, mut to: impl AsyncWriteExt + Unpin, counter: Arc<AtomicU64>) {
    let mut buf = vec![0u8; 16 << 10];
    while let Ok(n) = from.read(&mut buf).await {
        if n == 0 || to.write_all(&buf[..n]).await.is_err() {
            break;
        }
        counter.fetch_add(n as u64, Ordering::Relaxed);
    }
}

/// Waits until the relay has counted the whole exchange (the client has its
/// answer when the last bytes pass the relay, but the count trails by a task switch).
async fn settled(counter: &AtomicU64) -> u64 {
    let mut last = counter.load(Ordering::Relaxed);
    loop {
        tokio::time::sleep(Duration::from_millis(5)).await;
        let now = counter.load(Ordering::Relaxed);
        if now == last {
            return now;
        }
        last = now;
    }
}

struct Query {
    set: objloc_core::ObjectSet,
    lat: f64,
    lon: f64,
}

async fn grpc_round_trip(
    grpc: std::net::SocketAddr,
    queries: &[Query],
    codec: Codec,
    compact: bool,
) -> Result<RoundTrip> {
    let counter = Arc::new(AtomicU64::new(0));
    let relay = counting_relay(grpc, Arc::clone(&counter)).await?;
    let mut client = ObjlocClient::connect(&format!("http://{relay}"), Duration::from_secs(5)).await?;
    let (mut req_bytes, mut resp_bytes, mut localised, mut after_first) = (0usize, 0usize, 0usize, 0u64);
    for (i, q) in queries.iter().enumerate() {
        let fix = pb::GpsFix { lat: q.lat, lon: q.lon, accuracy_m: Some(10.0), heading_deg: None };
        let mut req = ObjlocClient::localize_request(&q.set, codec, fix, String::new())?;
        req.compact_answer = compact;
        let a = client.localize(req).await?;
        req_bytes += a.request_bytes;
        resp_bytes += a.response_bytes;
        localised += usize::from(match &a.compact {
            Some(c) => c.pose.is_some(),
            None => a.response.status == pb::localize_response::Status::Localised as i32,
        });
        if i == 0 {
            after_first = settled(&counter).await;
        }
    }
    let total = settled(&counter).await;
    Ok(summary(queries.len(), req_bytes, resp_bytes, total - after_first, localised))
}

fn summary(n: usize, req: usize, resp: usize, wire_after_first: u64, localised: usize) -> RoundTrip {
    RoundTrip {
        request_bytes: req as f64 / n as f64,
        response_bytes: resp as f64 / n as f64,
        wire_bytes_per_request: wire_after_first as f64 / (n - 1).max(1) as f64,
        localised_pct: 100.0 * localised as f64 / n as f64,
    }
}

/// One HTTP/1.1 request on a kept-alive connection: (response body, bytes on the wire both ways).
async fn http_exchange(
    stream: &mut TcpStream,
    target: &str,
    content_type: &str,
    accept: &str,
    body: &[u8],
) -> Result<(Vec<u8>, usize)> {
    let head = format!(
        "POST {target} HTTP/1.1\r\nhost: objloc\r\ncontent-type: {content_type}\r\naccept: {accept}\r\ncontent-length: {}\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes()).await?;
    stream.write_all(body).await?;
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let header_end = loop {
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            bail!("the server closed the connection");
        }
        buf.extend_from_slice(&chunk[..n]);
        if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break p + 4;
        }
    };
    let headers = String::from_utf8_lossy(&buf[..header_end]).to_ascii_lowercase();
    if !headers.starts_with("http/1.1 200") {
        bail!("HTTP answer {}", headers.lines().next().unwrap_or(""));
    }
    let length: usize = headers
        .lines()
        .find_map(|l| l.strip_prefix("content-length:"))
        .and_then(|v| v.trim().parse().ok())
        .context("no content-length in the answer")?;
    while buf.len() < header_end + length {
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            bail!("the server closed the connection mid-answer");
        }
        buf.extend_from_slice(&chunk[..n]);
    }
    Ok((buf[header_end..header_end + length].to_vec(), head.len() + body.len() + buf.len()))
}

async fn http_round_trip(http: std::net::SocketAddr, queries: &[Query], json: bool) -> Result<RoundTrip> {
    let mut stream = TcpStream::connect(http).await?;
    stream.set_nodelay(true)?;
    let (mut req_bytes, mut resp_bytes, mut localised, mut wire_after_first) = (0usize, 0usize, 0usize, 0u64);
    for (i, q) in queries.iter().enumerate() {
        let (body, wire) = if json {
            let body = serde_json::to_vec(&objloc_core::io::http_json::localize_body(&q.set, q.lat, q.lon, 10.0))?;
            req_bytes += body.len();
            let (answer, wire) =
                http_exchange(&mut stream, "/v1/localize", "application/json", "application/json", &body).await?;
            let v: serde_json::Value = serde_json::from_slice(&answer)?;
            localised += usize::from(v["status"] == "localised");
            (answer, wire)
        } else {
            let body = encode(&q.set, Codec::Compact(CompactParams::query()))?;
            req_bytes += body.len();
            let target = format!("/v1/localize?lat={}&lon={}&accuracy_m=10", q.lat, q.lon);
            let (answer, wire) =
                http_exchange(&mut stream, &target, "application/octet-stream", ANSWER_CONTENT_TYPE, &body).await?;
            let a = objloc_core::codec::answer::decode_answer(&answer)?;
            localised += usize::from(a.pose.is_some());
            (answer, wire)
        };
        resp_bytes += body.len();
        if i > 0 {
            wire_after_first += wire as u64;
        }
    }
    Ok(summary(queries.len(), req_bytes, resp_bytes, wire_after_first, localised))
}

/// Measures the four round trips with the bundled demo map and queries on an
/// in-process server (the demo's queries localise against its map, so the
/// answers have their real, localised size).
pub fn measure() -> Result<RoundTrips> {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async {
        let tmp = tempfile::tempdir()?;
        let settings = objloc_server::settings::Settings { data_dir: tmp.path().to_owned(), ..Default::default() };
        let store = objloc_server::store::SledStore::open(tmp.path())?;
        let service = Arc::new(objloc_server::service::Service::new(Arc::new(store), settings)?);
        let demo = Demo::load();
        let keyframes: Vec<objloc_server::service::KeyframeRequest> =
            demo.keyframes().into_iter().map(Into::into).collect();
        let drives = objloc_server::service::drives_of(&keyframes);
        service.upload_as(&objloc_server::service::Actor::system("bench"), keyframes, drives).await?;
        let grpc = TcpListener::bind("127.0.0.1:0").await?;
        let http = TcpListener::bind("127.0.0.1:0").await?;
        let (grpc_addr, http_addr) = (grpc.local_addr()?, http.local_addr()?);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(objloc_server::run(grpc, http, service, async move {
            let _ = stopped.await;
        }));
        let queries: Vec<Query> =
            demo.queries.iter().map(|q| Query { set: q.objects.clone(), lat: q.lat, lon: q.lon }).collect();
        let out = RoundTrips {
            grpc_compact: grpc_round_trip(grpc_addr, &queries, Codec::Compact(CompactParams::query()), true).await?,
            grpc_wire13: grpc_round_trip(grpc_addr, &queries, Codec::Wire13, false).await?,
            http_octet: http_round_trip(http_addr, &queries, false).await?,
            http_json: http_round_trip(http_addr, &queries, true).await?,
        };
        let _ = stop.send(());
        server.await??;
        Ok(out)
    })
}
