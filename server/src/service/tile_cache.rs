//! Decoded tiles in memory (moka, a maintained concurrent cache with TinyLFU
//! admission and LRU eviction), bounded by the bytes they hold: a prepared
//! keyframe's pairwise table grows with the square of its objects (up to
//! 256 of them; a larger set holds its signatures instead), so a count of
//! keyframes or tiles bounds nothing. Tiles that hold nothing (most
//! of the Earth) are remembered apart, bounded by count: a client asking at
//! thousands of empty places costs a few bytes each and cannot evict the
//! mapped tiles. Concurrent misses of one tile load it once (the others wait
//! for that load), so an entry is counted once however many requests raced.

use std::mem::size_of;
use std::sync::Arc;

use objloc_core::geo::TileKey;
use objloc_core::landmark::Landmark;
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

/// What an item costs the cache, bytes (its heap share included).
pub trait HeapBytes {
    /// Bytes held, the item itself included.
    fn heap_bytes(&self) -> usize;
}

impl HeapBytes for CachedKeyframe {
    fn heap_bytes(&self) -> usize {
        size_of::<CachedKeyframe>() + self.stored.objects.len() + self.prepared.heap_bytes()
    }
}

impl HeapBytes for Landmark {
    fn heap_bytes(&self) -> usize {
        size_of::<Landmark>()
    }
}

/// Bytes an entry costs beyond its items (key, `Arc`, the cache's node and
/// its admission sketch), a generous round figure.
const ENTRY_OVERHEAD_BYTES: usize = 256;

/// The cache of one kind of tile content (`T`: a decoded keyframe, or a
/// landmark in a landmark map).
pub struct TileCache<T: HeapBytes + Send + Sync + 'static = CachedKeyframe> {
    tiles: moka::sync::Cache<TileKey, Arc<Vec<T>>>,
    empty: moka::sync::Cache<TileKey, ()>,
    nothing: Arc<Vec<T>>,
}

/// An entry's weight, bytes (saturating at `u32::MAX`: 4 GiB).
fn weight<T: HeapBytes>(tile: &Arc<Vec<T>>) -> u32 {
    let bytes = ENTRY_OVERHEAD_BYTES + tile.capacity() * size_of::<T>() - tile.len() * size_of::<T>()
        + tile.iter().map(HeapBytes::heap_bytes).sum::<usize>();
    u32::try_from(bytes).unwrap_or(u32::MAX)
}

