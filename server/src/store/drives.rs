//! Drives in the store: each drive's record, its staged keyframes, and how
//! an uploaded keyframe stands against what the map holds under its
//! identity (drive, id). Written over [`MapStore`]'s plain record calls, so
//! the sled store and the cluster store share it.

use objloc_core::geo::TileKey;

use super::keys::{self, content_hash, decode_record, FusedRecord};
use super::{MapStore, Record, StoreError, StoredKeyframe, Tree};

/// A named drive's state (tree `drives`, key its name).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct DriveRecord {
    /// Keyframes arrived and not yet fused: the drive is open.
    pub staged: u32,
    /// When its last keyframe arrived, ms since the Unix epoch (the quiet
    /// time of `drive_quiet_s` counts from it).
    pub last_write_ms: u64,
    /// Keyframes fused so far.
    pub fused: u32,
    /// Fusion passes it took (1 unless keyframes arrived after it closed).
    pub passes: u32,
    /// Who opened it now: the 32 bits of its operator token's fingerprint
    /// (`auth::token_id`), 0 for the server's own or a record from before
    /// owners. Open drives and staged keyframes are bounded per owner.
    pub owner: u32,
}

const DRIVE_RECORD_VERSION: u8 = 2;

impl DriveRecord {
    /// Whether keyframes wait for the drive's end.
    pub fn open(&self) -> bool {
        self.staged > 0
    }

    /// `version u8 · staged u32 · last_write_ms u64 · fused u32 · passes u32
    /// · owner u32`, LE (version 1 had no owner).
    pub fn encode(&self) -> Vec<u8> {
        let mut v = vec![DRIVE_RECORD_VERSION];
        v.extend_from_slice(&self.staged.to_le_bytes());
        v.extend_from_slice(&self.last_write_ms.to_le_bytes());
        v.extend_from_slice(&self.fused.to_le_bytes());
        v.extend_from_slice(&self.passes.to_le_bytes());
        v.extend_from_slice(&self.owner.to_le_bytes());
        v
    }

    /// The record, or `None` when it does not parse.
    pub fn decode(v: &[u8]) -> Option<DriveRecord> {
        let owned = match (v.first(), v.len()) {
            (Some(1), 21) => false,
            (Some(&DRIVE_RECORD_VERSION), 25) => true,
            _ => return None,
        };
        let u32_at = |at: usize| u32::from_le_bytes(v[at..at + 4].try_into().expect("4 bytes"));
        Some(DriveRecord {
            staged: u32_at(1),
            last_write_ms: u64::from_le_bytes(v[5..13].try_into().expect("8 bytes")),
            fused: u32_at(13),
            passes: u32_at(17),
            owner: if owned { u32_at(21) } else { 0 },
        })
    }
}

/// A drive's record.
///
/// # Errors
/// Engine failure or a corrupt record.
pub fn drive(store: &dyn MapStore, name: &str) -> Result<Option<DriveRecord>, StoreError> {
    store
        .get(Tree::Drives, name.as_bytes())?
        .map(|v| {
            DriveRecord::decode(&v).ok_or_else(|| StoreError::Corrupt {
                key: format!("drive {name:?}"),
                detail: "bad drive record".into(),
            })
        })
        .transpose()
}

/// Every named drive and its record, by name.
///
/// # Errors
/// Engine failure or a corrupt record.
pub fn drives(store: &dyn MapStore) -> Result<Vec<(String, DriveRecord)>, StoreError> {
    store
        .scan(Tree::Drives, &[])?
        .into_iter()
        .map(|(k, v)| {
            let name = String::from_utf8_lossy(&k).into_owned();
            let r = DriveRecord::decode(&v).ok_or_else(|| StoreError::Corrupt {
                key: format!("drive {name:?}"),
                detail: "bad drive record".into(),
            })?;
            Ok((name, r))
        })
        .collect()
}

/// A keyframe new to the map, to fuse: its tile, the keyframe, and the
/// [`content_hash`] of its record as uploaded (what its identity is known by
/// once fused; a decoded record re-encodes with its rotation renormalised,
/// so the hash is taken of the bytes, not recomputed).
pub type Fresh = (TileKey, StoredKeyframe, u64);

