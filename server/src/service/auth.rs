//! Who is calling: bearer tokens checked in constant time, and the ids that
//! stand for a caller in logs, audit records and rate limits (a token's
//! fingerprint, never the token; else the peer address). Failed attempts
//! are logged (with the fingerprint of the token tried), counted
//! (`objloc_auth_failures_total`) and limited per peer address: past its
//! burst a peer's next attempts are refused as rate-limited without being
//! checked, so guessing runs at `auth_failures_per_s` at most.

use std::net::SocketAddr;

use super::rate_limit::RateLimiter;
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

    /// The rate-limit key: the token's fingerprint when there is one, else
    /// the peer address.
    pub fn client_key(&self) -> String {
        match self.token() {
            Some(t) => token_id(t),
            None => self.peer.map_or_else(|| "unknown".to_string(), |p| format!("peer:{}", p.ip())),
        }
    }
}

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

/// The write tokens, whether reads need one, and the limit on failures.
pub struct Auth {
    tokens: Vec<String>,
    auth_reads: bool,
    failures: RateLimiter,
}

impl Auth {
    /// Checks against `tokens`; reads need a token too when `auth_reads`;
    /// failed attempts per peer are limited to `failures_per_s` after a
    /// burst of `failure_burst`.
    pub fn new(tokens: Vec<String>, auth_reads: bool, failures_per_s: f64, failure_burst: f64) -> Auth {
        Auth { tokens, auth_reads, failures: RateLimiter::new(failures_per_s, failure_burst) }
    }

    /// A failed attempt: logged, counted, charged to the peer.
    fn failed(&self, caller: &Caller, why: &'static str) -> ServiceError {
        let tried = caller.token().map_or_else(|| "none".to_string(), token_id);
        tracing::warn!(peer = %caller.peer_key(), token = %tried, why, "authentication failed");
        metrics::counter!("objloc_auth_failures_total").increment(1);
        if let Err(limited) = self.failures.check(&caller.peer_key()) {
            return limited;
        }
        ServiceError::Unauthenticated(why)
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
        if self.failures.exhausted(&caller.peer_key()) {
            return Err(self.failed(caller, "too many failed attempts"));
        }
        let Some(token) = caller.token() else {
            return Err(self.failed(caller, "missing 'authorization: Bearer <token>'"));
        };
        if self.tokens.iter().any(|t| ct_eq(t.as_bytes(), token.as_bytes())) {
            Ok(Actor(token_id(token)))
        } else {
            Err(self.failed(caller, "wrong token"))
        }
    }

    /// Checks a read's token when reads require one.
    ///
    /// # Errors
    /// As [`Auth::write`] when reads need a token.
    pub fn read(&self, caller: &Caller) -> Result<(), ServiceError> {
        if self.auth_reads {
            self.write(caller).map(|_| ())
        } else {
            Ok(())
        }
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
        let auth = Auth::new(vec!["operator-token".into()], false, 0.0, 1.0);
        assert_eq!(auth.write(&bearer("operator-token")).unwrap(), Actor(token_id("operator-token")));
        for wrong in [bearer("operator-tokeN"), bearer("operator"), Caller::default()] {
            assert!(matches!(auth.write(&wrong), Err(ServiceError::Unauthenticated(_))));
        }
        let basic = Caller { authorization: Some("Basic b3BlcmF0b3ItdG9rZW4=".into()), peer: None };
        assert!(auth.write(&basic).is_err());
        assert!(auth.read(&Caller::default()).is_ok());
        let strict = Auth::new(vec!["operator-token".into()], true, 0.0, 1.0);
        assert!(strict.read(&Caller::default()).is_err() && strict.read(&bearer("operator-token")).is_ok());
        let none = Auth::new(Vec::new(), false, 0.0, 1.0);
        assert!(none.write(&bearer("anything-at-all")).is_err());
    }

    #[test]
    fn a_guesser_is_slowed_to_the_failure_rate_whatever_tokens_it_tries() {
        let auth = Auth::new(vec!["operator-token".into()], false, 0.001, 5.0);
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
    fn ids_never_contain_the_token() {
        let id = token_id("a-secret-token");
        assert!(id.starts_with("token:") && !id.contains("secret"));
        assert_eq!(bearer("a-secret-token").client_key(), id);
        let peer = Caller { authorization: None, peer: Some("10.1.2.3:4444".parse().unwrap()) };
        assert_eq!(peer.client_key(), "peer:10.1.2.3");
        assert!(ct_eq(b"abc", b"abc") && !ct_eq(b"abc", b"abd") && !ct_eq(b"abc", b"abcd"));
    }
}
