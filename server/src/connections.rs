//! How many connections the server holds: at most `max_connections` in
//! all and `max_connections_per_client` from one IP address, on both
//! transports together. A connection over either bound is closed as soon as
//! it is accepted (counted in `objloc_connections_refused_total`), before a
//! byte is read: thousands of idle sockets from one client cannot take the
//! file descriptors and memory every other vehicle needs. Behind a load
//! balancer every connection comes from its address: raise the per-client
//! bound there (or set it to 0, off) and let the balancer bound clients.

use std::collections::HashMap;
use std::future::Future;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;

/// The open connections, counted per client address.
#[derive(Clone)]
pub struct ConnectionLimits {
    inner: Arc<Mutex<Open>>,
    max_total: usize,
    max_per_client: usize,
}

#[derive(Default)]
struct Open {
    total: usize,
    per_client: HashMap<IpAddr, usize>,
}

/// One admitted connection; dropping it gives its place back.
pub struct Admitted {
    limits: ConnectionLimits,
    ip: IpAddr,
}

impl ConnectionLimits {
    /// Bounds of `max_total` connections and `max_per_client` per address
    /// (0: no per-client bound).
    pub fn new(max_total: usize, max_per_client: usize) -> ConnectionLimits {
        ConnectionLimits { inner: Arc::new(Mutex::new(Open::default())), max_total, max_per_client }
    }

    /// Admits a connection from `peer`, or `None` when a bound is reached.
    pub fn admit(&self, peer: SocketAddr) -> Option<Admitted> {
        let ip = peer.ip();
        let mut open = self.inner.lock().expect("connection count lock");
        let mine = open.per_client.get(&ip).copied().unwrap_or(0);
        if open.total >= self.max_total || (self.max_per_client > 0 && mine >= self.max_per_client) {
            drop(open);
            metrics::counter!("objloc_connections_refused_total").increment(1);
            tracing::debug!(%peer, "connection refused: connection bound reached");
            return None;
        }
        open.total += 1;
        *open.per_client.entry(ip).or_insert(0) += 1;
        metrics::gauge!("objloc_connections_open").set(open.total as f64);
        Some(Admitted { limits: self.clone(), ip })
    }

    /// Connections open now.
    pub fn open(&self) -> usize {
        self.inner.lock().expect("connection count lock").total
    }
}

impl Drop for Admitted {
    fn drop(&mut self) {
        let mut open = self.limits.inner.lock().expect("connection count lock");
        open.total -= 1;
        if let Some(n) = open.per_client.get_mut(&self.ip) {
            *n -= 1;
            if *n == 0 {
                open.per_client.remove(&self.ip);
            }
        }
        metrics::gauge!("objloc_connections_open").set(open.total as f64);
    }
}

/// The bytes a gRPC client sends before its first call: the HTTP/2 client
/// preface (24) and a SETTINGS frame's header (9).
pub const HANDSHAKE_BYTES: usize = 24 + 9;

/// A TCP stream that holds its place while open (the gRPC transport's
/// connection type: tonic serves whatever it is given), and that fails its
/// reads once `handshake` passes before the peer has sent
/// [`HANDSHAKE_BYTES`]: a peer that connects and sends nothing (or a
/// trickle) is closed, as the HTTP port closes one that sends no head —
/// otherwise 4 100 of them held every place of `max_connections`.
pub struct CountedStream {
    inner: TcpStream,
    _admitted: Admitted,
    received: usize,
    handshake: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl CountedStream {
    /// `stream`, holding `admitted` until it closes; its peer must send its
    /// handshake within `handshake`.
    pub fn new(inner: TcpStream, admitted: Admitted, handshake: std::time::Duration) -> CountedStream {
        CountedStream {
            inner,
            _admitted: admitted,
            received: 0,
            handshake: Some(Box::pin(tokio::time::sleep(handshake))),
        }
    }
}

impl tonic::transport::server::Connected for CountedStream {
    type ConnectInfo = tonic::transport::server::TcpConnectInfo;

    fn connect_info(&self) -> Self::ConnectInfo {
        self.inner.connect_info()
    }
}

impl AsyncRead for CountedStream {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let this = &mut *self;
        let read = Pin::new(&mut this.inner).poll_read(cx, buf);
        if let Some(deadline) = this.handshake.as_mut() {
            let got = buf.filled().len() - before;
            this.received += got;
            if this.received >= HANDSHAKE_BYTES {
                this.handshake = None;
            } else if got == 0 && deadline.as_mut().poll(cx).is_ready() {
                metrics::counter!("objloc_connections_handshake_timeouts_total").increment(1);
                return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "no HTTP/2 handshake in time")));
            }
        }
        read
    }
}

impl AsyncWrite for CountedStream {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.inner.is_write_vectored()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_per_client_and_in_all_and_places_come_back() {
        let limits = ConnectionLimits::new(3, 2);
        let a: SocketAddr = "10.0.0.1:1000".parse().unwrap();
        let b: SocketAddr = "10.0.0.2:1000".parse().unwrap();
        let a1 = limits.admit(a).unwrap();
        let _a2 = limits.admit(a).unwrap();
        assert!(limits.admit(a).is_none(), "a third from one client");
        let _b1 = limits.admit(b).unwrap();
        assert!(limits.admit(b).is_none(), "a fourth in all");
        drop(a1);
        assert_eq!(limits.open(), 2);
        assert!(limits.admit(b).is_some());
        let off = ConnectionLimits::new(10, 0);
        let held: Vec<_> = (0..10).filter_map(|_| off.admit(a)).collect();
        assert_eq!(held.len(), 10);
    }
}
