//! The last localisations the server answered, for the operator console: a
//! ring of `recent_localisations` entries (bounded: the oldest leaves as a
//! new one comes), each numbered so that a poller asks only for what is new.

use std::collections::VecDeque;
use std::sync::Mutex;

use serde::Serialize;
use utoipa::ToSchema;

use super::answer::LocalizeAnswer;
use crate::error::ServiceError;

/// One localisation as the console shows it.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RecentLocalisation {
    /// Position in the ring's numbering (increasing, from 1).
    pub seq: u64,
    /// The caller's request id, else one the server made (`srv-…`).
    pub request_id: String,
    /// When it was answered, Unix ms.
    pub at_unix_ms: u64,
    /// Whether it localised.
    pub localised: bool,
    /// The fix it came with (WGS84).
    pub fix_lat: f64,
    /// The fix it came with (WGS84).
    pub fix_lon: f64,
    /// The estimated position (WGS84), when localised.
    pub lat: Option<f64>,
    /// The estimated position (WGS84), when localised.
    pub lon: Option<f64>,
    /// Compass heading, degrees, when localised.
    pub heading_deg: Option<f64>,
    /// Why not: a reason code (`no_map_here`, `not_significant`, …, or an
    /// error kind such as `invalid_argument`).
    pub reason_code: Option<String>,
    /// Why not, in words.
    pub reason: Option<String>,
    /// Server time, ms.
    pub latency_ms: f64,
}

/// `GET /v1/recent`: entries after the one asked for, oldest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct RecentPage {
    /// The newest entry's number (0 before the first): ask `after` it next.
    pub latest_seq: u64,
    /// The ring's size.
    pub capacity: usize,
    /// The entries.
    pub localisations: Vec<RecentLocalisation>,
}

/// The ring.
pub struct RecentLog {
    ring: Mutex<(u64, VecDeque<RecentLocalisation>)>,
    capacity: usize,
}

impl RecentLog {
    /// A ring of `capacity` entries (0 keeps none).
    pub fn new(capacity: usize) -> RecentLog {
        RecentLog { ring: Mutex::new((0, VecDeque::with_capacity(capacity))), capacity }
    }

    /// Records one localisation's outcome.
    pub fn record(&self, fix: (f64, f64), outcome: &Result<LocalizeAnswer, ServiceError>, latency_ms: f64) {
        if self.capacity == 0 {
            return;
        }
        let at_unix_ms = super::unix_ms();
        let mut ring = self.ring.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        ring.0 += 1;
        let seq = ring.0;
        let mut entry = RecentLocalisation {
            seq,
            request_id: String::new(),
            at_unix_ms,
            localised: false,
            fix_lat: fix.0,
            fix_lon: fix.1,
            lat: None,
            lon: None,
            heading_deg: None,
            reason_code: None,
            reason: None,
            latency_ms,
        };
        match outcome {
            Ok(a) => {
                entry.request_id.clone_from(&a.request_id);
                entry.localised = a.localised;
                if a.localised {
                    (entry.lat, entry.lon, entry.heading_deg) = (Some(a.lat), Some(a.lon), Some(a.heading_deg));
                }
                entry.reason_code = a.reason_code.map(|c| c.as_str().to_string());
                entry.reason.clone_from(&a.reason);
            }
            Err(e) => {
                entry.reason_code = Some(e.kind().to_string());
                entry.reason = Some(e.to_string());
            }
        }
        if entry.request_id.is_empty() {
            entry.request_id = format!("srv-{seq}");
        }
        if ring.1.len() == self.capacity {
            ring.1.pop_front();
        }
        ring.1.push_back(entry);
    }

    /// Entries numbered after `after`.
    pub fn after(&self, after: u64) -> RecentPage {
        let ring = self.ring.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        RecentPage {
            latest_seq: ring.0,
            capacity: self.capacity,
            localisations: ring.1.iter().filter(|e| e.seq > after).cloned().collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ring_keeps_the_newest_and_pages_by_number() {
        let log = RecentLog::new(3);
        for i in 0..5 {
            let a = LocalizeAnswer { request_id: format!("q{i}"), localised: i % 2 == 0, ..LocalizeAnswer::default() };
            log.record((49.0, 8.4), &Ok(a), 1.0);
        }
        log.record((49.0, 8.4), &Err(ServiceError::InvalidArgument("bad".into())), 0.1);
        let page = log.after(0);
        assert_eq!(page.latest_seq, 6);
        let ids: Vec<_> = page.localisations.iter().map(|e| e.request_id.as_str()).collect();
        assert_eq!(ids, ["q3", "q4", "srv-6"]);
        assert_eq!(page.localisations[2].reason_code.as_deref(), Some("invalid_argument"));
        assert!(page.localisations[1].lat.is_some() && page.localisations[0].lat.is_none());
        assert_eq!(log.after(5).localisations.len(), 1);
        assert!(log.after(6).localisations.is_empty());
    }
}
