//! How many connections the server holds: at most `max_connections` in
//! all and `max_connections_per_client` from one IP address, on both
//! transports together. A connection over the per-client bound is closed as
//! soon as it is accepted (counted in `objloc_connections_refused_total`),
//! before a byte is read: thousands of idle sockets from one client cannot
//! take the file descriptors and memory every other vehicle needs. At the
//! total bound a new connection pushes out the oldest **silent** one — one
//! that has not sent its handshake yet (`objloc_connections_evicted_total`)
//! — and is refused only when none is silent: a real client handshakes in
//! milliseconds, a silent one holds a place without having asked for
//! anything, and the oldest is the nearest its handshake deadline anyway
//! (4 100 silent sockets from 65 addresses otherwise locked every other
//! client out). Behind a load balancer every connection comes from its
//! address: raise the per-client bound there (or set it to 0, off) and let
//! the balancer bound clients.

use std::collections::VecDeque;
use std::future::Future;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, Weak};

use futures::task::AtomicWaker;

use crate::per_key::PerKey;
use std::task::{Context, Poll};
use std::time::Duration;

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
    per_client: PerKey<IpAddr>,
    /// Connections in the order they came, to find the oldest silent one.
    arrivals: VecDeque<Weak<Quiet>>,
    /// Of `total`, those pushed out whose tasks have not closed them yet.
    evicting: usize,
}

/// Whether a connection has been heard from, and its eviction.
#[derive(Default)]
pub struct Quiet {
    heard: AtomicBool,
    evicted: AtomicBool,
    waker: AtomicWaker,
}

impl Quiet {
    fn silent(&self) -> bool {
        !self.heard.load(Ordering::Acquire) && !self.evicted.load(Ordering::Acquire)
    }

    fn evict(&self) {
        self.evicted.store(true, Ordering::Release);
        self.waker.wake();
    }
}

/// One admitted connection; dropping it gives its place back.
pub struct Admitted {
    limits: ConnectionLimits,
    ip: IpAddr,
    quiet: Arc<Quiet>,
}

impl ConnectionLimits {
    /// Bounds of `max_total` connections and `max_per_client` per address
    /// (0: no per-client bound).
    pub fn new(max_total: usize, max_per_client: usize) -> ConnectionLimits {
        ConnectionLimits { inner: Arc::new(Mutex::new(Open::default())), max_total, max_per_client }
    }

