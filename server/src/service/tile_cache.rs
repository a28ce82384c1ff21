//! Decoded tiles in memory, bounded by the keyframes they hold (moka, a
//! maintained concurrent cache with TinyLFU admission and LRU eviction).
//! Concurrent misses of one tile load it once (the others wait for that
//! load), so an entry is counted once however many requests raced for it.

use std::sync::Arc;

use objloc_core::geo::TileKey;
use objloc_core::registration::PreparedSet;

use crate::error::ServiceError;
use crate::store::StoredKeyframe;

/// A decoded keyframe, ready to register against.
pub struct CachedKeyframe {
    /// As stored.
    pub stored: StoredKeyframe,
    /// Prepared for matching.
    pub prepared: PreparedSet,
}

/// A tile's decoded keyframes.
pub type CachedTile = Arc<Vec<CachedKeyframe>>;

/// The cache of one kind of tile content (`T`: a decoded keyframe, or a
/// landmark in a landmark map).
pub struct TileCache<T: Send + Sync + 'static = CachedKeyframe> {
    tiles: moka::sync::Cache<TileKey, Arc<Vec<T>>>,
}

/// An entry's weight: its items, plus one so that an empty tile (a miss
/// remembered) is not free.
fn weight<T>(tile: &Arc<Vec<T>>) -> u32 {
    u32::try_from(tile.len()).unwrap_or(u32::MAX).saturating_add(1)
}

impl<T: Send + Sync + 'static> TileCache<T> {
    /// A cache holding about `max_items` decoded items.
    pub fn new(max_items: u64) -> TileCache<T> {
        TileCache { tiles: moka::sync::Cache::builder().max_capacity(max_items).weigher(|_, t| weight(t)).build() }
    }

    /// The tile `key`, from memory or from `load` (run once however many
    /// callers miss it at once).
    ///
    /// # Errors
    /// What `load` returned (not cached: the next call tries again).
    pub fn get_or_load(
        &self,
        key: TileKey,
        load: impl FnOnce() -> Result<Vec<T>, ServiceError>,
    ) -> Result<Arc<Vec<T>>, ServiceError> {
        if let Some(t) = self.tiles.get(&key) {
            metrics::counter!("objloc_cache_hits_total").increment(1);
            return Ok(t);
        }
        metrics::counter!("objloc_cache_misses_total").increment(1);
        self.tiles.try_get_with(key, || load().map(Arc::new)).map_err(|e| (*e).clone())
    }

    /// Forgets `key` (after a write to it).
    pub fn invalidate(&self, key: TileKey) {
        self.tiles.invalidate(&key);
    }

    /// The weight held now (keyframes + one per entry), after pending
    /// evictions have run.
    pub fn weighted_size(&self) -> u64 {
        self.tiles.run_pending_tasks();
        self.tiles.weighted_size()
    }
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Barrier;

    use objloc_core::{Class, Object, ObjectSet, Pose};

    use super::*;

    fn keyframes(n: usize) -> Vec<CachedKeyframe> {
        let set =
            ObjectSet::new(vec![Object { position_m: [1.0, 2.0, 0.0], class: Class::from_raw_label(80).unwrap() }]);
        (0..n)
            .map(|i| CachedKeyframe {
                stored: StoredKeyframe {
                    id: i as u64,
                    lat: 49.0,
                    lon: 8.4,
                    t_tile_from_keyframe: Pose::identity(),
                    objects: Vec::new(),
                },
                prepared: PreparedSet::new(&set),
            })
            .collect()
    }

    fn tile(x: u32) -> TileKey {
        TileKey { zoom: objloc_core::geo::TILE_ZOOM, x, y: 1 }
    }

    /// The race of the FIFO cache this replaced: two requests missing the
    /// same tile at once both inserted it and both added its keyframes to the
    /// running total, but only one entry stayed — the total drifted up and the
    /// cache evicted early forever after.
    #[test]
    fn concurrent_misses_of_one_tile_count_it_once() {
        let cache = TileCache::new(1_000);
        let loads = AtomicUsize::new(0);
        let start = Barrier::new(8);
        std::thread::scope(|s| {
            for _ in 0..8 {
                s.spawn(|| {
                    start.wait();
                    let t = cache
                        .get_or_load(tile(1), || {
                            loads.fetch_add(1, Ordering::SeqCst);
                            std::thread::sleep(std::time::Duration::from_millis(50));
                            Ok(keyframes(10))
                        })
                        .unwrap();
                    assert_eq!(t.len(), 10);
                });
            }
        });
        assert_eq!(cache.weighted_size(), 11, "one entry of 10 keyframes (+1), counted once");
        assert_eq!(loads.load(Ordering::SeqCst), 1, "one load for eight concurrent misses");
        cache.invalidate(tile(1));
        assert_eq!(cache.weighted_size(), 0);
    }

    #[test]
    fn bounded_by_keyframes_and_empty_tiles_are_not_free() {
        let cache = TileCache::new(100);
        for x in 0..50 {
            cache.get_or_load(tile(x), || Ok(keyframes(10))).unwrap();
        }
        assert!(cache.weighted_size() <= 100, "{}", cache.weighted_size());
        let empty: TileCache = TileCache::new(100);
        for x in 0..10_000 {
            empty.get_or_load(tile(x), || Ok(Vec::new())).unwrap();
        }
        assert!(empty.weighted_size() <= 100, "{}", empty.weighted_size());
    }

    #[test]
    fn a_failed_load_is_not_cached() {
        let cache = TileCache::new(100);
        let err = cache.get_or_load(tile(3), || Err(ServiceError::Internal("disk".into())));
        assert!(err.is_err());
        assert_eq!(cache.get_or_load(tile(3), || Ok(keyframes(2))).unwrap().len(), 2);
    }
}