impl<T: HeapBytes + Send + Sync + 'static> TileCache<T> {
    /// A cache holding about `max_bytes` of decoded tiles and remembering
    /// up to `max_empty` tiles that hold nothing.
    pub fn new(max_bytes: u64, max_empty: u64) -> TileCache<T> {
        TileCache {
            tiles: moka::sync::Cache::builder().max_capacity(max_bytes).weigher(|_, t| weight(t)).build(),
            empty: moka::sync::Cache::new(max_empty),
            nothing: Arc::new(Vec::new()),
        }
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
        if self.empty.contains_key(&key) {
            metrics::counter!("objloc_cache_hits_total").increment(1);
            return Ok(Arc::clone(&self.nothing));
        }
        if let Some(t) = self.tiles.get(&key) {
            metrics::counter!("objloc_cache_hits_total").increment(1);
            return Ok(t);
        }
        metrics::counter!("objloc_cache_misses_total").increment(1);
        // moka's `optionally_get_with` runs one loader for racing callers and
        // caches nothing when it yields None (an empty tile, or a failure).
        let mut load = Some(load);
        let (mut failure, mut was_empty) = (None, false);
        let loaded = self.tiles.optionally_get_with(key, || match (load.take()?)() {
            Ok(items) if items.is_empty() => {
                was_empty = true;
                None
            }
            Ok(items) => Some(Arc::new(items)),
            Err(e) => {
                failure = Some(e);
                None
            }
        });
        if let Some(t) = loaded {
            return Ok(t);
        }
        if let Some(e) = failure {
            return Err(e);
        }
        if let Some(load) = load {
            // Another caller's load ran and cached nothing: load once more,
            // uncached, rather than guess whether it was empty or failed.
            let items = load()?;
            if !items.is_empty() {
                return Ok(Arc::new(items));
            }
            was_empty = true;
        }
        if was_empty {
            self.empty.insert(key, ());
        }
        Ok(Arc::clone(&self.nothing))
    }

    /// Forgets `key` (after a write to it).
    pub fn invalidate(&self, key: TileKey) {
        self.empty.invalidate(&key);
        self.tiles.invalidate(&key);
    }

    /// Bytes held by tiles with content, and how many empty tiles are
    /// remembered, after pending evictions have run.
    pub fn usage(&self) -> (u64, u64) {
        self.tiles.run_pending_tasks();
        self.empty.run_pending_tasks();
        (self.tiles.weighted_size(), self.empty.entry_count())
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
                    drive: String::new(),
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
        let cache = TileCache::new(1 << 20, 10);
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
        let one = u64::from(weight(&Arc::new(keyframes(10))));
        assert_eq!(cache.usage(), (one, 0), "one entry of 10 keyframes, counted once");
        assert_eq!(loads.load(Ordering::SeqCst), 1, "one load for eight concurrent misses");
        cache.invalidate(tile(1));
        assert_eq!(cache.usage(), (0, 0));
    }

    #[test]
    fn bounded_by_bytes_and_empty_tiles_by_count() {
        let per_tile = u64::from(weight(&Arc::new(keyframes(10))));
        let cache = TileCache::new(20 * per_tile, 100);
        for x in 0..50 {
            cache.get_or_load(tile(x), || Ok(keyframes(10))).unwrap();
        }
        assert!(cache.usage().0 <= 20 * per_tile, "{:?}", cache.usage());
        let empty: TileCache = TileCache::new(1 << 20, 100);
        for x in 0..10_000 {
            assert!(empty.get_or_load(tile(x), || Ok(Vec::new())).unwrap().is_empty());
        }
        let (bytes, empties) = empty.usage();
        assert!(bytes == 0 && empties <= 100, "{bytes} B, {empties} empty tiles");
        // A remembered empty tile is not read again until a write invalidates it.
        let reads = AtomicUsize::new(0);
        let empty: TileCache = TileCache::new(1 << 20, 100);
        for _ in 0..3 {
            empty
                .get_or_load(tile(7), || {
                    reads.fetch_add(1, Ordering::SeqCst);
                    Ok(Vec::new())
                })
                .unwrap();
        }
        assert_eq!(reads.load(Ordering::SeqCst), 1);
        empty.invalidate(tile(7));
        assert_eq!(empty.get_or_load(tile(7), || Ok(keyframes(1))).unwrap().len(), 1);
    }

    /// A prepared keyframe weighs what its preparation holds: a small set
    /// its pairwise table (256 objects: 256 KiB of distances alone), a large
    /// one its points and inline signatures.
    #[test]
    fn a_keyframe_weighs_what_its_preparation_holds() {
        let class = Class::from_raw_label(80).unwrap();
        let cached = |n: usize| {
            let set = ObjectSet::new((0..n).map(|i| Object { position_m: [i as f32, 0.0, 0.0], class }).collect());
            let stored = StoredKeyframe {
                drive: String::new(),
                id: 1,
                lat: 49.0,
                lon: 8.4,
                t_tile_from_keyframe: Pose::identity(),
                objects: Vec::new(),
            };
            CachedKeyframe { stored, prepared: PreparedSet::new(&set) }
        };
        let small = cached(256);
        assert!(small.heap_bytes() > 256 * 256 * 4, "{}", small.heap_bytes());
        let big = cached(20_000);
        let per_object = size_of::<nalgebra::Point3<f64>>() + size_of::<objloc_core::registration::Signature>();
        assert!(big.heap_bytes() > 20_000 * per_object, "{}", big.heap_bytes());
        let cache = TileCache::new(1 << 20, 10);
        cache.get_or_load(tile(1), || Ok(vec![big])).unwrap();
        assert_eq!(cache.usage().0, 0, "heavier than the whole cache: not kept");
    }

    #[test]
    fn a_failed_load_is_not_cached() {
        let cache = TileCache::new(1 << 20, 10);
        let err = cache.get_or_load(tile(3), || Err(ServiceError::Internal("disk".into())));
        assert!(err.is_err());
        assert_eq!(cache.get_or_load(tile(3), || Ok(keyframes(2))).unwrap().len(), 2);
    }
}
