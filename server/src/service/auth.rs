//! Who is calling: bearer tokens checked in constant time, and the ids that
//! stand for a caller in logs, audit records and rate limits (a token's
//! fingerprint, never the token; else the peer address). Two kinds of
//! token: an **operator**'s (writes, and every read) and a **viewer**'s
//! (reads only, among them what follows vehicles: `/v1/recent` and the
//! trajectory, which need one of the two always).
//!
//! Failed attempts are counted (`objloc_auth_failures_total`, every one),
//! logged (a few a window with the fingerprint of the token tried, the rest
//! as one count: 100 000 guesses cannot flood the log) and budgeted **per
//! address first, then per network** (/24, /64 for IPv6): an address or
//! network that spent its budget waits, right token or not (checking would
//! tell its guesser which guess was right), and its refused attempts are
//! charged to nobody else. Only then is the token checked; a right one is
//! accepted whatever others have done — one address's flood of wrong tokens
//! locked every operator out when a budget shared by all came first. The
//! budget of all peers together bounds only the work failures make (their
//! checks, logs, metrics): past it a wrong token is refused as rate-limited.

use std::net::{IpAddr, SocketAddr};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::rate_limit::RateLimiter;

/// The key of the failure budget all peers share.
const ALL: &str = "all";
/// A network's failure budget, in addresses' budgets: a few hosts of one
/// office or NAT may mistype a token; a guesser renting a /24 gets this
/// many addresses' worth of guesses, not 256.
const NETWORK_SHARE: f64 = 8.0;
use crate::error::ServiceError;

/// What a transport knows of the caller, before any check.
#[derive(Debug, Clone, Default)]
pub struct Caller {
    /// The `authorization` header or metadata, as sent.
    pub authorization: Option<String>,
    /// The peer's address, when the transport knows it.
    pub peer: Option<SocketAddr>,
}

impl Caller {
    /// The bearer token, if the header has one.
    fn token(&self) -> Option<&str> {
        self.authorization.as_deref().and_then(|h| h.strip_prefix("Bearer "))
    }

    /// The key failed attempts are limited by: the peer address (a guesser
    /// changes tokens, not addresses).
    fn peer_key(&self) -> String {
        self.peer.map_or_else(|| "unknown".to_string(), |p| format!("peer:{}", p.ip()))
    }

    /// The peer's network ([`crate::connections::network_of`]: its /24, or /64).
    fn network_key(&self) -> String {
        match self.peer.map(|p| crate::connections::network_of(p.ip())) {
            None => "unknown".to_string(),
            Some(net @ IpAddr::V4(_)) => format!("net:{net}/24"),
            Some(net @ IpAddr::V6(_)) => format!("net:{net}/64"),
        }
    }
}

/// Whom a request's budgets (rate limit, share of the work) are kept under:
/// what was verified of its caller — a checked token's fingerprint, or the
/// peer address.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct ClientKey(pub String);

/// Who made a write, for the audit log: a fingerprint of the token (never
/// the token itself), or a named internal actor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Actor(pub String);

impl Actor {
    /// An internal actor (e.g. the demo loader).
    pub fn system(name: &str) -> Actor {
        Actor(format!("system:{name}"))
    }

    /// The owner number of what it opens (a drive): its token
    /// fingerprint's 32 bits, 0 for an internal actor.
    pub fn owner(&self) -> u32 {
        self.0.strip_prefix("token:").and_then(|h| u32::from_str_radix(h, 16).ok()).unwrap_or(0)
    }
}

/// The id of a token in logs, audit records and rate limits (never the token).
pub fn token_id(token: &str) -> String {
    format!("token:{:08x}", objloc_core::hash::fnv1a64(token.as_bytes()) >> 32)
}

/// Equality in time independent of the content (a token's length is not a secret).
fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Whether `token` is one of `tokens`; every one is compared (the time
/// says nothing of which, or whether, one matched).
fn any_of(tokens: &[String], token: &str) -> bool {
    tokens.iter().fold(false, |hit, t| ct_eq(t.as_bytes(), token.as_bytes()) | hit)
}

/// Failed attempts logged one by one per [`LOG_WINDOW`]; the rest of the
/// window's are counted and told in one line (the metric counts every one).
const LOG_SAMPLES: u64 = 5;
/// The window of [`LOG_SAMPLES`].
const LOG_WINDOW: Duration = Duration::from_secs(10);

/// What a request needs of its caller's token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Need {
    /// An operator's token (writes).
    Operator,
    /// An operator's or a viewer's.
    Viewer,
}

