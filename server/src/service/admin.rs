//! Map administration: list tiles, read one, delete one (token), totals,
//! and readiness. Tile keys arrive as text and are parsed here, once.

use objloc_core::geo::TileKey;

use super::answer::Stats;
use super::auth::Caller;
use super::Service;
use crate::error::ServiceError;
use crate::settings::MapKind;
use crate::store::{encode_record, StoredKeyframe, TileStats};

/// One tile and its keyframes.
pub struct TileDetail {
    /// Totals.
    pub stats: TileStats,
    /// Its keyframes, as stored.
    pub keyframes: Vec<StoredKeyframe>,
}

/// Whether the server can answer, and what it serves.
#[derive(Debug, Clone, serde::Serialize, utoipa::ToSchema)]
pub struct Readiness {
    /// The store answered.
    pub ready: bool,
    /// Keyframes in the map (0 when not ready).
    pub keyframes: u64,
    /// Tiles in the map.
    pub tiles: u64,
    /// `keyframes` or `landmarks`.
    pub map_kind: String,
    /// Landmarks served (a landmark map).
    pub landmarks: u64,
    /// Map bytes (keys + values localisation reads) per km of mapped road.
    pub map_bytes_per_km: f64,
    /// The matcher localisations use.
    pub matcher: String,
    /// The map version (a counter of the map's writes).
    pub map_version: u64,
    /// The server's version.
    pub version: &'static str,
    /// Bytes of the map's records (keyframes or landmarks) in the store.
    pub map_bytes: u64,
    /// In a cluster: where this node's copy of the shared map stands.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cluster: Option<crate::store::Replication>,
    /// Why not ready.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

fn parse_key(text: &str) -> Result<TileKey, ServiceError> {
    TileKey::parse(text).map_err(ServiceError::InvalidArgument)
}

impl Service {
    /// Totals per tile.
    ///
    /// # Errors
    /// Auth (when reads need a token) or store failure.
    pub fn tiles(&self, caller: &Caller) -> Result<std::sync::Arc<Vec<TileStats>>, ServiceError> {
        let client = self.auth.read(caller)?;
        self.rate.check(&client.0)?;
        self.tile_list()
    }

    /// Every tile's totals, from the read cache.
    fn tile_list(&self) -> Result<std::sync::Arc<Vec<TileStats>>, ServiceError> {
        self.reads.tiles.get(self.read_state(), || Ok(self.store.tiles()?))
    }

    /// One tile's keyframes; `key` in its text form (`17-68645-45215`).
    ///
    /// # Errors
    /// Auth, a malformed key, an unknown tile or store failure.
    pub fn tile(&self, caller: &Caller, key: &str) -> Result<TileDetail, ServiceError> {
        self.auth.read(caller)?;
        let key = parse_key(key)?;
        let keyframes = self.store.tile(key)?;
        if keyframes.is_empty() {
            // A landmark tile: its totals (the landmarks are the map's, not listed).
            return match self.tile_list()?.iter().find(|t| t.key == key && t.landmarks > 0) {
                Some(stats) => Ok(TileDetail { stats: *stats, keyframes }),
                None => Err(ServiceError::NotFound(format!("tile {key}"))),
            };
        }
        let bytes = keyframes.iter().map(|k| encode_record(k).len() as u64).sum();
        Ok(TileDetail { stats: TileStats { key, keyframes: keyframes.len() as u32, landmarks: 0, bytes }, keyframes })
    }

    /// Deletes a tile; returns the keyframes (or landmarks) removed. In a
    /// landmark map the ids fused into it stay recorded: the same keyframes
    /// uploaded again change nothing; a new drive rebuilds the tile.
    ///
    /// # Errors
    /// A missing or wrong token, a malformed key, an unknown tile or store failure.
    pub fn delete_tile(&self, caller: &Caller, key: &str) -> Result<u32, ServiceError> {
        let actor = self.auth.write(caller)?;
        let key = parse_key(key)?;
        // One section: not while a fusion is between reading and writing
        // this tile, and the version moves with the delete.
        let n = self.in_section(|| {
            let n = self.store.delete_tile(key)?;
            if n > 0 {
                self.bump_map_version()?;
                self.clear_updated(key)?;
                self.remove_mapped(key)?;
            }
            Ok(n)
        })?;
        self.tiles_changed(&[key]);
        self.audit.record(&actor, "delete_tile", serde_json::json!({"tile": key.to_string(), "deleted": n}));
        if n == 0 {
            return Err(ServiceError::NotFound(format!("tile {key}")));
        }
        Ok(n)
    }

    /// Map totals (and the store gauges refreshed).
    ///
    /// # Errors
    /// Auth or store failure.
    pub fn stats(&self, caller: &Caller) -> Result<Stats, ServiceError> {
        let client = self.auth.read(caller)?;
        self.rate.check(&client.0)?;
        // The totals and the digest of one map state.
        let state = self.read_state();
        let mut stats = (*self.reads.totals.get(state, || self.computed_totals())?).clone();
        // A read of every served record: once per map state, like the totals.
        let digest = self
            .reads
            .digest
            .get(state, || Ok(format!("{:016x}", crate::store::served_digest(self.store.as_ref())?)))?;
        stats.map_digest = (*digest).clone();
        Ok(stats)
    }

    /// Metres of road the map covers (see `objloc_core::coverage`).
    ///
    /// # Errors
    /// Store failure.
    pub fn mapped_m(&self) -> Result<f64, ServiceError> {
        self.meta_f64(super::MAPPED_M_KEY)
    }

