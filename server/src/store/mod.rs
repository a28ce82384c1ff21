//! The map store: keyframes grouped by tile, landmarks, and the drives
//! that made them, behind [`MapStore`] so another engine can replace sled.
//! The sled layout (byte layouts in `keys.rs`; a keyframe's *identity* is
//! (drive, id), `keys::identity`):
//!
//! - tree `keyframes` (a keyframe map): key `tile (9 B, see core/src/geo.rs)
//!   · identity`, value `keys::encode_record`.
//! - tree `keyframe_ids`: key identity, value its tile (9 B) — derived from
//!   `keyframes` (rebuilt at open when missing; not exported).
//! - tree `meta`: `schema_version`, `label_set_version`,
//!   `extraction_fingerprint`, `map_version`, `map_kind`, `fusion_pass`, `map_id`.
//! - landmark maps (core/src/landmark/record.rs has the record layouts):
//!   tree `landmarks`, key `tile (9 B)`, the served record (13 B per
//!   landmark); tree `landmark_book`, key `tile`, fusion's bookkeeping record;
//!   tree `fused`, key identity, value `keys::FusedRecord` (the pass that
//!   fused it, where, and a hash of its content) — what makes a re-upload
//!   change nothing, a reused identity with other content a conflict, and
//!   what the mapped length is measured against. Written by stores before
//!   fused blocks; read as they are, no longer written.
//! - tree `staged`: key identity, value the keyframe record — a named
//!   drive's keyframes uploaded but not yet fused (fusion waits for the
//!   drive's end: `service/drives.rs`); tree `drives`: key the drive's name,
//!   value `drives::DriveRecord`; tree `positions`: key `tile · identity`,
//!   value lat, lon (f64 LE) of each fused keyframe — the `fused` positions
//!   by tile, so that what a fusion reads is bounded by the tiles it
//!   touches ([`positions_near`]), not the map. Written by stores before
//!   fused blocks; read as they are, no longer written.
//! - tree `fused_blocks` (what `fused` and `positions` were, in ~1/100 of the
//!   keys): key `keys::fused_block_prefix · pass`, value the content hash of
//!   each keyframe of that drive and id block the pass fused
//!   (`keys::fused_blocks`); tree `tile_positions`: key `tile · pass`, the
//!   positions that pass fused in the tile (`keys::tile_positions`, 8 B each). A pass
//!   writes each of its records once and never rewrites one: sled spent
//!   ~110 B of disk on each small record (a store 38× its served map).
//!
//! A write is one sled transaction (all or nothing) flushed before it is
//! acknowledged; an identical re-upload writes nothing; a fusion writes
//! landmarks, books, fused records and the drive's record in one.

mod drives;
mod keys;
mod plan;
mod section;
mod sled_store;

use objloc_core::geo::TileKey;
use objloc_core::Pose;

pub use drives::{describe, drive, drives, identify, staged, staged_keys, DriveRecord, Fresh, Identified};
pub use keys::{content_hash, encode_record, identity, FusedRecord, MAX_DRIVE_NAME};
pub use plan::conflict;
pub use section::Section;
pub use sled_store::{SledStore, DEFAULT_MIN_FREE_BYTES};

/// Version of the record layout.
pub const SCHEMA_VERSION: u8 = 1;
/// Meta key of the last fusion pass (u32 LE): present once a landmark map has fused anything.
pub const FUSION_PASS_KEY: &str = "fusion_pass";
/// Meta key of the map's identity: a random id written with its first
/// record, which a wiped or new store does not have (what an uploader's
/// acknowledgement log is kept against).
pub const MAP_ID_KEY: &str = "map_id";

/// A keyframe as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredKeyframe {
    /// The drive that recorded it (empty: the unnamed drive of uploads that name none).
    pub drive: String,
    /// Keyframe id, unique in its drive.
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
    /// A keyframe's identity (drive, id) is stored with other content
    /// (nothing was written).
    #[error("{0}")]
    Conflict(String),
    /// A regional node takes no writes (`cluster/region.rs`).
    #[error("{0}")]
    Regional(String),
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