    /// Admits a connection from `peer` (at the total bound, in place of
    /// the oldest silent one), or `None` when a bound is reached.
    pub fn admit(&self, peer: SocketAddr) -> Option<Admitted> {
        let ip = peer.ip();
        let mut open = self.inner.lock().expect("connection count lock");
        let mine = open.per_client.get(&ip);
        let refuse = |why: &str| {
            metrics::counter!("objloc_connections_refused_total").increment(1);
            tracing::debug!(%peer, why, "connection refused");
            None
        };
        if self.max_per_client > 0 && mine >= self.max_per_client {
            return refuse("per-client bound");
        }
        // Places of evicted connections come back as their tasks see it
        // (one poll): until then the count may pass the bound by those.
        if open.total - open.evicting >= self.max_total {
            let oldest =
                std::iter::from_fn(|| open.arrivals.pop_front()).find_map(|q| q.upgrade().filter(|q| q.silent()));
            let Some(oldest) = oldest else { return refuse("total bound, no silent connection to push out") };
            oldest.evict();
            open.evicting += 1;
            metrics::counter!("objloc_connections_evicted_total").increment(1);
        }
        open.total += 1;
        open.per_client.add(ip);
        let quiet = Arc::new(Quiet::default());
        open.arrivals.push_back(Arc::downgrade(&quiet));
        if open.arrivals.len() > 2 * self.max_total.max(16) {
            open.arrivals.retain(|q| q.upgrade().is_some_and(|q| q.silent()));
        }
        metrics::gauge!("objloc_connections_open").set(open.total as f64);
        Some(Admitted { limits: self.clone(), ip, quiet })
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
        open.evicting -= usize::from(self.quiet.evicted.load(Ordering::Acquire));
        open.per_client.remove(&self.ip);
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
    admitted: Admitted,
    received: usize,
    /// Bytes that make the handshake: [`HANDSHAKE_BYTES`] on the gRPC port,
    /// 1 on HTTP's (whose head hyper bounds itself).
    handshake_bytes: usize,
    handshake: Option<Pin<Box<tokio::time::Sleep>>>,
    /// A cleartext HTTP/2 connection's frames, to close it once it has
    /// opened no stream for `idle_for` (pings keep it alive otherwise).
    frames: H2Frames,
    idle_for: Duration,
    idle: Pin<Box<tokio::time::Sleep>>,
}

/// The HTTP/2 client preface.
const H2_PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";

/// Reads a client's HTTP/2 frame headers off its bytes: whether it is
/// HTTP/2 at all (its first bytes the preface; under TLS they are not, and
/// this stays off) and when it last sent a frame of a stream (HEADERS,
/// DATA, CONTINUATION, RST_STREAM — not PING or SETTINGS).
#[derive(Default)]
struct H2Frames {
    /// `None` until the preface is settled; then whether it matched.
    h2: Option<bool>,
    preface_seen: usize,
    header: [u8; 9],
    header_have: usize,
    payload_left: usize,
}

impl H2Frames {
    /// Takes `bytes`; returns whether a stream frame was among them.
    fn feed(&mut self, mut bytes: &[u8]) -> bool {
        let mut stream_frame = false;
        while !bytes.is_empty() {
            match self.h2 {
                Some(false) => return false,
                None => {
                    let n = (H2_PREFACE.len() - self.preface_seen).min(bytes.len());
                    if bytes[..n] != H2_PREFACE[self.preface_seen..self.preface_seen + n] {
                        self.h2 = Some(false);
                        return false;
                    }
                    self.preface_seen += n;
                    bytes = &bytes[n..];
                    if self.preface_seen == H2_PREFACE.len() {
                        self.h2 = Some(true);
                    }
                }
                Some(true) if self.payload_left > 0 => {
                    let n = self.payload_left.min(bytes.len());
                    self.payload_left -= n;
                    bytes = &bytes[n..];
                }
                Some(true) => {
                    let n = (9 - self.header_have).min(bytes.len());
                    self.header[self.header_have..self.header_have + n].copy_from_slice(&bytes[..n]);
                    self.header_have += n;
                    bytes = &bytes[n..];
                    if self.header_have == 9 {
                        let h = self.header;
                        self.payload_left = (usize::from(h[0]) << 16) | (usize::from(h[1]) << 8) | usize::from(h[2]);
                        stream_frame |= matches!(h[3], 0 | 1 | 3 | 9);
                        self.header_have = 0;
                    }
                }
            }
        }
        stream_frame
    }
}

impl CountedStream {
    /// `stream`, holding `admitted` until it closes; its peer must send
    /// `handshake_bytes` within `handshake`, and is silent (may be pushed
    /// out) until it has. As cleartext HTTP/2 it is closed once it has sent
    /// no stream frame for `idle_for` (a stream-less connection kept alive by
    /// pings holds a place for nothing).
    pub fn new(
        inner: TcpStream,
        admitted: Admitted,
        handshake: Duration,
        handshake_bytes: usize,
        idle_for: Duration,
    ) -> CountedStream {
        CountedStream {
            inner,
            admitted,
            received: 0,
            handshake_bytes,
            handshake: Some(Box::pin(tokio::time::sleep(handshake))),
            frames: H2Frames::default(),
            idle_for,
            idle: Box::pin(tokio::time::sleep(idle_for)),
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
        let quiet = &this.admitted.quiet;
        if this.handshake.is_some() {
            quiet.waker.register(cx.waker());
            if quiet.evicted.load(Ordering::Acquire) {
                return Poll::Ready(Err(io::Error::new(io::ErrorKind::ConnectionReset, "pushed out while silent")));
            }
        }
        let read = Pin::new(&mut this.inner).poll_read(cx, buf);
        if this.frames.h2 != Some(false) {
            if this.frames.feed(&buf.filled()[before..]) {
                this.idle.as_mut().reset(tokio::time::Instant::now() + this.idle_for);
            }
            if this.frames.h2 == Some(true) && read.is_pending() && this.idle.as_mut().poll(cx).is_ready() {
                metrics::counter!("objloc_connections_idle_closed_total").increment(1);
                return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "no HTTP/2 stream for too long")));
            }
        }
        if let Some(deadline) = this.handshake.as_mut() {
            let got = buf.filled().len() - before;
            this.received += got;
            if this.received >= this.handshake_bytes {
                this.handshake = None;
                quiet.heard.store(true, Ordering::Release);
            } else if got == 0 && deadline.as_mut().poll(cx).is_ready() {
                metrics::counter!("objloc_connections_handshake_timeouts_total").increment(1);
                return Poll::Ready(Err(io::Error::new(io::ErrorKind::TimedOut, "no handshake in time")));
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
    fn http2_frames_are_read_off_the_bytes_pings_are_not_streams() {
        let mut f = H2Frames::default();
        let settings = [0u8, 0, 0, 4, 0, 0, 0, 0, 0];
        let ping = [0u8, 0, 8, 6, 0, 0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8];
        let headers = [0u8, 0, 2, 1, 4, 0, 0, 0, 1, 0x82, 0x86];
        assert!(!f.feed(&H2_PREFACE[..10]) && f.h2.is_none());
        assert!(!f.feed(&H2_PREFACE[10..]) && f.h2 == Some(true));
        assert!(!f.feed(&settings) && !f.feed(&ping[..5]) && !f.feed(&ping[5..]), "SETTINGS and PING open no stream");
        assert!(f.feed(&headers), "HEADERS do");
        let mut http1 = H2Frames::default();
        assert!(!http1.feed(b"GET / HTTP/1.1\r\n") && http1.h2 == Some(false));
    }

    #[test]
    fn bounds_per_client_and_in_all_and_places_come_back() {
        let limits = ConnectionLimits::new(3, 2);
        let a: SocketAddr = "10.0.0.1:1000".parse().unwrap();
        let b: SocketAddr = "10.0.0.2:1000".parse().unwrap();
        let a1 = limits.admit(a).unwrap();
        let _a2 = limits.admit(a).unwrap();
        assert!(limits.admit(a).is_none(), "a third from one client");
        let b1 = limits.admit(b).unwrap();
        for heard in [&a1, &_a2, &b1] {
            heard.quiet.heard.store(true, Ordering::Release);
        }
        assert!(limits.admit(b).is_none(), "a fourth in all, none of the three silent");
        drop(a1);
        assert_eq!(limits.open(), 2);
        assert!(limits.admit(b).is_some());
        // At the bound the oldest silent connection makes room.
        let full = ConnectionLimits::new(2, 0);
        let (first, second) = (full.admit(a).unwrap(), full.admit(a).unwrap());
        second.quiet.heard.store(true, Ordering::Release);
        let third = full.admit(b).expect("the oldest silent one is pushed out");
        assert!(first.quiet.evicted.load(Ordering::Acquire) && !second.quiet.evicted.load(Ordering::Acquire));
        third.quiet.heard.store(true, Ordering::Release);
        assert!(full.admit(b).is_none(), "the evicted one's place is taken, the others are heard");
        drop((first, second, third));
        let off = ConnectionLimits::new(10, 0);
        let held: Vec<_> = (0..10).filter_map(|_| off.admit(a)).collect();
        assert_eq!(held.len(), 10);
    }
}
