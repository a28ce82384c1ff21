//! The byte layouts of the store's keys and records (module doc of
//! `store/mod.rs` for the trees they live in). One place for each: the sled
//! store, the cluster store and the drive bookkeeping all read them here.

use nalgebra::{Quaternion, Translation3, UnitQuaternion};
use objloc_core::geo::TileKey;
use objloc_core::hash::fnv1a64;
use objloc_core::Pose;

use super::{FusedKeyframe, StoreError, StoredKeyframe, SCHEMA_VERSION};

const RECORD_HEADER: usize = 1 + 8 * 9;

/// Longest drive name, bytes.
pub const MAX_DRIVE_NAME: usize = 64;

/// The key of a keyframe's identity, (drive, id): the id alone (8 B BE) for
/// the unnamed drive — the layout of stores from before drives, read as
/// they are — else `name length u8 · name · id BE` (≥ 10 B, so the two
/// never collide).
pub fn identity(drive: &str, id: u64) -> Vec<u8> {
    let mut k = Vec::with_capacity(1 + drive.len() + 8);
    if !drive.is_empty() {
        k.push(drive.len() as u8);
        k.extend_from_slice(drive.as_bytes());
    }
    k.extend_from_slice(&id.to_be_bytes());
    k
}

/// The (drive, id) of an [`identity`] key.
pub fn parse_identity(key: &[u8]) -> Option<(String, u64)> {
    let id = u64::from_be_bytes(key.get(key.len().checked_sub(8)?..)?.try_into().ok()?);
    if key.len() == 8 {
        return Some((String::new(), id));
    }
    let (&n, rest) = key.split_first()?;
    let name = rest.get(..usize::from(n)).filter(|_| rest.len() == usize::from(n) + 8)?;
    Some((String::from_utf8(name.to_vec()).ok()?, id))
}

/// The key prefix of every identity of `drive` (a named one).
pub fn drive_prefix(drive: &str) -> Vec<u8> {
    let mut k = vec![drive.len() as u8];
    k.extend_from_slice(drive.as_bytes());
    k
}

/// A keyframe record's key: `tile (9 B) · identity`.
pub fn record_key(tile: TileKey, drive: &str, id: u64) -> Vec<u8> {
    let mut k = tile.to_bytes().to_vec();
    k.extend_from_slice(&identity(drive, id));
    k
}

/// The record bytes of a keyframe: `version u8 · lat f64 · lon f64 · pose
/// 7×f64 (t_tile_from_keyframe: tx ty tz qw qx qy qz) · encoded object set`
/// (the drive and id are the key's).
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

/// What a keyframe's content is known by once only its fused record is
/// left: a hash of its record bytes.
pub fn content_hash(record: &[u8]) -> u64 {
    fnv1a64(record)
}

/// A keyframe from its record (`identity`: the key's identity part).
///
/// # Errors
/// A record too short or of another schema, or a bad identity.
pub fn decode_record(identity: &[u8], v: &[u8]) -> Result<StoredKeyframe, StoreError> {
    let corrupt = |detail: &str| StoreError::Corrupt { key: hex(identity), detail: detail.into() };
    let (drive, id) = parse_identity(identity).ok_or_else(|| corrupt("not a (drive, id) key"))?;
    if v.len() < RECORD_HEADER || v[0] != SCHEMA_VERSION {
        return Err(corrupt("short record or unknown schema version"));
    }
    let f = |i: usize| f64::from_le_bytes(v[1 + 8 * i..9 + 8 * i].try_into().expect("8 bytes"));
    let q = UnitQuaternion::from_quaternion(Quaternion::new(f(5), f(6), f(7), f(8)));
    Ok(StoredKeyframe {
        drive,
        id,
        lat: f(0),
        lon: f(1),
        t_tile_from_keyframe: Pose::from_parts(Translation3::new(f(2), f(3), f(4)), q),
        objects: v[RECORD_HEADER..].to_vec(),
    })
}

/// A keyframe record by its full key (`tile · identity`).
///
/// # Errors
/// As [`decode_record`]; a key shorter than a tile.
pub fn decode_keyed_record(key: &[u8], v: &[u8]) -> Result<StoredKeyframe, StoreError> {
    let identity =
        key.get(9..).ok_or_else(|| StoreError::Corrupt { key: hex(key), detail: "key shorter than a tile".into() })?;
    decode_record(identity, v)
}

/// A fused keyframe's record (tree `fused`, key its identity).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedRecord {
    /// The fusion pass that fused it.
    pub pass: u32,
    /// Where it was.
    pub lat: f64,
    /// Where it was.
    pub lon: f64,
    /// [`content_hash`] of its record; `None` in stores from before drives.
    pub hash: Option<u64>,
}

impl FusedRecord {
    /// `pass u32 · lat f64 · lon f64 · hash u64`, little-endian (20 B
    /// without the hash in older stores).
    pub fn encode(&self) -> Vec<u8> {
        let mut v = self.pass.to_le_bytes().to_vec();
        v.extend_from_slice(&self.lat.to_le_bytes());
        v.extend_from_slice(&self.lon.to_le_bytes());
        if let Some(h) = self.hash {
            v.extend_from_slice(&h.to_le_bytes());
        }
        v
    }

