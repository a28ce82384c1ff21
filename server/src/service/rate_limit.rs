//! Per-client token buckets: `rate` requests per second sustained, `burst`
//! at once. Clients are keyed by what was verified of them
//! ([`super::auth::ClientKey`]: a checked token, else the peer address).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

use crate::error::ServiceError;

/// Clients tracked at most; past it the table starts afresh (bounded memory
/// under a flood of peers, at the cost of forgetting who was throttled).
const MAX_CLIENTS: usize = 100_000;

struct Bucket {
    tokens: f64,
    last: Instant,
}

/// Token buckets per client.
pub struct RateLimiter {
    rate_per_s: f64,
    burst: f64,
    // A std Mutex: held for a few arithmetic steps, never across an await.
    buckets: Mutex<HashMap<String, Bucket>>,
}

impl RateLimiter {
    /// `rate_per_s` ≤ 0 turns limiting off.
    pub fn new(rate_per_s: f64, burst: f64) -> RateLimiter {
        RateLimiter { rate_per_s, burst, buckets: Mutex::new(HashMap::new()) }
    }

    /// The sustained rate, per second (≤ 0: off).
    pub fn rate_per_s(&self) -> f64 {
        self.rate_per_s
    }

    /// Takes one request from `client`'s bucket.
    ///
    /// # Errors
    /// [`ServiceError::RateLimited`] when the bucket is empty.
    pub fn check(&self, client: &str) -> Result<(), ServiceError> {
        self.check_at(client, Instant::now())
    }

    /// Whether `client`'s bucket is empty now (nothing is taken).
    pub fn exhausted(&self, client: &str) -> bool {
        if self.rate_per_s <= 0.0 {
            return false;
        }
        let now = Instant::now();
        let buckets = self.buckets.lock().expect("rate-limit lock");
        buckets.get(client).is_some_and(|b| {
            (b.tokens + now.saturating_duration_since(b.last).as_secs_f64() * self.rate_per_s).min(self.burst) < 1.0
        })
    }

    fn check_at(&self, client: &str, now: Instant) -> Result<(), ServiceError> {
        if self.rate_per_s <= 0.0 {
            return Ok(());
        }
        let mut buckets = self.buckets.lock().expect("rate-limit lock");
        if buckets.len() > MAX_CLIENTS {
            buckets.clear();
        }
        let b = buckets.entry(client.to_string()).or_insert(Bucket { tokens: self.burst, last: now });
        b.tokens = (b.tokens + now.saturating_duration_since(b.last).as_secs_f64() * self.rate_per_s).min(self.burst);
        b.last = now;
        if b.tokens < 1.0 {
            metrics::counter!("objloc_rate_limited_total").increment(1);
            return Err(ServiceError::RateLimited(self.rate_per_s));
        }
        b.tokens -= 1.0;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    #[test]
    fn a_burst_then_the_rate_per_client() {
        let limiter = RateLimiter::new(10.0, 3.0);
        let t0 = Instant::now();
        for _ in 0..3 {
            assert!(limiter.check_at("a", t0).is_ok());
        }
        assert!(matches!(limiter.check_at("a", t0), Err(ServiceError::RateLimited(_))));
        assert!(limiter.check_at("b", t0).is_ok(), "buckets are per client");
        // 10/s: one more token after 100 ms, not two.
        let t1 = t0 + Duration::from_millis(100);
        assert!(limiter.check_at("a", t1).is_ok());
        assert!(limiter.check_at("a", t1).is_err());
        // A long pause refills to the burst, not beyond.
        let t2 = t1 + Duration::from_secs(60);
        for _ in 0..3 {
            assert!(limiter.check_at("a", t2).is_ok());
        }
        assert!(limiter.check_at("a", t2).is_err());
    }

    #[test]
    fn zero_rate_is_off() {
        let limiter = RateLimiter::new(0.0, 1.0);
        assert!((0..1000).all(|_| limiter.check("a").is_ok()));
    }
}
