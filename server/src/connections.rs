//! How many connections the server holds: at most `max_connections` in
//! all, `max_connections_per_client` from one IP address and
//! `max_connections_per_network` from one network (/24, /64 for IPv6), on
//! both transports together. A connection over a per-client or per-network
//! bound is closed as soon as it is accepted (counted in
//! `objloc_connections_refused_total`), before a byte is read: thousands of
//! idle sockets from one client cannot take the file descriptors and memory
//! every other vehicle needs.
//!
//! At the total bound a new connection pushes out one that has **done
//! least for longest** (`objloc_connections_evicted_total`), taken from the
//! network that holds the most places: one that has made no request yet —
//! a request being a stream frame of HTTP/2 (HEADERS, DATA; not PING or
//! SETTINGS) or any byte of HTTP/1 — handshake done or not, else the one
//! whose last request is oldest among those with none for
//! [`EVICTABLE_AFTER`]. A handshake alone buys nothing: 4 096 connections
//! that sent the HTTP/2 preface and SETTINGS and then only pings held every
//! place while only silent ones could be pushed out (new clients got 2 of
//! 260 answered). Taking from the largest holder first makes a flood push
//! out its own connections when it reconnects, and a newcomer from a
//! network that holds little push out the flood's. A connection is refused
//! only when every one has made a request within [`EVICTABLE_AFTER`].
//! Behind a load balancer every connection comes from its address: raise
//! the per-client and per-network bounds there (or set them to 0, off) and
//! let the balancer bound clients.

use std::future::Future;
use std::io;
use std::net::{IpAddr, SocketAddr};
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};

use futures::task::AtomicWaker;

use crate::per_key::PerKey;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;

/// A handshaken connection that has made no request for this long may be
/// pushed out for a new one at the total bound: longer than a vehicle's
/// gap between scans (0.1–1 s) and than a localisation takes, so a client
/// that uses its connection keeps it; short against an attacker's
/// reconnect loop, which must then keep 4 096 connections busy to hold them.
pub const EVICTABLE_AFTER: Duration = Duration::from_secs(2);

/// The open connections, counted per client address and per network.
#[derive(Clone)]
pub struct ConnectionLimits {
    inner: Arc<Mutex<Open>>,
    max_total: usize,
    max_per_client: usize,
    max_per_network: usize,
    /// The clock of [`Activity`]'s times.
    epoch: Instant,
}

#[derive(Default)]
struct Open {
    total: usize,
    per_client: PerKey<IpAddr>,
    per_network: PerKey<IpAddr>,
    /// The open connections' activity, to find the one to push out.
    held: Vec<Weak<Activity>>,
    /// Of `total`, those pushed out whose tasks have not closed them yet.
    evicting: usize,
}

/// What a connection has done: whether and when it last made a request,
/// and its eviction (its handshake is `CountedStream`'s: it buys nothing here).
pub struct Activity {
    requested: AtomicBool,
    /// Its network ([`network_of`]), to weigh it by what that network holds.
    net: IpAddr,
    /// Milliseconds since the limits' epoch of its admission or last request.
    last_ms: AtomicU64,
    evicted: AtomicBool,
    waker: AtomicWaker,
    epoch: Instant,
}

impl Activity {
    fn now_ms(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX)
    }

    /// A request (a stream frame, or HTTP/1 bytes) arrived.
    fn touch(&self) {
        self.last_ms.store(self.now_ms(), Ordering::Release);
        self.requested.store(true, Ordering::Release);
    }

    fn evicted(&self) -> bool {
        self.evicted.load(Ordering::Acquire)
    }

    fn requested(&self) -> bool {
        self.requested.load(Ordering::Acquire)
    }

    /// Whether it may be pushed out now: it has asked for nothing yet, or
    /// nothing for [`EVICTABLE_AFTER`].
    fn evictable(&self, now_ms: u64) -> bool {
        let idle = now_ms.saturating_sub(self.last_ms.load(Ordering::Acquire));
        !self.evicted() && (!self.requested() || idle >= EVICTABLE_AFTER.as_millis() as u64)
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
    activity: Arc<Activity>,
}

