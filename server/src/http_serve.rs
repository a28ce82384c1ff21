//! The HTTP accept loop, plain or TLS: hyper connections over axum's router
//! with the bounds a client cannot stretch — the request head must arrive
//! within `header_read_timeout` (a slow-loris client holding a connection
//! open with half a head is dropped), the TLS handshake within the same,
//! and a failing accept (file descriptors exhausted) backs off instead of
//! spinning a core, and connections beyond the bounds (`connections.rs`)
//! are closed as they come. Graceful shutdown: stop accepting, let open
//! connections finish their requests (`run` bounds how long).

use std::net::SocketAddr;
use std::time::Duration;

use axum::extract::ConnectInfo;
use axum::Router;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::TcpListener;
use tokio_rustls::TlsAcceptor;

use crate::connections::ConnectionLimits;

/// How long a failed accept waits before the next (EMFILE and friends).
pub const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);

/// Serves `app` on `listener` (through `tls` when given) until `shutdown`
/// turns true.
///
/// # Errors
/// None today (accept errors are logged and backed off); the type leaves
/// room for the listener's own failure.
pub async fn serve(
    listener: TcpListener,
    app: Router,
    tls: Option<TlsAcceptor>,
    header_read_timeout: Duration,
    h2_idle: crate::connections::H2Idle,
    limits: ConnectionLimits,
    mut shutdown: tokio::sync::watch::Receiver<bool>,
) -> std::io::Result<()> {
    let mut connections = tokio::task::JoinSet::new();
    loop {
        let (tcp, peer) = tokio::select! {
            _ = async { shutdown.wait_for(|s| *s).await.is_ok() } => break,
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "accept failed; backing off");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                    continue;
                }
            },
        };
        // Finished connections leave the set as they go, not at shutdown.
        while connections.try_join_next().is_some() {}
        let Some(place) = limits.admit(peer) else { continue }; // dropping `tcp` closes it
        let _ = tcp.set_nodelay(true);
        // Silent until its first byte (then hyper bounds the head): may be
        // pushed out for a new connection when the server is full.
        let tcp = crate::connections::CountedStream::new(tcp, place, header_read_timeout, 1, h2_idle);
        let (tls, app, stop) = (tls.clone(), app.clone(), shutdown.clone());
        connections.spawn(async move {
            match tls {
                None => connection(tcp, peer, app, header_read_timeout, stop).await,
                Some(acceptor) => match tokio::time::timeout(header_read_timeout, acceptor.accept(tcp)).await {
                    Ok(Ok(t)) => connection(t, peer, app, header_read_timeout, stop).await,
                    Ok(Err(e)) => tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                    Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
                },
            }
        });
    }
    while connections.join_next().await.is_some() {}
    Ok(())
}

/// One connection: HTTP/1.1 or HTTP/2, the peer address in each request's
/// extensions (as axum's `ConnectInfo`).
async fn connection<S: AsyncRead + AsyncWrite + Unpin + Send + 'static>(
    io: S,
    peer: SocketAddr,
    app: Router,
    header_read_timeout: Duration,
    mut stop: tokio::sync::watch::Receiver<bool>,
) {
    let service = hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
        req.extensions_mut().insert(ConnectInfo::<SocketAddr>(peer));
        tower::ServiceExt::oneshot(app.clone(), req.map(axum::body::Body::new))
    });
    let mut builder = hyper_util::server::conn::auto::Builder::new(TokioExecutor::new());
    builder.http1().timer(TokioTimer::new()).header_read_timeout(header_read_timeout);
    builder.http2().timer(TokioTimer::new());
    let conn = builder.serve_connection_with_upgrades(TokioIo::new(io), service);
    tokio::pin!(conn);
    tokio::select! {
        _ = conn.as_mut() => {}
        _ = async { stop.wait_for(|s| *s).await.is_ok() } => {
            conn.as_mut().graceful_shutdown();
            let _ = conn.await;
        }
    }
}