/// The failure budgets, per address, per network and for all peers.
#[derive(Debug, Clone, Copy)]
pub struct FailureBudget {
    /// Failed attempts per second per address, after `burst`.
    pub per_address_per_s: f64,
    /// The burst of an address (a network's is [`NETWORK_SHARE`] × it).
    pub burst: f64,
    /// Failed attempts per second of all peers (burst: 10 s of it) that
    /// are checked and logged; past it wrong tokens are refused unchecked.
    pub all_per_s: f64,
}

/// The tokens, whether reads need one, and the limits on failures.
pub struct Auth {
    operators: Vec<String>,
    viewers: Vec<String>,
    auth_reads: bool,
    address_failures: RateLimiter,
    network_failures: RateLimiter,
    all_failures: RateLimiter,
    log: Mutex<FailureLog>,
}

/// This window's failure log: when it began, lines written, lines held back.
struct FailureLog {
    since: Instant,
    logged: u64,
    held: u64,
}

impl Auth {
    /// Checks against `operators` (writes and reads) and `viewers` (reads);
    /// reads need a token too when `auth_reads`; failures within `budget`.
    pub fn new(operators: Vec<String>, viewers: Vec<String>, auth_reads: bool, budget: FailureBudget) -> Auth {
        let per_network = budget.per_address_per_s * NETWORK_SHARE;
        Auth {
            operators,
            viewers,
            auth_reads,
            address_failures: RateLimiter::new(budget.per_address_per_s, budget.burst),
            network_failures: RateLimiter::new(per_network, budget.burst * NETWORK_SHARE),
            all_failures: RateLimiter::new(budget.all_per_s, (10.0 * budget.all_per_s).max(1.0)),
            log: Mutex::new(FailureLog { since: Instant::now(), logged: 0, held: 0 }),
        }
    }

    /// A failed check: counted, logged (a sample per window, the rest as a
    /// count), charged to its address, its network and all.
    fn failed(&self, caller: &Caller, why: &'static str) -> ServiceError {
        metrics::counter!("objloc_auth_failures_total").increment(1);
        self.log_failure(caller, why);
        let address = self.address_failures.check(&caller.peer_key());
        let network = self.network_failures.check(&caller.network_key());
        let all = self.all_failures.check(ALL);
        address.and(network).and(all).err().unwrap_or(ServiceError::Unauthenticated(why))
    }

    /// An attempt from an address or network whose budget is spent: not
    /// checked, counted and logged, charged to nobody else.
    fn refused(&self, caller: &Caller, limited: &RateLimiter) -> ServiceError {
        metrics::counter!("objloc_auth_failures_total").increment(1);
        self.log_failure(caller, "too many failed attempts");
        ServiceError::RateLimited(limited.rate_per_s())
    }

    fn log_failure(&self, caller: &Caller, why: &'static str) {
        let mut log = self.log.lock().expect("auth log lock");
        if log.since.elapsed() >= LOG_WINDOW {
            if log.held > 0 {
                tracing::warn!(
                    failures = log.held,
                    window_s = log.since.elapsed().as_secs(),
                    "authentication failed {} more times (not logged one by one)",
                    log.held
                );
            }
            *log = FailureLog { since: Instant::now(), logged: 0, held: 0 };
        }
        if log.logged < LOG_SAMPLES {
            log.logged += 1;
            let tried = caller.token().map_or_else(|| "none".to_string(), token_id);
            tracing::warn!(peer = %caller.peer_key(), token = %tried, why, "authentication failed");
        } else {
            log.held += 1;
        }
    }