/// An address's network: its /24 (IPv4, mapped ones included) or its /64.
pub fn network_of(ip: IpAddr) -> IpAddr {
    match ip.to_canonical() {
        IpAddr::V4(v4) => {
            let [a, b, c, _] = v4.octets();
            IpAddr::from([a, b, c, 0])
        }
        IpAddr::V6(v6) => {
            let s = v6.segments();
            IpAddr::from([s[0], s[1], s[2], s[3], 0, 0, 0, 0])
        }
    }
}

impl ConnectionLimits {
    /// Bounds of `max_total` connections, `max_per_client` per address and
    /// `max_per_network` per network (0: no such bound).
    pub fn new(max_total: usize, max_per_client: usize, max_per_network: usize) -> ConnectionLimits {
        ConnectionLimits {
            inner: Arc::new(Mutex::new(Open::default())),
            max_total,
            max_per_client,
            max_per_network,
            epoch: Instant::now(),
        }
    }

    /// Admits a connection from `peer` (at the total bound, in place of
    /// the one that has done least for longest), or `None` when a bound is
    /// reached.
    pub fn admit(&self, peer: SocketAddr) -> Option<Admitted> {
        let ip = peer.ip();
        let net = network_of(ip);
        let mut open = self.inner.lock().expect("connection count lock");
        let refuse = |why: &str| {
            metrics::counter!("objloc_connections_refused_total").increment(1);
            tracing::debug!(%peer, why, "connection refused");
            None
        };
        if self.max_per_client > 0 && open.per_client.get(&ip) >= self.max_per_client {
            return refuse("per-client bound");
        }
        if self.max_per_network > 0 && open.per_network.get(&net) >= self.max_per_network {
            return refuse("per-network bound");
        }
        let now_ms = u64::try_from(self.epoch.elapsed().as_millis()).unwrap_or(u64::MAX);
        let activity = Arc::new(Activity {
            requested: AtomicBool::new(false),
            net,
            last_ms: AtomicU64::new(now_ms),
            evicted: AtomicBool::new(false),
            waker: AtomicWaker::new(),
            epoch: self.epoch,
        });
        // Places of evicted connections come back as their tasks see it
        // (one poll): until then the count may pass the bound by those.
        if open.total - open.evicting >= self.max_total {
            open.held.retain(|a| a.upgrade().is_some_and(|a| !a.evicted()));
            // The largest holder's, one that never asked first, then the longest idle.
            let least = open.held.iter().filter_map(Weak::upgrade).filter(|a| a.evictable(now_ms)).max_by_key(|a| {
                let idle = now_ms.saturating_sub(a.last_ms.load(Ordering::Acquire));
                (open.per_network.get(&a.net), !a.requested(), idle)
            });
            let Some(least) = least else { return refuse("total bound, every connection in use") };
            least.evict();
            open.evicting += 1;
            metrics::counter!("objloc_connections_evicted_total").increment(1);
        }
        open.total += 1;
        open.per_client.add(ip);
        open.per_network.add(net);
        open.held.push(Arc::downgrade(&activity));
        if open.held.len() > 2 * self.max_total.max(16) {
            open.held.retain(|a| a.upgrade().is_some_and(|a| !a.evicted()));
        }
        metrics::gauge!("objloc_connections_open").set(open.total as f64);
        Some(Admitted { limits: self.clone(), ip, activity })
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
        open.evicting -= usize::from(self.activity.evicted());
        open.per_client.remove(&self.ip);
        open.per_network.remove(&network_of(self.ip));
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
/// otherwise 4 100 of them held every place of `max_connections`. Its
/// requests are told to its [`Activity`], and a push-out ends it.
pub struct CountedStream {
    inner: TcpStream,
    admitted: Admitted,
    received: usize,
    /// Bytes that make the handshake: [`HANDSHAKE_BYTES`] on the gRPC port,
    /// 1 on HTTP's (whose head hyper bounds itself).
    handshake_bytes: usize,
    handshake: Option<Pin<Box<tokio::time::Sleep>>>,
    /// A cleartext HTTP/2 connection's frames, to close it once it has
    /// opened no stream for `idle_for` (pings keep it alive otherwise), or
    /// none in `first_stream_within` of its start.
    frames: H2Frames,
    /// Not HTTP/2: where its requests' heads end.
    plain: PlainHeads,
    idle_for: Duration,
    idle: Pin<Box<tokio::time::Sleep>>,
}

/// Requests of a connection that is not cleartext HTTP/2: over HTTP/1 the
/// first head's end (CRLF CRLF: a byte a second before it is no request),
/// then any bytes (a body, the next request); under TLS, whose records are
/// not visible, any bytes.
#[derive(Default)]
struct PlainHeads {
    /// The first byte, once seen (0x16: a TLS handshake record).
    first: Option<u8>,
    /// The last four bytes.
    tail: u32,
    /// A head has ended.
    headed: bool,
}

impl PlainHeads {
    /// Takes `bytes`; returns whether a request was among them.
    fn feed(&mut self, bytes: &[u8]) -> bool {
        let Some(&b0) = bytes.first() else { return false };
        let first = *self.first.get_or_insert(b0);
        if first == 0x16 || self.headed {
            return true;
        }
        for &b in bytes {
            self.tail = (self.tail << 8) | u32::from(b);
            self.headed |= self.tail == 0x0d0a_0d0a;
        }
        self.headed
    }
}

/// How long a cleartext HTTP/2 connection may stay open without streams.
#[derive(Debug, Clone, Copy)]
pub struct H2Idle {
    /// Before its first stream: a client that handshakes opens one at once
    /// (tonic connects when it has a call to make, or reconnects on one).
    pub first_stream_within: Duration,
    /// After a stream, with none since.
    pub idle_for: Duration,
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
    /// `handshake_bytes` within `handshake`, and may be pushed out at once
    /// until it has. As cleartext HTTP/2 it is closed once it has opened no
    /// stream within `h2.first_stream_within`, or none for `h2.idle_for`
    /// since its last (a stream-less connection kept alive by pings holds a
    /// place for nothing).
    pub fn new(
        inner: TcpStream,
        admitted: Admitted,
        handshake: Duration,
        handshake_bytes: usize,
        h2: H2Idle,
    ) -> CountedStream {
        CountedStream {
            inner,
            admitted,
            received: 0,
            handshake_bytes,
            handshake: Some(Box::pin(tokio::time::sleep(handshake))),
            frames: H2Frames::default(),
            plain: PlainHeads::default(),
            idle_for: h2.idle_for,
            idle: Box::pin(tokio::time::sleep(h2.first_stream_within.min(h2.idle_for))),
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
        let activity = &this.admitted.activity;
        activity.waker.register(cx.waker());
        if activity.evicted() {
            metrics::counter!("objloc_connections_pushed_out_total").increment(1);
            return Poll::Ready(Err(io::Error::new(io::ErrorKind::ConnectionReset, "pushed out for a new connection")));
        }
        let read = Pin::new(&mut this.inner).poll_read(cx, buf);
        let got = &buf.filled()[before..];
        if this.frames.h2 == Some(false) {
            if this.plain.feed(got) {
                activity.touch();
            }
        } else {
            if this.frames.h2.is_none() {
                // The bytes that settle it are HTTP/1's (or TLS's) first.
                let _ = this.plain.feed(got);
            }
            if this.frames.feed(got) {
                activity.touch();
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
        // HTTP/1: a request is a head's end, however the bytes arrive.
        let mut heads = PlainHeads::default();
        assert!(!heads.feed(b"G") && !heads.feed(b"ET / HTTP/1.1\r\nHost: x\r\n\r"));
        assert!(heads.feed(b"\n") && heads.feed(b"{\"lat\": 1}"), "then its body, and what follows");
        let mut tls = PlainHeads::default();
        assert!(tls.feed(&[0x16, 3, 1]) && tls.feed(&[0x17]), "TLS: any record");
    }

    /// Marks a connection as having made a request, its last `ago` back.
    fn used(a: &Admitted, ago: Duration) {
        a.activity.requested.store(true, Ordering::Release);
        let now = a.activity.now_ms();
        a.activity.last_ms.store(now.saturating_sub(ago.as_millis() as u64), Ordering::Release);
    }

    #[test]
    fn bounds_per_client_per_network_and_in_all_and_places_come_back() {
        let busy = Duration::ZERO;
        let limits = ConnectionLimits::new(3, 2, 0);
        let a: SocketAddr = "10.0.0.1:1000".parse().unwrap();
        let b: SocketAddr = "10.0.0.2:1000".parse().unwrap();
        let a1 = limits.admit(a).unwrap();
        let a2 = limits.admit(a).unwrap();
        assert!(limits.admit(a).is_none(), "a third from one client");
        let b1 = limits.admit(b).unwrap();
        for c in [&a1, &a2, &b1] {
            used(c, busy);
        }
        assert!(limits.admit(b).is_none(), "a fourth in all, all three in use");
        drop(a1);
        assert_eq!(limits.open(), 2);
        assert!(limits.admit(b).is_some());
        // One /24 holds its share, another network is not affected.
        let nets = ConnectionLimits::new(100, 0, 3);
        let held: Vec<_> = (1..=5u8).filter_map(|i| nets.admit(SocketAddr::from(([10, 0, 0, i], 1)))).collect();
        assert_eq!(held.len(), 3, "three from 10.0.0.0/24");
        assert!(nets.admit("10.0.1.1:1".parse().unwrap()).is_some());
        assert_eq!(network_of("::ffff:10.0.0.7".parse().unwrap()), network_of("10.0.0.9".parse().unwrap()));
        let off = ConnectionLimits::new(10, 0, 0);
        let held: Vec<_> = (0..10).filter_map(|_| off.admit(a)).collect();
        assert_eq!(held.len(), 10);
    }

    #[test]
    fn at_the_bound_the_one_that_did_least_for_longest_makes_room() {
        let mut full = ConnectionLimits::new(3, 0, 0);
        // A clock that has run for a while: "60 s ago" is a time on it.
        full.epoch = Instant::now().checked_sub(Duration::from_secs(600)).unwrap_or(full.epoch);
        let a: SocketAddr = "10.0.0.1:1000".parse().unwrap();
        let (old_request, older_request, recent) =
            (full.admit(a).unwrap(), full.admit(a).unwrap(), full.admit(a).unwrap());
        used(&old_request, Duration::from_secs(30));
        used(&older_request, Duration::from_secs(60));
        used(&recent, Duration::from_millis(100));
        let fourth = full.admit(a).expect("one idle connection makes room");
        assert!(older_request.activity.evicted(), "the one idle longest goes");
        assert!(!old_request.activity.evicted() && !recent.activity.evicted());
        used(&fourth, Duration::ZERO);
        let fifth = full.admit(a).expect("the next idle one");
        assert!(old_request.activity.evicted() && !recent.activity.evicted());
        // Every place in use within EVICTABLE_AFTER: refused.
        used(&fifth, Duration::ZERO);
        assert!(full.admit(a).is_none());
        // A connection that has asked for nothing goes at once, handshake or not.
        drop((old_request, older_request, fourth));
        let handshaken = full.admit(a).unwrap();
        assert!(full.admit(a).is_some() && handshaken.activity.evicted());
    }

    #[test]
    fn the_network_holding_most_gives_up_its_places_first() {
        let flood_net = |i: u8| SocketAddr::from(([10, 0, 0, i], 1));
        let table = ConnectionLimits::new(10, 0, 0);
        // A vehicle that has just connected (no request yet) and nine
        // handshaken connections of one /24 that never ask for anything.
        let vehicle = table.admit("192.168.7.7:1".parse().unwrap()).unwrap();
        let flood: Vec<_> = (1..=9).map(|i| table.admit(flood_net(i)).unwrap()).collect();
        // The flood reconnecting pushes out its own; so does a newcomer.
        let again: Vec<_> = (0..20).map(|i| table.admit(flood_net(i as u8 + 20)).unwrap()).collect();
        let newcomer = table.admit("172.16.0.1:1".parse().unwrap()).unwrap();
        assert!(!vehicle.activity.evicted() && !newcomer.activity.evicted(), "the small holders keep their places");
        assert_eq!(flood.iter().chain(&again).filter(|f| !f.activity.evicted()).count(), 8);
    }
}
