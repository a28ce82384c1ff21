//! Who is calling: bearer tokens checked in constant time, and the ids that
//! stand for a caller in logs, audit records and rate limits (a token's
//! fingerprint, never the token; else the peer address). Failed attempts
//! are counted (`objloc_auth_failures_total`, every one), logged (a few a
//! window with the fingerprint of the token tried, the rest as one count:
//! 100 000 guesses cannot flood the log) and limited per peer address and
//! for all peers together: past its burst a peer's next attempts are refused
//! as rate-limited without being checked, so guessing runs at
//! `auth_failures_per_s` per address and `auth_failures_total_per_s` in all
//! (peers that authenticated before are still checked then).

use std::collections::HashSet;
use std::net::{IpAddr, SocketAddr};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use super::rate_limit::RateLimiter;

/// The key of the failure budget all peers share.
const ALL: &str = "all";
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
}

/// The id of a token in logs, audit records and rate limits (never the token).
pub fn token_id(token: &str) -> String {
    format!("token:{:08x}", objloc_core::hash::fnv1a64(token.as_bytes()) >> 32)
}

/// Equality in time independent of the content (a token's length is not a secret).
fn ct_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Failed attempts logged one by one per [`LOG_WINDOW`]; the rest of the
/// window's are counted and told in one line (the metric counts every one).
const LOG_SAMPLES: u64 = 5;
/// The window of [`LOG_SAMPLES`].
const LOG_WINDOW: Duration = Duration::from_secs(10);
/// Peers remembered as having authenticated (they keep being checked while
/// the global failure budget is spent); past it the set starts afresh.
const MAX_KNOWN_PEERS: usize = 1024;

/// The write tokens, whether reads need one, and the limits on failures.
pub struct Auth {
    tokens: Vec<String>,
    auth_reads: bool,
    /// Per peer address.
    failures: RateLimiter,
    /// All peers together: a guesser with many addresses gets no more
    /// checks than this; peers that authenticated before are still checked.
    all_failures: RateLimiter,
    known_peers: Mutex<HashSet<IpAddr>>,
    log: Mutex<FailureLog>,
}

/// This window's failure log: when it began, lines written, lines held back.
struct FailureLog {
    since: Instant,
    logged: u64,
    held: u64,
}

impl Auth {
    /// Checks against `tokens`; reads need a token too when `auth_reads`;
    /// failed attempts per peer are limited to `failures_per_s` after a
    /// burst of `failure_burst`, and of all peers together to
    /// `all_failures_per_s` (burst: 10 s of it).
    pub fn new(
        tokens: Vec<String>,
        auth_reads: bool,
        failures_per_s: f64,
        failure_burst: f64,
        all_failures_per_s: f64,
    ) -> Auth {
        Auth {
            tokens,
            auth_reads,
            failures: RateLimiter::new(failures_per_s, failure_burst),
            all_failures: RateLimiter::new(all_failures_per_s, (10.0 * all_failures_per_s).max(1.0)),
            known_peers: Mutex::new(HashSet::new()),
            log: Mutex::new(FailureLog { since: Instant::now(), logged: 0, held: 0 }),
        }
    }