    /// Checks the caller's token against those `need` accepts; its id.
    fn verify(&self, caller: &Caller, need: Need) -> Result<String, ServiceError> {
        if self.operators.is_empty() && (need == Need::Operator || self.viewers.is_empty()) {
            return Err(ServiceError::Unauthenticated(match need {
                Need::Operator => "this server has no write tokens configured",
                Need::Viewer => "this server has no operator or viewer tokens configured: this read is off",
            }));
        }
        // Its own address's budget, then its network's, before any check.
        if self.address_failures.exhausted(&caller.peer_key()) {
            return Err(self.refused(caller, &self.address_failures));
        }
        if self.network_failures.exhausted(&caller.network_key()) {
            return Err(self.refused(caller, &self.network_failures));
        }
        let Some(token) = caller.token() else {
            return Err(self.failed(caller, "missing 'authorization: Bearer <token>'"));
        };
        let operator = any_of(&self.operators, token);
        let viewer = any_of(&self.viewers, token);
        match (need, operator, viewer) {
            (_, true, _) | (Need::Viewer, _, true) => Ok(token_id(token)),
            (Need::Operator, false, true) => Err(self.failed(caller, "a viewer's token: writes need an operator's")),
            _ => Err(self.failed(caller, "wrong token")),
        }
    }

    /// Checks a write's bearer token (`Authorization: Bearer <token>`): an
    /// operator's.
    ///
    /// # Errors
    /// [`ServiceError::Unauthenticated`] when missing or wrong (a viewer's
    /// included), or when the server has no operator tokens (writes are then
    /// disabled); [`ServiceError::RateLimited`] while the caller's address
    /// or network has spent its failures.
    pub fn write(&self, caller: &Caller) -> Result<Actor, ServiceError> {
        self.verify(caller, Need::Operator).map(Actor)
    }

    /// Checks the token of a read that follows vehicles (where they were
    /// localised, where the map's drives went): an operator's or a viewer's,
    /// always.
    ///
    /// # Errors
    /// As [`Auth::write`].
    pub fn view(&self, caller: &Caller) -> Result<ClientKey, ServiceError> {
        self.verify(caller, Need::Viewer).map(ClientKey)
    }