/// A record's key and value.
pub type Record = (Vec<u8>, Vec<u8>);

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
/// empty served record deletes the tile), the keyframes it fused (by
/// identity, their staged records removed), and the pass number.
#[derive(Debug, Clone, Default)]
pub struct LandmarkWrite {
    /// (tile, served record, bookkeeping record).
    pub tiles: Vec<(TileKey, Vec<u8>, Vec<u8>)>,
    /// Keyframes fused.
    pub fused: Vec<FusedKeyframe>,
    /// The pass.
    pub pass: u32,
    /// The drive's record after the fusion (a named drive).
    pub drive: Option<(String, DriveRecord)>,
}

/// A keyframe a fusion took in: who it is, where it was, and what it held.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedKeyframe {
    /// Its drive.
    pub drive: String,
    /// Its id in the drive.
    pub id: u64,
    /// Where it was.
    pub lat: f64,
    /// Where it was.
    pub lon: f64,
    /// [`content_hash`] of its record.
    pub hash: u64,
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

impl MapBytes {
    /// Which of the three a tree's records count in (`None`: neither — the
    /// meta records and the derived id index).
    pub fn share(tree: Tree) -> Option<fn(&mut MapBytes) -> &mut u64> {
        match tree {
            Tree::Keyframes => Some(|b| &mut b.keyframes),
            Tree::Landmarks => Some(|b| &mut b.landmarks),
            Tree::Book
            | Tree::Fused
            | Tree::Staged
            | Tree::Drives
            | Tree::Positions
            | Tree::FusedBlocks
            | Tree::TilePositions => Some(|b| &mut b.bookkeeping),
            Tree::Meta | Tree::Ids => None,
        }
    }

    /// 24 bytes: the three counts, u64 LE each.
    pub fn encode(&self) -> [u8; 24] {
        let mut out = [0u8; 24];
        for (i, v) in [self.keyframes, self.landmarks, self.bookkeeping].into_iter().enumerate() {
            out[8 * i..8 * i + 8].copy_from_slice(&v.to_le_bytes());
        }
        out
    }

    /// [`MapBytes::encode`]'s bytes; `None` when they are not 24.
    pub fn decode(b: &[u8]) -> Option<MapBytes> {
        let at = |i: usize| Some(u64::from_le_bytes(b.get(8 * i..8 * i + 8)?.try_into().ok()?));
        (b.len() == 24).then_some(MapBytes { keyframes: at(0)?, landmarks: at(1)?, bookkeeping: at(2)? })
    }
}

/// What an upload changed.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct PutOutcome {
    /// Records written (new or changed).
    pub stored: u32,
    /// Identical re-uploads.
    pub unchanged: u32,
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
    /// One record of any tree.
    ///
    /// # Errors
    /// Engine failure.
    fn get(&self, tree: Tree, key: &[u8]) -> Result<Option<Vec<u8>>, StoreError>;
    /// Every record of `tree` whose key starts with `prefix`, in key order.
    ///
    /// # Errors
    /// Engine failure.
    fn scan(&self, tree: Tree, prefix: &[u8]) -> Result<Vec<Record>, StoreError>;
    /// Writes records atomically and durably (inside a section: with it).
    ///
    /// # Errors
    /// Engine failure; then nothing was written.
    fn put_records(&self, writes: Vec<Write>) -> Result<(), StoreError>;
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
    /// The part of the map this store holds, for a regional copy.
    fn region(&self) -> Option<&crate::cluster::region::Region> {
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
    /// `staged`.
    Staged,
    /// `drives`.
    Drives,
    /// `positions`.
    Positions,
    /// `fused_blocks`.
    FusedBlocks,
    /// `tile_positions`.
    TilePositions,
}

impl Tree {
    /// Every tree, in tag order.
    pub const ALL: [Tree; 11] = [
        Tree::Meta,
        Tree::Keyframes,
        Tree::Landmarks,
        Tree::Book,
        Tree::Fused,
        Tree::Ids,
        Tree::Staged,
        Tree::Drives,
        Tree::Positions,
        Tree::FusedBlocks,
        Tree::TilePositions,
    ];