    /// The record, or `None` when it does not parse.
    pub fn decode(v: &[u8]) -> Option<FusedRecord> {
        let f = |at: usize| v.get(at..at + 8).map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")));
        Some(FusedRecord {
            pass: u32::from_le_bytes(v.get(..4)?.try_into().ok()?),
            lat: f(4)?,
            lon: f(12)?,
            hash: match v.len() {
                20 => None,
                28 => Some(u64::from_le_bytes(v[20..28].try_into().ok()?)),
                _ => return None,
            },
        })
    }
}

/// Ids a fused block covers: a block record holds the keyframes of one
/// drive whose ids differ only in their low byte, fused in one pass (a
/// record per keyframe cost ~110 B each in sled, 3× its bytes).
const BLOCK_IDS: u64 = 256;
/// Bytes of a fused block's entry: `id low byte u8 · content hash u64 LE`.
const BLOCK_ENTRY: usize = 9;

/// The key prefix of the fused blocks of `drive` holding `id` (tree
/// `fused_blocks`): `name length u8 · name · id / 256 (u64 BE)`, the
/// unnamed drive with length 0 — prefix-free, so a scan of it finds that
/// block's records only.
pub fn fused_block_prefix(drive: &str, id: u64) -> Vec<u8> {
    let mut k = Vec::with_capacity(1 + drive.len() + 12);
    k.push(drive.len() as u8);
    k.extend_from_slice(drive.as_bytes());
    k.extend_from_slice(&(id / BLOCK_IDS).to_be_bytes());
    k
}

/// The fused blocks one pass writes: key [`fused_block_prefix`] · pass
/// (u32 BE), value the block's entries ascending by id — each keyframe's
/// content hash ([`content_hash`]). A pass writes each of its blocks once:
/// no record is ever read back to be rewritten.
pub fn fused_blocks(pass: u32, fused: &[FusedKeyframe]) -> Vec<(Vec<u8>, Vec<u8>)> {
    let mut blocks: std::collections::BTreeMap<Vec<u8>, Vec<(u8, u64)>> = std::collections::BTreeMap::new();
    for k in fused {
        let mut key = fused_block_prefix(&k.drive, k.id);
        key.extend_from_slice(&pass.to_be_bytes());
        blocks.entry(key).or_default().push(((k.id % BLOCK_IDS) as u8, k.hash));
    }
    blocks
        .into_iter()
        .map(|(key, mut entries)| {
            entries.sort_unstable();
            entries.dedup_by_key(|e| e.0);
            let mut v = Vec::with_capacity(entries.len() * BLOCK_ENTRY);
            for (low, hash) in entries {
                v.push(low);
                v.extend_from_slice(&hash.to_le_bytes());
            }
            (key, v)
        })
        .collect()
}

/// The content hash a fused block record holds for `id` (`None`: not in
/// it), or an error for a record that does not parse.
pub fn hash_in_block(v: &[u8], id: u64) -> Result<Option<u64>, ()> {
    if !v.len().is_multiple_of(BLOCK_ENTRY) {
        return Err(());
    }
    let low = (id % BLOCK_IDS) as u8;
    Ok(v.chunks_exact(BLOCK_ENTRY)
        .find(|e| e[0] == low)
        .map(|e| u64::from_le_bytes(e[1..].try_into().expect("8 bytes"))))
}

/// The pass of a fused block's key (its last 4 bytes).
pub fn pass_of_block_key(key: &[u8]) -> Option<u32> {
    Some(u32::from_be_bytes(key.get(key.len().checked_sub(4)?..)?.try_into().ok()?))
}

/// The positions one pass fused in one tile (tree `tile_positions`): key
/// `tile (9 B) · pass u32 BE`, value `(east f32 · north f32)*` LE in the
/// tile's frame (`TileKey::enu`; a few µm at a tile's few hundred metres) —
/// what the mapped length is measured against (its same-road test is at
/// metres), read by tile; written once per pass.
pub fn tile_positions(pass: u32, fused: &[FusedKeyframe]) -> Vec<(Vec<u8>, Vec<u8>)> {
    let mut by_tile: std::collections::BTreeMap<TileKey, Vec<u8>> = std::collections::BTreeMap::new();
    for &FusedKeyframe { lat, lon, .. } in fused {
        let tile = TileKey::of(lat, lon);
        let (east, north) = tile.enu().to_enu(lat, lon);
        let v = by_tile.entry(tile).or_default();
        v.extend_from_slice(&(east as f32).to_le_bytes());
        v.extend_from_slice(&(north as f32).to_le_bytes());
    }
    by_tile
        .into_iter()
        .map(|(tile, v)| {
            let mut key = tile.to_bytes().to_vec();
            key.extend_from_slice(&pass.to_be_bytes());
            (key, v)
        })
        .collect()
}

