//! The map store: keyframes grouped by tile, behind [`MapStore`] so another
//! engine can replace sled. The sled layout:
//!
//! - tree `keyframes`: key `tile (9 B, see core/src/geo.rs) · keyframe id (u64 BE)`,
//!   value [`encode_record`]: `version u8 · lat f64 · lon f64 · pose 7×f64
//!   (t_tile_from_keyframe: tx ty tz qw qx qy qz) · encoded object set (compact)`.
//! - tree `meta`: `schema_version`, `label_set_version`, `extraction_fingerprint`,
//!   `map_version`, `map_kind`, `fusion_pass`.
//! - landmark maps (core/src/landmark/record.rs has the record layouts):
//!   tree `landmarks`, key `tile (9 B)`, the served record (13 B per
//!   landmark); tree `landmark_book`, key `tile`, fusion's bookkeeping record;
//!   tree `fused`, key `keyframe id (u64 BE)`, value the pass (u32 LE) that
//!   fused it and its lat, lon (f64 LE) — what makes a re-upload change
//!   nothing, and what the mapped length is measured against. A fusion writes all
//!   three in one transaction.
//!
//! - tree `keyframe_ids`: key `keyframe id (u64 BE)`, value its tile (9 B) —
//!   an id names one keyframe in the map: uploading it at another position
//!   moves it (the old record goes in the same transaction). Derived from
//!   `keyframes` (rebuilt at open when missing; not exported).
//!
//! An upload is one sled transaction (all or nothing) flushed before it is
//! acknowledged; an identical re-upload writes nothing.

mod section;

use std::path::Path;

use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use objloc_core::hash::fnv1a64;
use objloc_core::Pose;

use objloc_core::geo::TileKey;
pub use section::Section;

/// Version of the record layout.
pub const SCHEMA_VERSION: u8 = 1;
/// Meta key of the last fusion pass (u32 LE): present once a landmark map has fused anything.
pub const FUSION_PASS_KEY: &str = "fusion_pass";
const RECORD_HEADER: usize = 1 + 8 * 9;

/// A keyframe as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredKeyframe {
    /// Keyframe id, unique in the map.
    pub id: u64,
    /// WGS84 of the LiDAR origin.
    pub lat: f64,
    /// WGS84 of the LiDAR origin.
    pub lon: f64,
    /// Pose of the keyframe's LiDAR frame in its tile's ENU frame.
    pub t_tile_from_keyframe: Pose,
    /// The object set, encoded (compact codec).
    pub objects: Vec<u8>,
}

/// Store failures (I/O, corruption); expected outcomes are not errors.
#[derive(Debug, Clone, thiserror::Error)]
pub enum StoreError {
    /// The engine failed.
    #[error("store: {0}")]
    Engine(String),
    /// A record does not parse.
    #[error("store: corrupt record {key}: {detail}")]
    Corrupt {
        /// Hex of the key.
        key: String,
        /// What is wrong.
        detail: String,
    },
    /// The map was built with other settings than this server's.
    #[error("store: {0}")]
    Incompatible(String),
    /// The shared map store (a cluster's NATS) cannot take the write now.
    #[error("{0}")]
    Unavailable(String),
    /// The store's disk has no room for the write (nothing was written).
    #[error("{0}")]
    Full(String),
}

impl From<sled::Error> for StoreError {
    fn from(e: sled::Error) -> Self {
        match &e {
            sled::Error::Io(io) if io.kind() == std::io::ErrorKind::StorageFull => StoreError::Full(format!(
                "the map store's disk is full ({e}): this write may not be kept; free space, then retry (uploads are \
                 idempotent)"
            )),
            _ => StoreError::Engine(e.to_string()),
        }
    }
}

/// Per-tile totals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TileStats {
    /// The tile.
    pub key: TileKey,
    /// Keyframes in it.
    pub keyframes: u32,
    /// Landmarks served in it (a landmark map).
    pub landmarks: u32,
    /// Bytes of their records.
    pub bytes: u64,
}

/// One fusion's writes: each tile's new served and bookkeeping records (an
/// empty served record deletes the tile), the keyframe ids it fused, and
/// the pass number.
#[derive(Debug, Clone, Default)]
pub struct LandmarkWrite {
    /// (tile, served record, bookkeeping record).
    pub tiles: Vec<(TileKey, Vec<u8>, Vec<u8>)>,
    /// Keyframes fused: id, lat, lon.
    pub fused: Vec<(u64, f64, f64)>,
    /// The pass.
    pub pass: u32,
}