    /// The tag.
    pub fn tag(self) -> u8 {
        self as u8
    }

    /// The tree of a tag.
    pub fn of_tag(tag: u8) -> Option<Tree> {
        Tree::ALL.get(usize::from(tag)).copied()
    }

    /// Whether its keys begin with their tile (9 bytes): the trees a
    /// localisation reads, which a regional node holds for its region.
    pub fn is_tiled(self) -> bool {
        matches!(self, Tree::Keyframes | Tree::Landmarks | Tree::Book | Tree::Positions | Tree::TilePositions)
    }

    /// The tile a record of this tree belongs to (`None` for the trees
    /// that are not [`Tree::is_tiled`]).
    pub fn tile_of(self, key: &[u8]) -> Option<TileKey> {
        if self.is_tiled() {
            TileKey::from_bytes(key.get(..9)?)
        } else {
            None
        }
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

/// A digest of what localisation reads — every served landmark record and
/// keyframe record, keys and values in key order (FNV-1a-64): equal maps,
/// equal digests (replicas, uploads batched differently).
///
/// # Errors
/// Engine failure.
pub fn served_digest(store: &dyn MapStore) -> Result<u64, StoreError> {
    let mut h = objloc_core::hash::FNV_OFFSET;
    for tree in [Tree::Landmarks, Tree::Keyframes] {
        for (k, v) in store.scan(tree, &[])? {
            for part in [&[tree.tag()][..], &(k.len() as u32).to_le_bytes(), &k, &(v.len() as u32).to_le_bytes(), &v] {
                h = objloc_core::hash::fnv1a64_more(h, part);
            }
        }
    }
    Ok(h)
}

/// WGS84 (lat, lon) of every keyframe stored or fused in `tiles`: what
/// the mapped length of an upload there is measured against
/// (`objloc_core::coverage`), read from those tiles only.
///
/// # Errors
/// Engine failure or a corrupt record.
pub fn positions_near(
    store: &dyn MapStore,
    tiles: &std::collections::BTreeSet<TileKey>,
) -> Result<Vec<(f64, f64)>, StoreError> {
    let f64_at = |v: &[u8], at: usize| v.get(at..at + 8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")));
    let mut out = Vec::new();
    for tile in tiles {
        // A keyframe record starts `version u8 · lat f64 · lon f64`; a
        // position record is `lat f64 · lon f64`.
        for (tree, at) in [(Tree::Keyframes, 1), (Tree::Positions, 0)] {
            for (k, v) in store.scan(tree, &tile.to_bytes())? {
                match (f64_at(&v, at), f64_at(&v, at + 8)) {
                    (Some(lat), Some(lon)) => out.push((lat, lon)),
                    _ => {
                        return Err(StoreError::Corrupt {
                            key: keys::hex(&k),
                            detail: "record too short for its position".into(),
                        })
                    }
                }
            }
        }
        for (k, v) in store.scan(Tree::TilePositions, &tile.to_bytes())? {
            out.extend(keys::decode_positions(&k, &v)?);
        }
    }
    Ok(out)
}

/// A fused keyframe's position record (tree `positions`, stores before
/// fused blocks): key `tile · identity`, value lat, lon.
pub fn position_record(identity: &[u8], lat: f64, lon: f64) -> (Vec<u8>, Vec<u8>) {
    let mut key = TileKey::of(lat, lon).to_bytes().to_vec();
    key.extend_from_slice(identity);
    let mut value = lat.to_le_bytes().to_vec();
    value.extend_from_slice(&lon.to_le_bytes());
    (key, value)
}

/// Local meta (never replicated): the last cluster stream sequence applied.
pub const APPLIED_SEQUENCE_KEY: &str = "cluster_applied_sequence";

/// Meta key of the store's byte totals ([`MapBytes`], kept by the engine in
/// every write's transaction: totals without a scan of the map). Each store
/// keeps its own, like [`APPLIED_SEQUENCE_KEY`]: never planned, journalled or
/// replicated.
pub const MAP_BYTES_KEY: &str = "store_map_bytes";