/// The (lat, lon) pairs of a [`tile_positions`] record.
///
/// # Errors
/// [`StoreError::Corrupt`]: a key without its tile, or a value not of whole pairs.
pub fn decode_positions(key: &[u8], v: &[u8]) -> Result<Vec<(f64, f64)>, StoreError> {
    let tile = key.get(..9).and_then(TileKey::from_bytes).filter(|_| v.len().is_multiple_of(8)).ok_or_else(|| {
        StoreError::Corrupt {
            key: hex(key),
            detail: "tile positions: no tile, or not whole (east, north) pairs".into(),
        }
    })?;
    let f = |b: &[u8]| f64::from(f32::from_le_bytes(b.try_into().expect("4 bytes")));
    Ok(v.chunks_exact(8).map(|c| tile.enu().to_geodetic(f(&c[..4]), f(&c[4..]))).collect())
}

/// Hex of bytes (error messages).
pub fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identities_of_the_unnamed_and_named_drives_never_collide() {
        assert_eq!(identity("", 7), 7u64.to_be_bytes().to_vec());
        for (drive, id) in [("", 0), ("", u64::MAX), ("a", 7), ("kitti00-628-1424-1f2e", 1 << 40)] {
            assert_eq!(parse_identity(&identity(drive, id)), Some((drive.to_string(), id)));
        }
        assert!(identity("a", 7).starts_with(&drive_prefix("a")));
        assert!(!identity("ab", 7).starts_with(&drive_prefix("a")), "a prefix names one drive, not its extensions");
        assert_eq!(parse_identity(&[3, b'a', 0, 0, 0, 0, 0, 0, 0, 0]), None, "length byte disagrees");
        let r = FusedRecord { pass: 3, lat: 49.0, lon: 8.4, hash: Some(9) };
        assert_eq!(FusedRecord::decode(&r.encode()), Some(r));
        let legacy = FusedRecord { hash: None, ..r };
        assert_eq!(FusedRecord::decode(&legacy.encode()), Some(legacy));
    }

    #[test]
    fn a_pass_writes_one_block_per_drive_and_id_block_and_each_keyframe_is_found_in_its_own() {
        let fused: Vec<FusedKeyframe> = [("a", 7, 70), ("a", 300, 3000), ("a", 5, 50), ("", 7, 700), ("ab", 7, 7000)]
            .into_iter()
            .map(|(drive, id, hash)| FusedKeyframe { drive: drive.into(), id, lat: 49.0, lon: 8.4, hash })
            .collect();
        let blocks = fused_blocks(9, &fused);
        assert_eq!(blocks.len(), 4, "a's ids 5 and 7 share a block; 300 has its own; '' and 'ab' theirs");
        for FusedKeyframe { drive, id, hash, .. } in &fused {
            let prefix = fused_block_prefix(drive, *id);
            let mine: Vec<_> = blocks.iter().filter(|(k, _)| k.starts_with(&prefix)).collect();
            assert_eq!(mine.len(), 1, "{drive} {id}: prefixes are prefix-free");
            assert_eq!(pass_of_block_key(&mine[0].0), Some(9));
            assert_eq!(hash_in_block(&mine[0].1, *id), Ok(Some(*hash)));
            assert_eq!(hash_in_block(&mine[0].1, id + 1), Ok(None));
        }
        assert_eq!(hash_in_block(&[1, 2, 3], 1), Err(()), "a record that is not whole entries");
        // Unnamed ids up to 2^64 − 1 never take a named drive's prefix.
        assert!(!fused_block_prefix("", u64::MAX).starts_with(&fused_block_prefix("a", 0)[..2]));
    }

    #[test]
    fn a_pass_writes_its_positions_once_per_tile() {
        let far = (49.1, 8.5);
        let positions = [(49.011, 8.4237), (49.011_001, 8.423_701), far];
        let fused: Vec<FusedKeyframe> =
            positions.iter().map(|&(lat, lon)| FusedKeyframe { drive: "d".into(), id: 1, lat, lon, hash: 0 }).collect();
        let records = tile_positions(4, &fused);
        assert_eq!(records.len(), 2);
        let mut back: Vec<(f64, f64)> = records.iter().flat_map(|(k, v)| decode_positions(k, v).unwrap()).collect();
        back.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (got, want) in back.iter().zip(&positions) {
            let (e, n) = objloc_core::geo::Enu { lat0: want.0, lon0: want.1 }.to_enu(got.0, got.1);
            assert!(e.hypot(n) < 1e-4, "{got:?} is {} m from {want:?}", e.hypot(n));
        }
        for (key, _) in &records {
            assert_eq!(key.len(), 13);
            assert_eq!(&key[9..], &4u32.to_be_bytes());
        }
        assert!(decode_positions(&records[0].0, &[0; 15]).is_err());
        assert!(decode_positions(&[1, 2], &[0; 16]).is_err(), "a key without its tile");
    }
}
