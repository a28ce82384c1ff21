//! What map-wide reads answer (totals, the digest, the tile list, the
//! trajectory), computed once per map state and served from memory until a
//! write changes it: each of them scans the store (~10 ms on a 47 km map,
//! 23–32 ms with 5 000 named drives), and two connections of `Stats` took a
//! vehicle's localisation p99 from 10 to 77 ms when every read scanned.
//! A write section's commit, and a cluster node applying others' writes,
//! move the state on; an entry is also recomputed after [`MAX_AGE`] (what
//! a cluster's other nodes stage without changing the map's version).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use super::answer::Stats;
use crate::error::ServiceError;
use crate::store::TileStats;

/// The longest an entry is served without being recomputed.
pub const MAX_AGE: Duration = Duration::from_secs(5);

/// One read's answer for one map state.
struct Entry<T> {
    state: (u64, u64),
    at: Instant,
    value: Arc<T>,
}

/// One read's cached answer.
pub struct Slot<T>(Mutex<Option<Entry<T>>>);

impl<T> Default for Slot<T> {
    fn default() -> Self {
        Slot(Mutex::new(None))
    }
}

impl<T> Slot<T> {
    /// The answer for `state`, computed by `compute` when it has none.
    /// Readers that miss together compute once (the lock is held while
    /// computing: the second waits for the first's answer); a failure is
    /// not kept.
    pub fn get(
        &self,
        state: (u64, u64),
        compute: impl FnOnce() -> Result<T, ServiceError>,
    ) -> Result<Arc<T>, ServiceError> {
        let mut held = self.0.lock().expect("read cache lock");
        if let Some(e) = held.as_ref().filter(|e| e.state == state && e.at.elapsed() < MAX_AGE) {
            metrics::counter!("objloc_read_cache_hits_total").increment(1);
            return Ok(Arc::clone(&e.value));
        }
        metrics::counter!("objloc_read_cache_misses_total").increment(1);
        let value = Arc::new(compute()?);
        *held = Some(Entry { state, at: Instant::now(), value: Arc::clone(&value) });
        Ok(value)
    }
}

/// The cached answers, each for the state it was computed in.
#[derive(Default)]
pub struct ReadCache {
    writes: AtomicU64,
    /// The map's totals (its digest left empty).
    pub totals: Slot<Stats>,
    /// The served map's digest.
    pub digest: Slot<String>,
    /// The tile list.
    pub tiles: Slot<Vec<TileStats>>,
    /// The mapped trajectory (thinned).
    pub trajectory: Slot<Vec<[f64; 2]>>,
}

impl ReadCache {
    /// A write changed the map (or its drives): every entry is stale.
    pub fn invalidate(&self) {
        self.writes.fetch_add(1, Ordering::AcqRel);
    }

    /// The state a read is computed in: local writes and the stored map version.
    pub fn state(&self, map_version: u64) -> (u64, u64) {
        (self.writes.load(Ordering::Acquire), map_version)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_answer_is_computed_once_per_state() {
        let cache = ReadCache::default();
        let mut computed = 0;
        for _ in 0..100 {
            let v = cache.tiles.get(cache.state(7), || {
                computed += 1;
                Ok(Vec::new())
            });
            assert!(v.unwrap().is_empty());
        }
        assert_eq!(computed, 1, "one scan for a hundred reads");
        cache.invalidate();
        let _ = cache.tiles.get(cache.state(7), || {
            computed += 1;
            Ok(Vec::new())
        });
        let _ = cache.tiles.get(cache.state(8), || {
            computed += 1;
            Ok(Vec::new())
        });
        assert_eq!(computed, 3, "a local write, then another node's, each make it stale");
        let failed = cache.trajectory.get(cache.state(8), || Err(ServiceError::Internal("store".into())));
        assert!(failed.is_err());
        assert!(cache.trajectory.get(cache.state(8), || Ok(vec![[1.0, 2.0]])).is_ok(), "a failure is not cached");
    }
}