/// Keys + values of the stored map, by what they are for.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MapBytes {
    /// Keyframe records (a keyframe map).
    pub keyframes: u64,
    /// Served landmark records: what localisation reads.
    pub landmarks: u64,
    /// Fusion's bookkeeping and fused-id records: what the next fusion reads.
    pub bookkeeping: u64,
}

/// What an upload changed.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PutOutcome {
    /// Records written (new or changed).
    pub stored: u32,
    /// Identical re-uploads.
    pub unchanged: u32,
    /// Tiles that lost a keyframe whose id was uploaded at another position.
    pub moved_from: Vec<TileKey>,
}

/// A keyframe store.
pub trait MapStore: Send + Sync {
    /// Writes `keyframes` atomically and durably.
    ///
    /// # Errors
    /// Engine failure; then nothing was written.
    fn put(&self, keyframes: &[(TileKey, StoredKeyframe)]) -> Result<PutOutcome, StoreError>;
    /// The keyframes of one tile.
    ///
    /// # Errors
    /// Engine failure or a corrupt record.
    fn tile(&self, key: TileKey) -> Result<Vec<StoredKeyframe>, StoreError>;
    /// Totals per tile, in key order.
    ///
    /// # Errors
    /// Engine failure.
    fn tiles(&self) -> Result<Vec<TileStats>, StoreError>;
    /// Deletes a tile durably; returns the keyframes removed.
    ///
    /// # Errors
    /// Engine failure.
    fn delete_tile(&self, key: TileKey) -> Result<u32, StoreError>;
    /// A metadata value.
    ///
    /// # Errors
    /// Engine failure.
    fn meta(&self, name: &str) -> Result<Option<Vec<u8>>, StoreError>;
    /// Sets a metadata value durably.
    ///
    /// # Errors
    /// Engine failure.
    fn set_meta(&self, name: &str, value: &[u8]) -> Result<(), StoreError>;
    /// A tile's served (`book = false`) or bookkeeping landmark record.
    ///
    /// # Errors
    /// Engine failure.
    fn landmark_record(&self, key: TileKey, book: bool) -> Result<Option<Vec<u8>>, StoreError>;
    /// Writes one fusion atomically and durably.
    ///
    /// # Errors
    /// Engine failure; then nothing was written.
    fn put_landmarks(&self, write: &LandmarkWrite) -> Result<(), StoreError>;
    /// Whether keyframe `id` was fused already.
    ///
    /// # Errors
    /// Engine failure.
    fn fused(&self, id: u64) -> Result<bool, StoreError>;
    /// Bytes of the stored map.
    ///
    /// # Errors
    /// Engine failure.
    fn map_bytes(&self) -> Result<MapBytes, StoreError>;
    /// WGS84 (lat, lon) of every keyframe stored or fused so far.
    ///
    /// # Errors
    /// Engine failure.
    fn mapped_positions(&self) -> Result<Vec<(f64, f64)>, StoreError>;
    /// Opens a write section: the writes until [`MapStore::commit`] are one
    /// (all or nothing), and no other writer — in this process or, for a
    /// cluster store, on another node — writes in between, so what the
    /// section read is still true when it writes (a fusion's
    /// read-merge-write). Sled alone: one process-wide lock.
    ///
    /// # Errors
    /// The store cannot take writes now (a cluster store without NATS).
    fn begin(&self) -> Result<(), StoreError>;
    /// Makes the section's writes durable and visible, and ends it.
    ///
    /// # Errors
    /// Engine failure; then nothing of the section was written.
    fn commit(&self) -> Result<(), StoreError>;
    /// Ends the section, dropping what it wrote.
    fn abort(&self);
    /// The replication state, for a store that is a copy of a shared map.
    fn replication(&self) -> Option<Replication> {
        None
    }
}

/// Where a node's copy of a shared (cluster) map stands.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Replication {
    /// The map store (NATS) is reachable.
    pub connected: bool,
    /// The last stream sequence applied to this node's copy.
    pub applied_sequence: u64,
    /// The stream's last sequence when last asked.
    pub stream_sequence: u64,
    /// Messages the stream holds (it compacts to one per record key; removed records leave a marker).
    pub stream_records: u64,
    /// Records the copy is behind.
    pub lag_records: u64,
    /// Age of the oldest record not yet applied (0 when caught up), seconds.
    pub lag_seconds: f64,
}