    /// A failed attempt: counted, logged (a sample per window, the rest as
    /// a count), charged to the peer and to all.
    fn failed(&self, caller: &Caller, why: &'static str) -> ServiceError {
        metrics::counter!("objloc_auth_failures_total").increment(1);
        self.log_failure(caller, why);
        let all = self.all_failures.check(ALL);
        if let Err(limited) = self.failures.check(&caller.peer_key()) {
            return limited;
        }
        if let Err(limited) = all {
            return limited;
        }
        ServiceError::Unauthenticated(why)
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

    /// Whether this caller's token is checked now: not while its peer's
    /// failure budget is spent, nor while all peers' is — unless the peer
    /// authenticated before.
    fn may_check(&self, caller: &Caller) -> bool {
        if self.failures.exhausted(&caller.peer_key()) {
            return false;
        }
        let known = caller.peer.is_some_and(|p| self.known_peers.lock().expect("peers lock").contains(&p.ip()));
        known || !self.all_failures.exhausted(ALL)
    }

    fn remember(&self, caller: &Caller) {
        if let Some(p) = caller.peer {
            let mut known = self.known_peers.lock().expect("peers lock");
            if known.len() >= MAX_KNOWN_PEERS {
                known.clear();
            }
            known.insert(p.ip());
        }
    }

    /// Checks a write's bearer token (`Authorization: Bearer <token>`).
    ///
    /// # Errors
    /// [`ServiceError::Unauthenticated`] when missing or wrong, or when the
    /// server has no tokens (writes are then disabled).
    pub fn write(&self, caller: &Caller) -> Result<Actor, ServiceError> {
        if self.tokens.is_empty() {
            return Err(ServiceError::Unauthenticated("this server has no write tokens configured"));
        }
        // A peer that spent its failures waits, right token or not: checking
        // would tell a guesser which guess was right.
        if !self.may_check(caller) {
            return Err(self.failed(caller, "too many failed attempts"));
        }
        let Some(token) = caller.token() else {
            return Err(self.failed(caller, "missing 'authorization: Bearer <token>'"));
        };
        if self.tokens.iter().any(|t| ct_eq(t.as_bytes(), token.as_bytes())) {
            self.remember(caller);
            Ok(Actor(token_id(token)))
        } else {
            Err(self.failed(caller, "wrong token"))
        }
    }

    /// Checks a read's token when reads require one, and names the client
    /// its budgets are kept under: a token's fingerprint once the token is
    /// checked, else the peer address — a made-up token counts as none
    /// (counted against the token it claims, it would skip every limit).
    ///
    /// # Errors
    /// As [`Auth::write`] when reads need a token.
    pub fn read(&self, caller: &Caller) -> Result<ClientKey, ServiceError> {
        if self.auth_reads {
            return self.write(caller).map(|actor| ClientKey(actor.0));
        }
        Ok(match caller.token() {
            Some(t) if self.tokens.iter().any(|k| ct_eq(k.as_bytes(), t.as_bytes())) => ClientKey(token_id(t)),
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

    #[test]
    fn writes_need_a_right_token_and_reads_only_when_asked() {
        let auth = Auth::new(vec!["operator-token".into()], false, 0.0, 1.0, 0.0);
        assert_eq!(auth.write(&bearer("operator-token")).unwrap(), Actor(token_id("operator-token")));
        for wrong in [bearer("operator-tokeN"), bearer("operator"), Caller::default()] {
            assert!(matches!(auth.write(&wrong), Err(ServiceError::Unauthenticated(_))));
        }
        let basic = Caller { authorization: Some("Basic b3BlcmF0b3ItdG9rZW4=".into()), peer: None };
        assert!(auth.write(&basic).is_err());
        assert!(auth.read(&Caller::default()).is_ok());
        let strict = Auth::new(vec!["operator-token".into()], true, 0.0, 1.0, 0.0);
        assert!(strict.read(&Caller::default()).is_err() && strict.read(&bearer("operator-token")).is_ok());
        let none = Auth::new(Vec::new(), false, 0.0, 1.0, 0.0);
        assert!(none.write(&bearer("anything-at-all")).is_err());
    }

    #[test]
    fn a_guesser_is_slowed_to_the_failure_rate_whatever_tokens_it_tries() {
        let auth = Auth::new(vec!["operator-token".into()], false, 0.001, 5.0, 0.0);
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
    fn many_addresses_share_one_failure_budget_and_a_known_operator_keeps_access() {
        // 2 failures/s in all (burst 20), per address effectively unlimited.
        let auth = Auth::new(vec!["operator-token".into()], false, 1000.0, 1000.0, 2.0);
        let operator =
            Caller { authorization: Some("Bearer operator-token".into()), peer: Some("10.0.0.1:1".parse().unwrap()) };
        assert!(auth.write(&operator).is_ok());
        let guess = |i: u32| Caller {
            authorization: Some(format!("Bearer guess-{i}")),
            peer: Some(SocketAddr::from(([10, 1, (i >> 8) as u8, i as u8], 4000))),
        };
        let outcomes: Vec<ServiceError> = (0..200).map(|i| auth.write(&guess(i)).unwrap_err()).collect();
        let checked = outcomes.iter().filter(|e| matches!(e, ServiceError::Unauthenticated(_))).count();
        assert!((19..=21).contains(&checked), "{checked} of 200 guesses from 200 addresses checked");
        // A new address with the right token waits; the known operator does not.
        let newcomer = Caller { peer: Some("10.9.9.9:1".parse().unwrap()), ..operator.clone() };
        assert!(matches!(auth.write(&newcomer), Err(ServiceError::RateLimited(_))));
        assert!(auth.write(&operator).is_ok());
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
        let auth = Auth::new(vec!["operator-token".into()], false, 1.0, 10.0, 20.0);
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
        let auth = Auth::new(vec!["a-secret-token".into()], false, 0.0, 1.0, 0.0);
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
