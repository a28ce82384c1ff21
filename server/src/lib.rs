//! objloc-server: a map of GPS-keyed tiles in sled, served over gRPC (tonic)
//! and HTTP (axum) from one service layer.
//!
//! `run(grpc, http, service, shutdown)` takes its listeners and one shutdown
//! future, so tests bind port 0 and own the server's lifetime.

pub mod cluster;
pub mod connections;
pub mod console;
pub mod convert;
pub mod error;
pub mod grpc;
pub mod http;
pub mod http_serve;
pub mod json;
pub mod openapi;
pub mod per_key;
pub mod schema;
pub mod service;
pub mod settings;
pub mod store;
pub mod tls;

use std::future::Future;
use std::sync::{Arc, OnceLock};

use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use objloc_proto::v1::{localizer_server::LocalizerServer, map_admin_server::MapAdminServer};
use tokio::net::TcpListener;

use crate::connections::ConnectionLimits;
use crate::service::Service;

/// The process-wide Prometheus recorder (installed once), with its upkeep:
/// histograms are drained into their summaries every 5 s by a thread of
/// their own, so they stay bounded when nobody scrapes (issue 14).
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let handle = PrometheusBuilder::new()
                .install_recorder()
                .unwrap_or_else(|_| PrometheusBuilder::new().build_recorder().handle());
            let upkeep = handle.clone();
            let spawned = std::thread::Builder::new().name("metrics-upkeep".into()).spawn(move || loop {
                std::thread::sleep(std::time::Duration::from_secs(5));
                upkeep.run_upkeep();
            });
            if let Err(e) = spawned {
                tracing::warn!(error = %e, "metrics upkeep thread did not start: histograms grow until scraped");
            }
            handle
        })
        .clone()
}

/// gRPC's accepted connections: admitted within the connection bounds
/// (others closed at once), with Nagle's algorithm off (a localisation is
/// one small request and one small answer, and Nagle + delayed ACK would add
/// ~40 ms to each). A failing accept (file descriptors exhausted) backs off
/// instead of spinning or ending the server.
fn admitted(
    listener: TcpListener,
    limits: ConnectionLimits,
    handshake: std::time::Duration,
    idle: connections::H2Idle,
) -> impl futures::Stream<Item = std::io::Result<connections::CountedStream>> {
    use futures::StreamExt;
    tokio_stream::wrappers::TcpListenerStream::new(listener).filter_map(move |s| {
        let limits = limits.clone();
        async move {
            let s = match s {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(error = %e, "gRPC accept failed; backing off");
                    tokio::time::sleep(http_serve::ACCEPT_BACKOFF).await;
                    return None;
                }
            };
            let place = limits.admit(s.peer_addr().ok()?)?;
            s.set_nodelay(true).ok()?;
            Some(Ok(connections::CountedStream::new(s, place, handshake, connections::HANDSHAKE_BYTES, idle)))
        }
    })
}

/// Serves gRPC on `grpc` and HTTP on `http` until `shutdown` resolves, then
/// stops accepting and lets in-flight requests finish, for at most
/// `shutdown_grace_ms`.
///
/// # Errors
/// A transport failure of either server.
pub async fn run(
    grpc: TcpListener,
    http: TcpListener,
    service: Arc<Service>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let tls = match (&service.settings().tls_cert, &service.settings().tls_key) {
        (Some(c), Some(k)) => Some(tls::TlsFiles::load(c, k)?),
        _ => None,
    };
    let (tx, rx) = tokio::sync::watch::channel(false);
    let grace_rx = rx.clone();
    let api = grpc::GrpcApi { service: Arc::clone(&service) };
    let max = service.settings().max_request_bytes + 4096;
    let mut grpc_rx = rx.clone();
    // The standard gRPC health service (grpc.health.v1), for load balancers.
    let (health_reporter, health) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<LocalizerServer<grpc::GrpcApi>>().await;
    health_reporter.set_serving::<MapAdminServer<grpc::GrpcApi>>().await;
    // Server reflection (grpcurl, Postman list and call the services without the .proto).
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(objloc_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let settings = service.settings().clone();
    let limits = ConnectionLimits::new(
        settings.max_connections,
        settings.max_connections_per_client,
        settings.max_connections_per_network,
    );
    // A gRPC peer's HTTP/2 preface is its "head": the same bound as HTTP's.
    let handshake = std::time::Duration::from_millis(settings.http_header_read_timeout_ms);
    let h2_idle = connections::H2Idle {
        first_stream_within: std::time::Duration::from_millis(settings.http2_first_stream_timeout_ms),
        idle_for: std::time::Duration::from_millis(settings.http2_idle_timeout_ms),
    };
    let mut builder = tonic::transport::Server::builder()
        .max_concurrent_streams(settings.grpc_max_streams_per_connection)
        // A peer that stops answering pings is dropped (a vanished vehicle's
        // connection otherwise stays open until TCP gives up, hours later).
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(30)))
        .http2_keepalive_timeout(Some(std::time::Duration::from_secs(10)));
    if let Some(t) = &tls {
        builder = builder.tls_config(t.grpc())?;
    }
    let grpc_server = builder
        .trace_fn(|req| {
            // One span per call, named by the caller's x-request-id metadata or a new id.
            let id = service::observe::request_id_or_new(
                req.headers().get(service::observe::REQUEST_ID).and_then(|v| v.to_str().ok()),
            );
            tracing::info_span!("grpc", path = %req.uri().path(), request_id = %id)
        })
        .add_service(health)
        .add_service(reflection)
        .add_service(LocalizerServer::new(api.clone()).max_decoding_message_size(max))
        .add_service(MapAdminServer::new(api).max_decoding_message_size(service.settings().max_upload_bytes))
        .serve_with_incoming_shutdown(admitted(grpc, limits.clone(), handshake, h2_idle), async move {
            let _ = grpc_rx.wait_for(|s| *s).await;
        });
    let header_timeout = std::time::Duration::from_millis(service.settings().http_header_read_timeout_ms);
    let sweep_service = Arc::clone(&service);
    let state = http::HttpState { service, metrics: metrics_handle() };
    let router = http::router(state);
    let http_server = async move {
        http_serve::serve(http, router, tls.map(|t| t.acceptor()), header_timeout, h2_idle, limits, rx).await?;
        anyhow::Ok(())
    };
    tokio::spawn(async move {
        shutdown.await;
        let _ = tx.send(true);
    });
    // A landmark map fuses a drive when it ends; one that goes quiet ends by
    // itself (service/drives.rs).
    let sweeper = tokio::spawn(sweep_service.end_quiet_drives());
    let grace = std::time::Duration::from_millis(settings.shutdown_grace_ms);
    let mut stopping = grace_rx;
    let served = tokio::select! {
        (g, h) = async { tokio::join!(grpc_server, http_server) } => g.map_err(anyhow::Error::from).and(h),
        () = async {
            let _ = stopping.wait_for(|s| *s).await;
            tokio::time::sleep(grace).await;
        } => {
            // Dropping the servers closes what is still open.
            tracing::warn!(grace_ms = settings.shutdown_grace_ms, "shutdown grace over: closing open connections");
            Ok(())
        }
    };
    // The sweeper holds the service (and its store): gone before this returns,
    // so the store can be opened again at once.
    sweeper.abort();
    let _ = sweeper.await;
    served
}