    /// Checks a read's token when reads require one (an operator's or a
    /// viewer's), and names the client its budgets are kept under: a
    /// token's fingerprint once the token is checked, else the peer address
    /// — a made-up token counts as none (counted against the token it
    /// claims, it would skip every limit).
    ///
    /// # Errors
    /// As [`Auth::view`] when reads need a token.
    pub fn read(&self, caller: &Caller) -> Result<ClientKey, ServiceError> {
        if self.auth_reads {
            return self.view(caller);
        }
        Ok(match caller.token() {
            Some(t) if any_of(&self.operators, t) || any_of(&self.viewers, t) => ClientKey(token_id(t)),
            _ => ClientKey(caller.peer_key()),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bearer(t: &str) -> Caller {
        Caller { authorization: Some(format!("Bearer {t}")), peer: None }
    }

    fn budget(per_address_per_s: f64, burst: f64, all_per_s: f64) -> FailureBudget {
        FailureBudget { per_address_per_s, burst, all_per_s }
    }

    fn operator_only(auth_reads: bool, b: FailureBudget) -> Auth {
        Auth::new(vec!["operator-token".into()], Vec::new(), auth_reads, b)
    }

    #[test]
    fn writes_need_a_right_token_and_reads_only_when_asked() {
        let auth = operator_only(false, budget(0.0, 1.0, 0.0));
        assert_eq!(auth.write(&bearer("operator-token")).unwrap(), Actor(token_id("operator-token")));
        for wrong in [bearer("operator-tokeN"), bearer("operator"), Caller::default()] {
            assert!(matches!(auth.write(&wrong), Err(ServiceError::Unauthenticated(_))));
        }
        let basic = Caller { authorization: Some("Basic b3BlcmF0b3ItdG9rZW4=".into()), peer: None };
        assert!(auth.write(&basic).is_err());
        assert!(auth.read(&Caller::default()).is_ok());
        let strict = operator_only(true, budget(0.0, 1.0, 0.0));
        assert!(strict.read(&Caller::default()).is_err() && strict.read(&bearer("operator-token")).is_ok());
        let none = Auth::new(Vec::new(), Vec::new(), false, budget(0.0, 1.0, 0.0));
        assert!(none.write(&bearer("anything-at-all")).is_err());
        assert!(none.view(&bearer("anything-at-all")).is_err(), "no tokens: what follows vehicles is off");
    }

    #[test]
    fn a_viewer_reads_and_follows_but_never_writes() {
        let auth = Auth::new(vec!["operator-token".into()], vec!["viewer-token".into()], true, budget(0.0, 1.0, 0.0));
        assert!(auth.view(&bearer("viewer-token")).is_ok() && auth.view(&bearer("operator-token")).is_ok());
        assert!(auth.read(&bearer("viewer-token")).is_ok());
        assert!(matches!(auth.write(&bearer("viewer-token")), Err(ServiceError::Unauthenticated(_))));
        assert!(matches!(auth.view(&Caller::default()), Err(ServiceError::Unauthenticated(_))));
        assert!(matches!(auth.view(&bearer("viewer-tokeN")), Err(ServiceError::Unauthenticated(_))));
        // Open reads: what follows vehicles still needs a token.
        let open = Auth::new(vec!["operator-token".into()], vec!["viewer-token".into()], false, budget(0.0, 1.0, 0.0));
        assert!(open.read(&Caller::default()).is_ok() && open.view(&Caller::default()).is_err());
    }

    #[test]
    fn a_guesser_is_slowed_to_the_failure_rate_whatever_tokens_it_tries() {
        let auth = operator_only(false, budget(0.001, 5.0, 0.0));
        let peer = Some("10.0.0.9:5000".parse().unwrap());
        let guess = |i: usize| Caller { authorization: Some(format!("Bearer guess-{i:08}")), peer };
        let outcomes: Vec<ServiceError> = (0..50).map(|i| auth.write(&guess(i)).unwrap_err()).collect();
        let refused = outcomes.iter().filter(|e| matches!(e, ServiceError::Unauthenticated(_))).count();
        let limited = outcomes.iter().filter(|e| matches!(e, ServiceError::RateLimited(_))).count();
        assert_eq!((refused, limited), (5, 45), "the burst, then rate-limited");
        // The right token from that peer waits too; another peer is not affected.
        let right = Caller { authorization: Some("Bearer operator-token".into()), peer };
        assert!(matches!(auth.write(&right), Err(ServiceError::RateLimited(_))));
        let other = Caller { peer: Some("10.0.0.10:5000".parse().unwrap()), ..right };
        assert!(auth.write(&other).is_ok());
    }

    #[test]
    fn one_address_flooding_wrong_tokens_locks_out_nobody_else() {
        // The defaults' shape: 1/s per address (burst 10), 20/s in all.
        let auth = operator_only(false, budget(1.0, 10.0, 20.0));
        let flood = Caller { authorization: Some("Bearer wrong".into()), peer: Some("10.0.0.66:1".parse().unwrap()) };
        for _ in 0..10_000 {
            assert!(auth.write(&flood).is_err());
        }
        // Its neighbours in the /24, and everyone else, are checked as ever.
        for peer in ["10.0.0.1:1", "10.0.0.67:2", "192.168.1.1:3"] {
            let operator =
                Caller { authorization: Some("Bearer operator-token".into()), peer: Some(peer.parse().unwrap()) };
            assert!(auth.write(&operator).is_ok(), "{peer}");
            let typo = Caller { authorization: Some("Bearer operator-tokem".into()), ..operator };
            assert!(
                matches!(auth.write(&typo), Err(ServiceError::Unauthenticated(_))),
                "{peer}: a typo is told as one"
            );
        }
    }

    #[test]
    fn many_addresses_spend_their_networks_budget_and_a_right_token_is_never_refused_for_others() {
        // 2 failures/s in all (burst 20), 1/s per address (burst 2: a network's 16).
        let auth = operator_only(false, budget(1.0, 2.0, 2.0));
        let guess = |i: u32| Caller {
            authorization: Some(format!("Bearer guess-{i}")),
            peer: Some(SocketAddr::from(([10, 1, (i >> 8) as u8, i as u8], 4000))),
        };
        // 200 addresses of one /24 (and a few of the next): the network's 16
        // failures are checked, the rest refused unchecked.
        let outcomes: Vec<ServiceError> = (0..200).map(|i| auth.write(&guess(i)).unwrap_err()).collect();
        let checked = outcomes.iter().filter(|e| matches!(e, ServiceError::Unauthenticated(_))).count();
        assert!((15..=17).contains(&checked), "{checked} of 200 guesses from one /24 checked");
        // That network waits, right token or not; an operator elsewhere does not.
        let inside = Caller { authorization: Some("Bearer operator-token".into()), peer: guess(250).peer };
        assert!(matches!(auth.write(&inside), Err(ServiceError::RateLimited(_))));
        // Guesses from 1 000 networks spend the budget of all ...
        for i in 0..1_000u32 {
            let peer = SocketAddr::from(([10, 2 + (i >> 8) as u8, i as u8, 1], 4000));
            let _ = auth.write(&Caller { authorization: Some(format!("Bearer g-{i}")), peer: Some(peer) });
        }
        let wrong = Caller { authorization: Some("Bearer nope".into()), peer: Some("172.16.0.1:1".parse().unwrap()) };
        assert!(matches!(auth.write(&wrong), Err(ServiceError::RateLimited(_))), "all's budget is spent");
        // ... and an operator on a fresh address is checked before it.
        let fresh =
            Caller { authorization: Some("Bearer operator-token".into()), peer: Some("172.16.9.9:1".parse().unwrap()) };
        assert!(auth.write(&fresh).is_ok());
    }

    #[test]
    fn networks_are_slash_24_and_slash_64() {
        let at = |a: &str| Caller { authorization: None, peer: Some(a.parse().unwrap()) }.network_key();
        assert_eq!(at("10.1.2.3:1"), "net:10.1.2.0/24");
        assert_eq!(at("[::ffff:10.1.2.3]:1"), "net:10.1.2.0/24", "a mapped IPv4 address is IPv4");
        assert_eq!(at("[2001:db8:1:2:3:4:5:6]:1"), "net:2001:db8:1:2::/64");
    }

    #[test]
    fn a_hundred_thousand_guesses_from_as_many_addresses_log_a_few_lines() {
        #[derive(Clone, Default)]
        struct Bytes(std::sync::Arc<std::sync::atomic::AtomicUsize>);
        impl std::io::Write for Bytes {
            fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
                self.0.fetch_add(buf.len(), std::sync::atomic::Ordering::Relaxed);
                Ok(buf.len())
            }
            fn flush(&mut self) -> std::io::Result<()> {
                Ok(())
            }
        }
        let bytes = Bytes::default();
        let writer = bytes.clone();
        let subscriber = tracing_subscriber::fmt().with_ansi(false).with_writer(move || writer.clone()).finish();
        let auth = operator_only(false, budget(1.0, 10.0, 20.0));
        let refused = tracing::subscriber::with_default(subscriber, || {
            (0..100_000u32)
                .filter(|i| {
                    let peer = SocketAddr::from(([10, (i >> 16) as u8, (i >> 8) as u8, *i as u8], 4000));
                    let guess = Caller { authorization: Some(format!("Bearer guess-{i}")), peer: Some(peer) };
                    auth.write(&guess).is_err()
                })
                .count()
        });
        assert_eq!(refused, 100_000);
        let logged = bytes.0.load(std::sync::atomic::Ordering::Relaxed);
        assert!(logged > 0 && logged < 10_000, "{logged} bytes of log for 100 000 failures");
    }

    #[test]
    fn ids_never_contain_the_token_and_budgets_follow_what_was_verified() {
        let id = token_id("a-secret-token");
        assert!(id.starts_with("token:") && !id.contains("secret"));
        assert_ne!(Actor(id.clone()).owner(), 0);
        assert_eq!(Actor::system("demo").owner(), 0);
        let auth = Auth::new(vec!["a-secret-token".into()], Vec::new(), false, budget(0.0, 1.0, 0.0));
        let peer = Some("10.1.2.3:4444".parse().unwrap());
        let known = Caller { authorization: Some("Bearer a-secret-token".into()), peer };
        assert_eq!(auth.read(&known).unwrap(), ClientKey(id));
        // A made-up token is no token: its budget is its address's.
        let made_up = Caller { authorization: Some("Bearer made-up-9f3a".into()), peer };
        assert_eq!(auth.read(&made_up).unwrap(), ClientKey("peer:10.1.2.3".into()));
        assert_eq!(auth.read(&Caller { authorization: None, peer }).unwrap(), ClientKey("peer:10.1.2.3".into()));
        assert!(ct_eq(b"abc", b"abc") && !ct_eq(b"abc", b"abd") && !ct_eq(b"abc", b"abcd"));
    }
}
