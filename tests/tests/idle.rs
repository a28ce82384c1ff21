//! What thousands of idle connections cost the server: clients without a
//! token open HTTP/1.1 connections that never send a request, and HTTP/2
//! (gRPC) connections that finish the handshake and then stay silent, from
//! many addresses (each within `max_connections_per_client`). The process's
//! resident memory is read before and with them all open; the total is
//! bounded by `max_connections`, so the per-connection cost is the figure
//! that sizes a node. Its own test binary, so that the RSS is this test's.

mod common;

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::time::Duration;

use common::Server;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpSocket, TcpStream};

fn rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmRSS:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<f64>().unwrap() / 1024.0
}

/// The soft limit on open files (each connection here costs two: both ends
/// live in this process).
fn open_files_limit() -> usize {
    let limits = std::fs::read_to_string("/proc/self/limits").unwrap();
    let line = limits.lines().find(|l| l.starts_with("Max open files")).unwrap();
    line.split_whitespace().nth(3).unwrap().parse().unwrap_or(1024)
}

/// A connection to `to` from 127.0.0.`from` (one address per client).
async fn connect_from(from: u8, to: SocketAddr) -> TcpStream {
    let socket = TcpSocket::new_v4().unwrap();
    socket.bind(SocketAddr::new(IpAddr::V4(Ipv4Addr::new(127, 0, 0, from)), 0)).unwrap();
    socket.connect(to).await.unwrap()
}

/// The HTTP/2 client preface and an empty SETTINGS frame: what a gRPC
/// client sends before its first call.
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn thousands_of_idle_connections_cost_little_memory_each() {
    let per_client = 60usize;
    // Both ends of every connection are in this process: stay well inside
    // the open-file limit.
    let total = (open_files_limit().saturating_sub(256) / 2).min(4_000) / per_client * per_client;
    assert!(total >= 300, "open-file limit {} too low for this test (raise `ulimit -n`)", open_files_limit());
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start(dir.path(), |st| {
        st.max_connections = total + 16;
        st.max_connections_per_client = per_client + 2;
        // Every address here is in 127.0.0.0/24.
        st.max_connections_per_network = 0;
        // Idle HTTP/1.1 connections are dropped after the header timeout:
        // keep them for the length of the measurement.
        st.http_header_read_timeout_ms = 120_000;
    })
    .await;
    assert!(reqwest::get(s.url("/healthz")).await.unwrap().status().is_success());
    tokio::time::sleep(Duration::from_millis(200)).await;
    let before = rss_mib();
    let mut held = Vec::with_capacity(total);
    for i in 0..total {
        let from = 2 + (i / per_client) as u8;
        if i % 2 == 0 {
            held.push(connect_from(from, s.http).await);
        } else {
            let mut tcp = connect_from(from, s.grpc).await;
            tcp.write_all(H2_PREFACE).await.unwrap();
            held.push(tcp);
        }
    }
    tokio::time::sleep(Duration::from_secs(1)).await;
    let with = rss_mib();
    // Served as before while they are all held.
    assert!(reqwest::get(s.url("/healthz")).await.unwrap().status().is_success());
    let per_connection_kib = (with - before) * 1024.0 / total as f64;
    eprintln!(
        "{total} idle connections (half HTTP/1.1 without a request, half HTTP/2 after its preface): RSS {before:.0} \
         → {with:.0} MiB, {per_connection_kib:.1} KiB per connection (both ends, this process)"
    );
    assert!(per_connection_kib < 64.0, "{per_connection_kib:.1} KiB per idle connection");
    drop(held);
    s.stop().await;
}