/// A tree of the sled store. The tag is the export format's (the id index
/// is not exported) and the cluster's key prefix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tree {
    /// `meta`.
    Meta,
    /// `keyframes`.
    Keyframes,
    /// `landmarks` (served records).
    Landmarks,
    /// `landmark_book`.
    Book,
    /// `fused`.
    Fused,
    /// `keyframe_ids`.
    Ids,
}

impl Tree {
    /// Every tree, in tag order.
    pub const ALL: [Tree; 6] = [Tree::Meta, Tree::Keyframes, Tree::Landmarks, Tree::Book, Tree::Fused, Tree::Ids];

    /// The tag.
    pub fn tag(self) -> u8 {
        self as u8
    }

    /// The tree of a tag.
    pub fn of_tag(tag: u8) -> Option<Tree> {
        Tree::ALL.get(usize::from(tag)).copied()
    }
}

/// One record written (`Some`) or removed (`None`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Write {
    /// Its tree.
    pub tree: Tree,
    /// Its key.
    pub key: Vec<u8>,
    /// Its new value; `None` removes it.
    pub value: Option<Vec<u8>>,
}

impl Write {
    /// A value written.
    pub fn put(tree: Tree, key: &[u8], value: &[u8]) -> Write {
        Write { tree, key: key.to_vec(), value: Some(value.to_vec()) }
    }
    /// A record removed.
    pub fn remove(tree: Tree, key: &[u8]) -> Write {
        Write { tree, key: key.to_vec(), value: None }
    }
}

/// Local meta (never replicated): the last cluster stream sequence applied.
pub const APPLIED_SEQUENCE_KEY: &str = "cluster_applied_sequence";

/// The record bytes of a keyframe.
pub fn encode_record(k: &StoredKeyframe) -> Vec<u8> {
    let mut v = Vec::with_capacity(RECORD_HEADER + k.objects.len());
    v.push(SCHEMA_VERSION);
    let t = k.t_tile_from_keyframe.translation.vector;
    let q = k.t_tile_from_keyframe.rotation.quaternion();
    for f in [k.lat, k.lon, t.x, t.y, t.z, q.w, q.i, q.j, q.k] {
        v.extend_from_slice(&f.to_le_bytes());
    }
    v.extend_from_slice(&k.objects);
    v
}