    fn meta_f64(&self, key: &str) -> Result<f64, ServiceError> {
        Ok(self.store.meta(key)?.and_then(|v| v.try_into().ok()).map_or(0.0, f64::from_le_bytes))
    }

    /// Adds new road to the mapped length, per tile (inside the write's
    /// section, so the total and the tiles' shares move together).
    pub(super) fn add_mapped(&self, by_tile: &std::collections::BTreeMap<TileKey, f64>) -> Result<(), ServiceError> {
        if by_tile.is_empty() {
            return Ok(());
        }
        for (tile, m) in by_tile {
            let key = mapped_tile_key(*tile);
            let share = self.meta_f64(&key)? + m;
            self.store.set_meta(&key, &share.to_le_bytes())?;
        }
        let total = self.mapped_m()? + by_tile.values().sum::<f64>();
        self.store.set_meta(super::MAPPED_M_KEY, &total.to_le_bytes())?;
        Ok(())
    }

    /// Takes a deleted tile's share off the mapped length (same section).
    fn remove_mapped(&self, tile: TileKey) -> Result<(), ServiceError> {
        let key = mapped_tile_key(tile);
        let share = self.meta_f64(&key)?;
        if share > 0.0 {
            self.store.set_meta(&key, &0f64.to_le_bytes())?;
            let total = (self.mapped_m()? - share).max(0.0);
            self.store.set_meta(super::MAPPED_M_KEY, &total.to_le_bytes())?;
        }
        Ok(())
    }

    /// The map's totals (its digest left empty: `stats` adds it), from the
    /// read cache: readiness polls, `/metrics` and `Stats` scan the store
    /// once per map state, not once each.
    fn totals(&self) -> Result<std::sync::Arc<Stats>, ServiceError> {
        self.reads.totals.get(self.read_state(), || self.computed_totals())
    }

    /// The map's totals, computed from the store.
    fn computed_totals(&self) -> Result<Stats, ServiceError> {
        let tiles = self.tile_list()?;
        let bytes = self.store.map_bytes()?;
        // A regional node holds its tiles' shares of the road, not the whole map's.
        let mapped_m = match self.store.region() {
            Some(_) => tiles.iter().map(|t| self.meta_f64(&mapped_tile_key(t.key))).sum::<Result<f64, _>>()?,
            None => self.mapped_m()?,
        };
        let mapped_km = mapped_m / 1000.0;
        let map_bytes = bytes.keyframes + bytes.landmarks;
        let s = Stats {
            tiles: tiles.len() as u64,
            keyframes: tiles.iter().map(|t| u64::from(t.keyframes)).sum(),
            bytes: tiles.iter().map(|t| t.bytes).sum(),
            label_set_version: self.map_label_set()?.unwrap_or(0),
            extraction_fingerprint: self.map_fingerprint()?,
            map_kind: self.map_kind.as_str(),
            landmarks: tiles.iter().map(|t| u64::from(t.landmarks)).sum(),
            mapped_km,
            map_bytes,
            bookkeeping_bytes: bytes.bookkeeping,
            map_bytes_per_km: if mapped_km > 0.0 { map_bytes as f64 / mapped_km } else { 0.0 },
            map_id: self.map_id()?,
            map_digest: String::new(),
            drives: self.drive_totals()?,
        };
        metrics::gauge!("objloc_store_keyframes").set(s.keyframes as f64);
        metrics::gauge!("objloc_store_bytes").set(s.bytes as f64);
        Ok(s)
    }

    /// Readiness: the store answers (no token needed: load balancers ask).
    pub fn readiness(&self) -> Readiness {
        let matcher = self.matcher_name().to_string();
        let cluster = self.store.replication();
        // A node far behind the shared map answers from an old one: not ready.
        let behind = cluster.filter(|r| r.lag_records > self.settings.cluster_max_lag_records).map(|r| {
            format!(
                "this node's copy of the map is {} records behind the cluster (more than cluster_max_lag_records = {})",
                r.lag_records, self.settings.cluster_max_lag_records
            )
        });
        match self.totals() {
            Ok(s) => Readiness {
                ready: behind.is_none(),
                cluster,
                keyframes: s.keyframes,
                tiles: s.tiles,
                map_kind: s.map_kind.to_string(),
                landmarks: s.landmarks,
                map_bytes_per_km: s.map_bytes_per_km,
                matcher,
                map_version: self.map_version(),
                version: env!("CARGO_PKG_VERSION"),
                map_bytes: s.map_bytes,
                reason: behind,
            },
            Err(e) => Readiness {
                ready: false,
                keyframes: 0,
                tiles: 0,
                map_kind: self.map_kind.as_str().to_string(),
                landmarks: 0,
                map_bytes_per_km: 0.0,
                matcher,
                map_version: self.map_version(),
                version: env!("CARGO_PKG_VERSION"),
                map_bytes: 0,
                cluster,
                reason: Some(e.to_string()),
            },
        }
    }

    /// Refreshes the store gauges (before `/metrics` renders).
    pub fn refresh_gauges(&self) {
        let _ = self.totals();
        let (bytes, empty) = match self.map_kind {
            MapKind::Keyframes => self.cache.usage(),
            MapKind::Landmarks => self.landmarks.usage(),
        };
        metrics::gauge!("objloc_cache_bytes").set(bytes as f64);
        metrics::gauge!("objloc_cache_empty_tiles").set(empty as f64);
    }
}

/// Meta key of a tile's share of the mapped length (f64 LE, metres).
fn mapped_tile_key(tile: TileKey) -> String {
    format!("{}/{tile}", super::MAPPED_M_KEY)
}