/// A named drive's staged records (key, value), each with its keyframe, by id.
fn staged_records(store: &dyn MapStore, drive: &str) -> Result<Vec<(Record, StoredKeyframe)>, StoreError> {
    let mut out = Vec::new();
    for (k, v) in store.scan(Tree::Staged, &keys::drive_prefix(drive))? {
        // The prefix `len · name` names one drive exactly; the check
        // guards a corrupt key.
        let r = decode_record(&k, &v)?;
        if r.drive == drive {
            out.push(((k, v), r));
        }
    }
    Ok(out)
}

/// A named drive's staged keyframes, by id.
///
/// # Errors
/// Engine failure or a corrupt record.
pub fn staged(store: &dyn MapStore, drive: &str) -> Result<Vec<Fresh>, StoreError> {
    Ok(staged_records(store, drive)?
        .into_iter()
        .map(|((_, v), r)| (TileKey::of(r.lat, r.lon), r, content_hash(&v)))
        .collect())
}

/// The store keys of a named drive's staged keyframes.
///
/// # Errors
/// Engine failure or a corrupt record.
pub fn staged_keys(store: &dyn MapStore, drive: &str) -> Result<Vec<Vec<u8>>, StoreError> {
    Ok(staged_records(store, drive)?.into_iter().map(|((k, _), _)| k).collect())
}

/// How an uploaded keyframe stands against the map.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Identified {
    /// Its identity is new to the map.
    New,
    /// The same identity with the same content: nothing to do.
    Unchanged,
    /// The same identity with other content: what the map holds, said.
    Conflict(String),
}

/// How keyframe `k` (its record bytes `record`) stands against what the map
/// holds under its identity: a keyframe map's record, a fused keyframe's
/// hash, or a staged record.
///
/// # Errors
/// Engine failure or a corrupt record.
pub fn identify(store: &dyn MapStore, k: &StoredKeyframe, record: &[u8]) -> Result<Identified, StoreError> {
    let id = keys::identity(&k.drive, k.id);
    let same_or = |held: &[u8], what: String| {
        if held == record {
            Identified::Unchanged
        } else {
            Identified::Conflict(what)
        }
    };
    if let Some(tile) = store.get(Tree::Ids, &id)? {
        let tile = TileKey::from_bytes(&tile)
            .ok_or_else(|| StoreError::Corrupt { key: keys::hex(&id), detail: "keyframe_ids: bad tile".into() })?;
        let mut key = tile.to_bytes().to_vec();
        key.extend_from_slice(&id);
        if let Some(held) = store.get(Tree::Keyframes, &key)? {
            let old = decode_record(&id, &held)?;
            return Ok(same_or(&held, format!("stored in tile {tile}: {}", describe(&old))));
        }
    }
    for (key, v) in store.scan(Tree::FusedBlocks, &keys::fused_block_prefix(&k.drive, k.id))? {
        let bad = || StoreError::Corrupt { key: keys::hex(&key), detail: "bad fused block".into() };
        let (Some(pass), Some(hash)) =
            (keys::pass_of_block_key(&key), keys::hash_in_block(&v, k.id).map_err(|()| bad())?)
        else {
            continue;
        };
        return Ok(if hash == content_hash(record) {
            Identified::Unchanged
        } else {
            Identified::Conflict(format!("fused in pass {pass}"))
        });
    }
    // Stores from before fused blocks: a record per fused keyframe.
    if let Some(v) = store.get(Tree::Fused, &id)? {
        let f = FusedRecord::decode(&v)
            .ok_or_else(|| StoreError::Corrupt { key: keys::hex(&id), detail: "bad fused record".into() })?;
        // A store from before drives kept no hash: the same identity is
        // taken as the same keyframe, as it was then.
        return Ok(match f.hash {
            Some(h) if h != content_hash(record) => {
                Identified::Conflict(format!("fused in pass {} at {:.6}, {:.6}", f.pass, f.lat, f.lon))
            }
            _ => Identified::Unchanged,
        });
    }
    if let Some(held) = store.get(Tree::Staged, &id)? {
        let old = decode_record(&id, &held)?;
        return Ok(same_or(&held, format!("staged (its drive is open): {}", describe(&old))));
    }
    Ok(Identified::New)
}

/// A keyframe, for a person: where it is and what it holds.
pub fn describe(k: &StoredKeyframe) -> String {
    let objects = objloc_core::codec::decode_header(&k.objects).map_or(0, |(h, _)| h.count);
    let t = k.t_tile_from_keyframe.translation.vector;
    format!("at {:.6}, {:.6}, height {:.2} m, {objects} objects", k.lat, k.lon, t.z)
}