fn decode_record(key: &[u8], v: &[u8]) -> Result<StoredKeyframe, StoreError> {
    let corrupt = |detail: &str| StoreError::Corrupt { key: hex(key), detail: detail.into() };
    if key.len() != 17 {
        return Err(corrupt("key is not 17 bytes"));
    }
    if v.len() < RECORD_HEADER || v[0] != SCHEMA_VERSION {
        return Err(corrupt("short record or unknown schema version"));
    }
    let f = |i: usize| f64::from_le_bytes(v[1 + 8 * i..9 + 8 * i].try_into().expect("8 bytes"));
    let q = UnitQuaternion::from_quaternion(Quaternion::new(f(5), f(6), f(7), f(8)));
    Ok(StoredKeyframe {
        id: u64::from_be_bytes(key[9..17].try_into().expect("8 bytes")),
        lat: f(0),
        lon: f(1),
        t_tile_from_keyframe: Pose::from_parts(Translation3::new(f(2), f(3), f(4)), q),
        objects: v[RECORD_HEADER..].to_vec(),
    })
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn record_key(tile: TileKey, id: u64) -> [u8; 17] {
    let mut k = [0u8; 17];
    k[..9].copy_from_slice(&tile.to_bytes());
    k[9..].copy_from_slice(&id.to_be_bytes());
    k
}

/// The sled-backed store.
pub struct SledStore {
    db: sled::Db,
    keyframes: sled::Tree,
    meta: sled::Tree,
    landmarks: sled::Tree,
    book: sled::Tree,
    fused: sled::Tree,
    ids: sled::Tree,
    // The write section: held from begin to commit/abort; writes outside a
    // section take it for themselves.
    section: Section,
    dir: std::path::PathBuf,
    // Writes that add bytes need this much free space left after them.
    min_free_bytes: std::sync::atomic::AtomicU64,
}

/// Free space a server's writes must leave by default (`min_free_bytes`).
pub const DEFAULT_MIN_FREE_BYTES: u64 = 64 << 20;

impl SledStore {
    /// Opens (or creates) the store in `dir`.
    ///
    /// # Errors
    /// When sled cannot open the folder.
    pub fn open(dir: &Path) -> Result<SledStore, StoreError> {
        let db = sled::Config::new().path(dir).mode(sled::Mode::HighThroughput).open()?;
        let keyframes = db.open_tree("keyframes")?;
        let meta = db.open_tree("meta")?;
        let landmarks = db.open_tree("landmarks")?;
        let book = db.open_tree("landmark_book")?;
        let fused = db.open_tree("fused")?;
        let ids = db.open_tree("keyframe_ids")?;
        let store = SledStore {
            db,
            keyframes,
            meta,
            landmarks,
            book,
            fused,
            ids,
            section: Section::default(),
            dir: dir.to_path_buf(),
            // Off until the server sets it (tools writing a store offline
            // have no reserve to keep).
            min_free_bytes: std::sync::atomic::AtomicU64::new(0),
        };
        store.index_ids()?;
        match store.meta("schema_version")? {
            None => store.set_meta("schema_version", &[SCHEMA_VERSION])?,
            Some(v) if v == [SCHEMA_VERSION] => {}
            Some(v) => {
                return Err(StoreError::Incompatible(format!(
                    "schema version {v:?}, this build reads {SCHEMA_VERSION}"
                )))
            }
        }
        Ok(store)
    }

    /// Writes every record (meta and keyframes) to `path`: `OLMAP1\n`, then
    /// per record `tree u8 · key len u32 LE · key · value len u32 LE · value`,
    /// then the record count (u64 LE) and an FNV-1a-64 of all bytes before it.
    ///
    /// # Errors
    /// Engine or file failure.
    pub fn export(&self, path: &Path) -> Result<u64, StoreError> {
        let mut out = b"OLMAP1\n".to_vec();
        let mut n = 0u64;
        for (tag, tree) in self.trees() {
            for kv in tree.iter() {
                let (k, v) = kv?;
                out.push(tag);
                out.extend_from_slice(&(k.len() as u32).to_le_bytes());
                out.extend_from_slice(&k);
                out.extend_from_slice(&(v.len() as u32).to_le_bytes());
                out.extend_from_slice(&v);
                n += 1;
            }
        }
        out.extend_from_slice(&n.to_le_bytes());
        let sum = fnv1a64(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        std::fs::write(path, out).map_err(|e| StoreError::Engine(format!("{}: {e}", path.display())))?;
        Ok(n)
    }

    /// Loads an [`SledStore::export`] file into this store, which must hold no keyframes.
    ///
    /// # Errors
    /// A non-empty store, or a file that is truncated, corrupt or not an export.
    pub fn import(&self, path: &Path) -> Result<u64, StoreError> {
        if !self.keyframes.is_empty() || !self.book.is_empty() {
            return Err(StoreError::Incompatible("import needs an empty store".into()));
        }
        let bytes = std::fs::read(path).map_err(|e| StoreError::Engine(format!("{}: {e}", path.display())))?;
        let bad = |d: &str| StoreError::Corrupt { key: path.display().to_string(), detail: d.into() };
        if bytes.len() < 7 + 16 || &bytes[..7] != b"OLMAP1\n" {
            return Err(bad("not an objloc map export"));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 8);
        if fnv1a64(body).to_le_bytes() != tail {
            return Err(bad("checksum mismatch: truncated or corrupt"));
        }
        let count = u64::from_le_bytes(body[body.len() - 8..].try_into().expect("8 bytes"));
        let records = &body[7..body.len() - 8];
        let mut batches: [sled::Batch; 5] = Default::default();
        let (mut pos, mut n) = (0usize, 0u64);
        let take = |pos: &mut usize, len: usize| -> Result<&[u8], StoreError> {
            let s = records.get(*pos..*pos + len).ok_or_else(|| bad("record runs past the end"))?;
            *pos += len;
            Ok(s)
        };
        while pos < records.len() {
            let tag = take(&mut pos, 1)?[0];
            let kl = u32::from_le_bytes(take(&mut pos, 4)?.try_into().expect("4 bytes")) as usize;
            let k = take(&mut pos, kl)?.to_vec();
            let vl = u32::from_le_bytes(take(&mut pos, 4)?.try_into().expect("4 bytes")) as usize;
            let v = take(&mut pos, vl)?.to_vec();
            match tag {
                0 | 2..=4 => {}
                1 => {
                    decode_record(&k, &v)?;
                }
                _ => return Err(bad("unknown tree tag")),
            }
            batches[usize::from(tag)].insert(k, v);
            n += 1;
        }
        if n != count {
            return Err(bad("record count mismatch"));
        }
        for ((_, tree), batch) in self.trees().into_iter().zip(batches) {
            tree.apply_batch(batch)?;
        }
        self.db.flush()?;
        self.index_ids()?;
        Ok(n)
    }

    /// Builds the id index from the keyframes when it is missing (a store
    /// from before it, or one just imported).
    fn index_ids(&self) -> Result<(), StoreError> {
        if !self.ids.is_empty() || self.keyframes.is_empty() {
            return Ok(());
        }
        let mut batch = sled::Batch::default();
        for kv in self.keyframes.iter() {
            let (k, _) = kv?;
            if k.len() == 17 {
                batch.insert(&k[9..], &k[..9]);
            }
        }
        self.ids.apply_batch(batch)?;
        self.ids.flush()?;
        Ok(())
    }

    /// The trees with their export tags.
    fn trees(&self) -> [(u8, &sled::Tree); 5] {
        [(0, &self.meta), (1, &self.keyframes), (2, &self.landmarks), (3, &self.book), (4, &self.fused)]
    }

    /// Bytes on disk (sled's estimate).
    pub fn size_on_disk(&self) -> u64 {
        self.db.size_on_disk().unwrap_or(0)
    }
}

impl SledStore {
    /// The writes that store `keyframes` (an id uploaded at another
    /// position moves: its old record goes), and what they change.
    ///
    /// # Errors
    /// Engine failure or a corrupt index.
    pub fn plan_put(&self, keyframes: &[(TileKey, StoredKeyframe)]) -> Result<(Vec<Write>, PutOutcome), StoreError> {
        let mut out = PutOutcome::default();
        let mut writes = Vec::new();
        for (tile, k) in keyframes {
            let key = record_key(*tile, k.id);
            let value = encode_record(k);
            let id = k.id.to_be_bytes();
            if let Some(old) = self.ids.get(id)? {
                if old.as_ref() != tile.to_bytes() {
                    let old_tile = TileKey::from_bytes(&old).ok_or_else(|| StoreError::Corrupt {
                        key: hex(&id),
                        detail: "keyframe_ids: bad tile".into(),
                    })?;
                    writes.push(Write::remove(Tree::Keyframes, &record_key(old_tile, k.id)));
                    out.moved_from.push(old_tile);
                }
            }
            if self.keyframes.get(key)?.is_some_and(|old| old == value) {
                out.unchanged += 1;
            } else {
                writes.push(Write::put(Tree::Keyframes, &key, &value));
                writes.push(Write::put(Tree::Ids, &id, &tile.to_bytes()));
                out.stored += 1;
            }
        }
        Ok((writes, out))
    }

    /// The writes that delete a tile, and how many keyframes and landmarks go.
    ///
    /// # Errors
    /// Engine failure.
    pub fn plan_delete_tile(&self, key: TileKey) -> Result<(Vec<Write>, u32), StoreError> {
        let mut writes = Vec::new();
        let mut n = 0;
        for kv in self.keyframes.scan_prefix(key.to_bytes()) {
            let (k, _) = kv?;
            writes.push(Write::remove(Tree::Keyframes, &k));
            n += 1;
        }
        if n > 0 {
            for kv in self.ids.iter() {
                let (id, tile) = kv?;
                if tile.as_ref() == key.to_bytes() {
                    writes.push(Write::remove(Tree::Ids, &id));
                }
            }
        }
        if let Some(v) = self.landmarks.get(key.to_bytes())? {
            n += (v.len().saturating_sub(1) / objloc_core::landmark::SERVED_BYTES) as u32;
            writes.push(Write::remove(Tree::Landmarks, &key.to_bytes()));
        }
        if self.book.get(key.to_bytes())?.is_some() {
            writes.push(Write::remove(Tree::Book, &key.to_bytes()));
        }
        Ok((writes, n))
    }

    /// The writes of one fusion.
    pub fn plan_landmarks(write: &LandmarkWrite) -> Vec<Write> {
        let mut writes = Vec::new();
        for (tile, s, b) in &write.tiles {
            let key = tile.to_bytes();
            // A header byte alone: no landmark left in the tile.
            writes.push(if s.len() <= 1 {
                Write::remove(Tree::Landmarks, &key)
            } else {
                Write::put(Tree::Landmarks, &key, s)
            });
            writes.push(if b.len() <= 1 { Write::remove(Tree::Book, &key) } else { Write::put(Tree::Book, &key, b) });
        }
        for (id, lat, lon) in &write.fused {
            let mut v = write.pass.to_le_bytes().to_vec();
            v.extend_from_slice(&lat.to_le_bytes());
            v.extend_from_slice(&lon.to_le_bytes());
            writes.push(Write::put(Tree::Fused, &id.to_be_bytes(), &v));
        }
        writes.push(Write::put(Tree::Meta, FUSION_PASS_KEY.as_bytes(), &write.pass.to_le_bytes()));
        writes
    }

    /// Sets the free space a write that adds bytes must leave on the store's disk.
    pub fn set_min_free_bytes(&self, bytes: u64) {
        self.min_free_bytes.store(bytes, std::sync::atomic::Ordering::Relaxed);
    }

    /// Refuses new writes that would leave less than `min_free_bytes` free on
    /// the store's disk. A write that removes records (a tile delete: it also
    /// bumps the map version) may use the reserve — that is what the reserve
    /// is kept for, so that an operator can still delete on a full disk. A
    /// cluster follower does not check (it must apply what the stream holds).
    ///
    /// # Errors
    /// [`StoreError::Full`], naming what is free and what is needed.
    pub fn check_room(&self, writes: &[Write]) -> Result<(), StoreError> {
        let adds: u64 = writes.iter().filter_map(|w| w.value.as_ref().map(|v| (v.len() + w.key.len()) as u64)).sum();
        if adds == 0 {
            return Ok(());
        }
        let removes = writes.iter().any(|w| w.value.is_none());
        let reserve = if removes { 0 } else { self.min_free_bytes.load(std::sync::atomic::Ordering::Relaxed) };
        let free = fs2::available_space(&self.dir).map_err(|e| StoreError::Engine(format!("free space: {e}")))?;
        // sled appends: a write costs about twice its bytes on disk until it
        // compacts, counted as 4× for slack.
        let needed = reserve.saturating_add(adds.saturating_mul(4));
        if free < needed {
            metrics::counter!("objloc_store_full_refusals_total").increment(1);
            return Err(StoreError::Full(format!(
                "the map store's disk is full: {free} bytes free, this write needs {needed} (min_free_bytes {reserve} \
                 + 4 × {adds}); nothing was written — free space or grow the volume, then retry"
            )));
        }
        Ok(())
    }

    /// Applies writes in one transaction and flushes (the durability point),
    /// recording `applied` (a cluster stream sequence) with them.
    ///
    /// # Errors
    /// Engine failure (a full disk included); then nothing was written.
    pub fn apply(&self, writes: &[Write], applied: Option<u64>) -> Result<(), StoreError> {
        use sled::transaction::{TransactionError, Transactional};
        if writes.is_empty() && applied.is_none() {
            return Ok(());
        }
        (&self.meta, &self.keyframes, &self.landmarks, &self.book, &self.fused, &self.ids)
            .transaction(|(meta, keyframes, landmarks, book, fused, ids)| {
                for w in writes {
                    let tree = match w.tree {
                        Tree::Meta => meta,
                        Tree::Keyframes => keyframes,
                        Tree::Landmarks => landmarks,
                        Tree::Book => book,
                        Tree::Fused => fused,
                        Tree::Ids => ids,
                    };
                    match &w.value {
                        Some(v) => tree.insert(w.key.as_slice(), v.as_slice())?,
                        None => tree.remove(w.key.as_slice())?,
                    };
                }
                if let Some(seq) = applied {
                    meta.insert(APPLIED_SEQUENCE_KEY, &seq.to_le_bytes()[..])?;
                }
                Ok(())
            })
            .map_err(|e: TransactionError<()>| StoreError::Engine(format!("{e:?}")))?;
        self.db.flush()?;
        Ok(())
    }

    /// The write section (a cluster store shares it: one writer per process).
    pub fn section(&self) -> &Section {
        &self.section
    }

    /// Runs `plan` inside this thread's write section, or as a write of its own.
    fn write<T>(&self, plan: impl FnOnce() -> Result<(Vec<Write>, T), StoreError>) -> Result<T, StoreError> {
        self.section.write(|| self.begin(), plan, || self.commit())
    }
}

impl MapStore for SledStore {
    fn put(&self, keyframes: &[(TileKey, StoredKeyframe)]) -> Result<PutOutcome, StoreError> {
        self.write(|| self.plan_put(keyframes))
    }

    fn begin(&self) -> Result<(), StoreError> {
        self.section.begin()
    }

    fn commit(&self) -> Result<(), StoreError> {
        let writes = self.section.take()?;
        let done = self.check_room(&writes).and_then(|()| self.apply(&writes, None));
        self.section.end();
        done
    }

    fn abort(&self) {
        self.section.end();
    }

    fn tile(&self, key: TileKey) -> Result<Vec<StoredKeyframe>, StoreError> {
        self.keyframes
            .scan_prefix(key.to_bytes())
            .map(|kv| {
                let (k, v) = kv?;
                decode_record(&k, &v)
            })
            .collect()
    }

    fn tiles(&self) -> Result<Vec<TileStats>, StoreError> {
        let mut out: Vec<TileStats> = Vec::new();
        for kv in self.keyframes.iter() {
            let (k, v) = kv?;
            let tile = TileKey::from_bytes(&k)
                .ok_or_else(|| StoreError::Corrupt { key: hex(&k), detail: "short key".into() })?;
            match out.last_mut() {
                Some(t) if t.key == tile => {
                    t.keyframes += 1;
                    t.bytes += v.len() as u64;
                }
                _ => out.push(TileStats { key: tile, keyframes: 1, landmarks: 0, bytes: v.len() as u64 }),
            }
        }
        for kv in self.landmarks.iter() {
            let (k, v) = kv?;
            let tile = TileKey::from_bytes(&k)
                .ok_or_else(|| StoreError::Corrupt { key: hex(&k), detail: "short key".into() })?;
            let landmarks = (v.len().saturating_sub(1) / objloc_core::landmark::SERVED_BYTES) as u32;
            out.push(TileStats { key: tile, keyframes: 0, landmarks, bytes: v.len() as u64 });
        }
        out.sort_by_key(|t| t.key.to_bytes());
        Ok(out)
    }

    fn meta(&self, name: &str) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self.meta.get(name)?.map(|v| v.to_vec()))
    }

    fn landmark_record(&self, key: TileKey, book: bool) -> Result<Option<Vec<u8>>, StoreError> {
        let tree = if book { &self.book } else { &self.landmarks };
        Ok(tree.get(key.to_bytes())?.map(|v| v.to_vec()))
    }

    fn fused(&self, id: u64) -> Result<bool, StoreError> {
        Ok(self.fused.contains_key(id.to_be_bytes())?)
    }

    fn mapped_positions(&self) -> Result<Vec<(f64, f64)>, StoreError> {
        let f64_at =
            |v: &[u8], at: usize| v.get(at..at + 8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")));
        let mut out = Vec::new();
        // A keyframe record starts `version u8 · lat f64 · lon f64`; a
        // fused record `pass u32 · lat f64 · lon f64`.
        for (tree, at) in [(&self.keyframes, 1), (&self.fused, 4)] {
            for kv in tree.iter() {
                let (k, v) = kv?;
                let (Some(lat), Some(lon)) = (f64_at(&v, at), f64_at(&v, at + 8)) else {
                    return Err(StoreError::Corrupt {
                        key: hex(&k),
                        detail: "record too short for its position".into(),
                    });
                };
                out.push((lat, lon));
            }
        }
        Ok(out)
    }

    fn map_bytes(&self) -> Result<MapBytes, StoreError> {
        let bytes = |tree: &sled::Tree| -> Result<u64, StoreError> {
            tree.iter().try_fold(0u64, |acc, kv| {
                let (k, v) = kv?;
                Ok(acc + (k.len() + v.len()) as u64)
            })
        };
        Ok(MapBytes {
            keyframes: bytes(&self.keyframes)?,
            landmarks: bytes(&self.landmarks)?,
            bookkeeping: bytes(&self.book)? + bytes(&self.fused)?,
        })
    }

    fn delete_tile(&self, key: TileKey) -> Result<u32, StoreError> {
        self.write(|| self.plan_delete_tile(key))
    }

    fn set_meta(&self, name: &str, value: &[u8]) -> Result<(), StoreError> {
        self.write(|| Ok((vec![Write::put(Tree::Meta, name.as_bytes(), value)], ())))
    }

    fn put_landmarks(&self, write: &LandmarkWrite) -> Result<(), StoreError> {
        self.write(|| Ok((SledStore::plan_landmarks(write), ())))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kf(id: u64) -> StoredKeyframe {
        StoredKeyframe {
            id,
            lat: 49.0,
            lon: 8.4,
            t_tile_from_keyframe: Pose::new(
                nalgebra::Vector3::new(1.0, 2.0, 3.0),
                nalgebra::Vector3::new(0.0, 0.0, 1.0),
            ),
            objects: vec![1, 2, 3],
        }
    }

    #[test]
    fn put_is_idempotent_and_survives_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let t = TileKey::of(49.0, 8.4);
        {
            let s = SledStore::open(dir.path()).unwrap();
            let put = |n: u32, u: u32| PutOutcome { stored: n, unchanged: u, moved_from: Vec::new() };
            assert_eq!(s.put(&[(t, kf(1)), (t, kf(2))]).unwrap(), put(2, 0));
            assert_eq!(s.put(&[(t, kf(1))]).unwrap(), put(0, 1));
        }
        let s = SledStore::open(dir.path()).unwrap();
        let got = s.tile(t).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].id, 1);
        assert!((got[0].t_tile_from_keyframe.translation.vector.z - 3.0).abs() < 1e-12);
        assert_eq!(s.tiles().unwrap()[0].keyframes, 2);
        // Export, import into an empty store: the same records back.
        let file = dir.path().join("map.olmap");
        assert_eq!(s.export(&file).unwrap(), 3); // schema_version + 2 keyframes
        let other = tempfile::tempdir().unwrap();
        let t2 = SledStore::open(other.path()).unwrap();
        t2.import(&file).unwrap();
        assert_eq!(t2.tile(t).unwrap(), s.tile(t).unwrap());
        assert!(t2.import(&file).is_err(), "import into a non-empty store is refused");
        let mut bytes = std::fs::read(&file).unwrap();
        bytes.truncate(bytes.len() - 3);
        std::fs::write(&file, &bytes).unwrap();
        assert!(SledStore::open(tempfile::tempdir().unwrap().path()).unwrap().import(&file).is_err());
        assert_eq!(s.delete_tile(t).unwrap(), 2);
        assert!(s.tile(t).unwrap().is_empty());
    }

    #[test]
    fn an_id_names_one_keyframe_uploaded_elsewhere_it_moves() {
        // Issue 14: the same id at two positions was stored twice.
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (TileKey::of(49.0, 8.4), TileKey::of(49.01, 8.42));
        assert_ne!(a, b);
        let s = SledStore::open(dir.path()).unwrap();
        s.put(&[(a, kf(7)), (a, kf(8))]).unwrap();
        let out = s.put(&[(b, kf(7))]).unwrap();
        assert_eq!((out.stored, out.moved_from), (1, vec![a]));
        assert_eq!(s.tile(a).unwrap().iter().map(|k| k.id).collect::<Vec<_>>(), vec![8]);
        assert_eq!(s.tile(b).unwrap().iter().map(|k| k.id).collect::<Vec<_>>(), vec![7]);
        // The index survives a reopen, and a store without it is indexed at open.
        drop(s);
        let s = SledStore::open(dir.path()).unwrap();
        s.ids.clear().unwrap();
        drop(s);
        let s = SledStore::open(dir.path()).unwrap();
        let out = s.put(&[(a, kf(7))]).unwrap();
        assert_eq!(out.moved_from, vec![b]);
        assert!(s.tile(b).unwrap().is_empty());
    }
}
