//! objloc-server: a map of GPS-keyed tiles in sled, served over gRPC (tonic)
//! and HTTP (axum) from one service layer.
//!
//! `run(grpc, http, service, shutdown)` takes its listeners and one shutdown
//! future, so tests bind port 0 and own the server's lifetime.

pub mod convert;
pub mod error;
pub mod grpc;
pub mod http;
pub mod http_serve;
pub mod json;
pub mod openapi;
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

/// Accepted connections with Nagle's algorithm off: a localisation is one
/// small request and one small answer, and Nagle + delayed ACK would add
/// ~40 ms to each.
fn nodelay(listener: TcpListener) -> impl futures::Stream<Item = std::io::Result<tokio::net::TcpStream>> {
    use futures::StreamExt;
    tokio_stream::wrappers::TcpListenerStream::new(listener).map(|s| {
        let s = s?;
        s.set_nodelay(true)?;
        Ok(s)
    })
}

/// Serves gRPC on `grpc` and HTTP on `http` until `shutdown` resolves, then
/// stops accepting and lets in-flight requests finish.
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
    let mut builder = tonic::transport::Server::builder();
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
        .serve_with_incoming_shutdown(nodelay(grpc), async move {
            let _ = grpc_rx.wait_for(|s| *s).await;
        });
    let header_timeout = std::time::Duration::from_millis(service.settings().http_header_read_timeout_ms);
    let state = http::HttpState { service, metrics: metrics_handle() };
    let router = http::router(state);
    let http_server = async move {
        http_serve::serve(http, router, tls.map(|t| t.acceptor()), header_timeout, rx).await?;
        anyhow::Ok(())
    };
    tokio::spawn(async move {
        shutdown.await;
        let _ = tx.send(true);
    });
    let (g, h) = tokio::join!(grpc_server, http_server);
    g?;
    h?;
    Ok(())
}
