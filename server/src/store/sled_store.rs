//! The sled engine behind [`MapStore`]: one sled tree per store tree,
//! transactions flushed before they return, export and import, the
//! free-space reserve.

use std::path::Path;

use objloc_core::geo::TileKey;
use objloc_core::hash::fnv1a64;

use super::keys::{decode_keyed_record, hex};
use super::{
    LandmarkWrite, MapBytes, MapStore, PutOutcome, Record, Section, StoreError, StoredKeyframe, TileStats, Tree, Write,
    APPLIED_SEQUENCE_KEY, MAP_BYTES_KEY, SCHEMA_VERSION,
};

/// The sled-backed store.
pub struct SledStore {
    db: sled::Db,
    keyframes: sled::Tree,
    meta: sled::Tree,
    landmarks: sled::Tree,
    book: sled::Tree,
    fused: sled::Tree,
    ids: sled::Tree,
    staged: sled::Tree,
    drives: sled::Tree,
    positions: sled::Tree,
    fused_blocks: sled::Tree,
    tile_positions: sled::Tree,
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
        let staged = db.open_tree("staged")?;
        let drives = db.open_tree("drives")?;
        let positions = db.open_tree("positions")?;
        let fused_blocks = db.open_tree("fused_blocks")?;
        let tile_positions = db.open_tree("tile_positions")?;
        let store = SledStore {
            db,
            keyframes,
            meta,
            landmarks,
            book,
            fused,
            ids,
            staged,
            drives,
            positions,
            fused_blocks,
            tile_positions,
            section: Section::default(),
            dir: dir.to_path_buf(),
            // Off until the server sets it (tools writing a store offline
            // have no reserve to keep).
            min_free_bytes: std::sync::atomic::AtomicU64::new(0),
        };
        store.index_ids()?;
        store.index_positions()?;
        // A store from before the byte totals: counted once, here.
        if store.meta.get(MAP_BYTES_KEY)?.is_none() {
            store.count_map_bytes()?;
        }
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
                // Derived, like the id index: an import counts its own.
                if tag == Tree::Meta.tag() && k == MAP_BYTES_KEY.as_bytes() {
                    continue;
                }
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
        let mut batches: [sled::Batch; 10] = Default::default();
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
            let slot = match Tree::of_tag(tag) {
                Some(Tree::Keyframes) => {
                    decode_keyed_record(&k, &v)?;
                    1
                }
                Some(Tree::Ids) | None => return Err(bad("unknown tree tag")),
                // The id index (tag 5) is derived, not exported: the trees after it sit one slot lower.
                Some(t) if t.tag() > Tree::Ids.tag() => usize::from(t.tag()) - 1,
                Some(t) => usize::from(t.tag()),
            };
            batches[slot].insert(k, v);
            n += 1;
        }
        if n != count {
            return Err(bad("record count mismatch"));
        }
        for ((_, tree), batch) in self.trees().into_iter().zip(batches) {
            tree.apply_batch(batch)?;
        }
        self.index_ids()?;
        // The file's own totals (if any) were the exporter's: counted again.
        self.count_map_bytes()?;
        Ok(n)
    }

    /// Sets the byte totals from a scan of every tree (a store from before
    /// them, an import); every write keeps them after that ([`SledStore::apply`]).
    fn count_map_bytes(&self) -> Result<(), StoreError> {
        let bytes = self.scan_map_bytes()?;
        self.meta.insert(MAP_BYTES_KEY, &bytes.encode()[..])?;
        self.db.flush()?;
        Ok(())
    }

    /// The byte totals as a scan of every tree finds them.
    fn scan_map_bytes(&self) -> Result<MapBytes, StoreError> {
        let mut bytes = MapBytes::default();
        for tree in Tree::ALL {
            let Some(share) = MapBytes::share(tree) else { continue };
            for kv in self.tree(tree).iter() {
                let (k, v) = kv?;
                *share(&mut bytes) += (k.len() + v.len()) as u64;
            }
        }
        Ok(bytes)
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
            if k.len() > 9 {
                batch.insert(&k[9..], &k[..9]);
            }
        }
        self.ids.apply_batch(batch)?;
        self.ids.flush()?;
        Ok(())
    }

    /// Builds the fused positions by tile when they are missing (a landmark
    /// store from before them): once, at open.
    fn index_positions(&self) -> Result<(), StoreError> {
        if !self.positions.is_empty() || self.fused.is_empty() {
            return Ok(());
        }
        let mut batch = sled::Batch::default();
        for kv in self.fused.iter() {
            let (id, v) = kv?;
            if let Some(f) = super::FusedRecord::decode(&v) {
                let (key, value) = super::position_record(&id, f.lat, f.lon);
                batch.insert(key, value);
            }
        }
        self.positions.apply_batch(batch)?;
        self.positions.flush()?;
        Ok(())
    }

    /// The exported trees with their tags (the id index is derived, not exported).
    fn trees(&self) -> [(u8, &sled::Tree); 10] {
        [
            (Tree::Meta.tag(), &self.meta),
            (Tree::Keyframes.tag(), &self.keyframes),
            (Tree::Landmarks.tag(), &self.landmarks),
            (Tree::Book.tag(), &self.book),
            (Tree::Fused.tag(), &self.fused),
            (Tree::Staged.tag(), &self.staged),
            (Tree::Drives.tag(), &self.drives),
            (Tree::Positions.tag(), &self.positions),
            (Tree::FusedBlocks.tag(), &self.fused_blocks),
            (Tree::TilePositions.tag(), &self.tile_positions),
        ]
    }

    /// The sled tree of a store tree.
    fn tree(&self, tree: Tree) -> &sled::Tree {
        match tree {
            Tree::Meta => &self.meta,
            Tree::Keyframes => &self.keyframes,
            Tree::Landmarks => &self.landmarks,
            Tree::Book => &self.book,
            Tree::Fused => &self.fused,
            Tree::Ids => &self.ids,
            Tree::Staged => &self.staged,
            Tree::Drives => &self.drives,
            Tree::Positions => &self.positions,
            Tree::FusedBlocks => &self.fused_blocks,
            Tree::TilePositions => &self.tile_positions,
        }
    }

    /// Bytes on disk (sled's estimate).
    pub fn size_on_disk(&self) -> u64 {
        self.db.size_on_disk().unwrap_or(0)
    }
}

impl SledStore {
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
        (
            &self.meta,
            &self.keyframes,
            &self.landmarks,
            &self.book,
            &self.fused,
            &self.ids,
            &self.staged,
            &self.drives,
            &self.positions,
            &self.fused_blocks,
            &self.tile_positions,
        )
            .transaction(
                |(meta, keyframes, landmarks, book, fused, ids, staged, drives, positions, blocks, by_tile)| {
                    // The byte totals move with the records, in the same
                    // transaction (a retried one starts again from the stored totals).
                    let mut bytes = meta.get(MAP_BYTES_KEY)?.and_then(|v| MapBytes::decode(&v)).unwrap_or_default();
                    for w in writes {
                        let tree = match w.tree {
                            Tree::Meta => meta,
                            Tree::Keyframes => keyframes,
                            Tree::Landmarks => landmarks,
                            Tree::Book => book,
                            Tree::Fused => fused,
                            Tree::Ids => ids,
                            Tree::Staged => staged,
                            Tree::Drives => drives,
                            Tree::Positions => positions,
                            Tree::FusedBlocks => blocks,
                            Tree::TilePositions => by_tile,
                        };
                        let old = match &w.value {
                            Some(v) => tree.insert(w.key.as_slice(), v.as_slice())?,
                            None => tree.remove(w.key.as_slice())?,
                        };
                        if let Some(share) = MapBytes::share(w.tree) {
                            let record = |v: usize| (w.key.len() + v) as u64;
                            let total = share(&mut bytes);
                            *total = total.saturating_sub(old.map_or(0, |v| record(v.len())))
                                + w.value.as_ref().map_or(0, |v| record(v.len()));
                        }
                    }
                    meta.insert(MAP_BYTES_KEY, &bytes.encode()[..])?;
                    if let Some(seq) = applied {
                        meta.insert(APPLIED_SEQUENCE_KEY, &seq.to_le_bytes()[..])?;
                    }
                    Ok(())
                },
            )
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
                decode_keyed_record(&k, &v)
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

    fn get(&self, tree: Tree, key: &[u8]) -> Result<Option<Vec<u8>>, StoreError> {
        Ok(self.tree(tree).get(key)?.map(|v| v.to_vec()))
    }

    fn scan(&self, tree: Tree, prefix: &[u8]) -> Result<Vec<Record>, StoreError> {
        self.tree(tree)
            .scan_prefix(prefix)
            .map(|kv| {
                let (k, v) = kv?;
                Ok((k.to_vec(), v.to_vec()))
            })
            .collect()
    }

    fn put_records(&self, writes: Vec<Write>) -> Result<(), StoreError> {
        self.write(|| Ok((writes, ())))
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
        for kv in self.tile_positions.iter() {
            let (k, v) = kv?;
            out.extend(super::keys::decode_positions(&k, &v)?);
        }
        Ok(out)
    }

    fn map_bytes(&self) -> Result<MapBytes, StoreError> {
        let v = self.meta.get(MAP_BYTES_KEY)?.unwrap_or_default();
        MapBytes::decode(&v).ok_or_else(|| StoreError::Corrupt {
            key: MAP_BYTES_KEY.into(),
            detail: format!("{} bytes, not the 24 of the byte totals", v.len()),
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
    use objloc_core::Pose;

    fn kf(id: u64) -> StoredKeyframe {
        StoredKeyframe {
            drive: String::new(),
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
            let put = |n: u32, u: u32| PutOutcome { stored: n, unchanged: u };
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
    fn an_identity_names_one_keyframe_other_content_is_a_conflict_and_writes_nothing() {
        // Issue 24: a reused id was "unchanged" (a landmark map) or moved
        // (a keyframe map); an identity is (drive, id), other content a conflict.
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (TileKey::of(49.0, 8.4), TileKey::of(49.01, 8.42));
        assert_ne!(a, b);
        let s = SledStore::open(dir.path()).unwrap();
        s.put(&[(a, kf(7)), (a, kf(8))]).unwrap();
        let elsewhere = StoredKeyframe { lat: 49.01, lon: 8.42, ..kf(7) };
        let e = s.put(&[(a, kf(9)), (b, elsewhere.clone())]).unwrap_err().to_string();
        assert!(e.contains("(drive \"\", id 7)") && e.contains("at 49.010000, 8.420000"), "{e}");
        assert!(s.tile(b).unwrap().is_empty() && s.tile(a).unwrap().len() == 2, "nothing written");
        // The same id in another drive is another keyframe.
        let other = StoredKeyframe { drive: "second".into(), ..elsewhere };
        assert_eq!(s.put(&[(b, other.clone())]).unwrap().stored, 1);
        assert_eq!(s.put(&[(b, other)]).unwrap().unchanged, 1);
        // The index survives a reopen, and a store without it is indexed at open.
        drop(s);
        let s = SledStore::open(dir.path()).unwrap();
        s.ids.clear().unwrap();
        drop(s);
        let s = SledStore::open(dir.path()).unwrap();
        assert!(s.put(&[(b, StoredKeyframe { lat: 49.01, lon: 8.42, ..kf(8) })]).is_err());
        assert_eq!(s.tile(b).unwrap()[0].drive, "second");
    }

    #[test]
    fn fused_keyframes_are_known_by_their_blocks_and_a_store_from_before_them_still_reads() {
        use crate::store::{drives, keys, FusedKeyframe, FusedRecord, Identified};
        let dir = tempfile::tempdir().unwrap();
        let s = SledStore::open(dir.path()).unwrap();
        let named = |id: u64| StoredKeyframe { drive: "d".into(), ..kf(id) };
        let hash = |k: &StoredKeyframe| keys::content_hash(&keys::encode_record(k));
        let fused: Vec<FusedKeyframe> = [1, 2, 300]
            .iter()
            .map(|&id| {
                let k = named(id);
                FusedKeyframe { drive: k.drive.clone(), id, lat: k.lat, lon: k.lon, hash: hash(&k) }
            })
            .collect();
        s.put_landmarks(&LandmarkWrite { fused, pass: 3, ..LandmarkWrite::default() }).unwrap();
        assert_eq!(s.fused_blocks.len(), 2, "ids 1 and 2 share a block, 300 has its own");
        assert_eq!(s.tile_positions.len(), 1, "one tile");
        let identify = |k: &StoredKeyframe| drives::identify(&s, k, &keys::encode_record(k)).unwrap();
        for id in [1, 2, 300] {
            assert_eq!(identify(&named(id)), Identified::Unchanged);
        }
        let moved = StoredKeyframe { lat: 49.01, ..named(2) };
        assert!(matches!(identify(&moved), Identified::Conflict(m) if m == "fused in pass 3"));
        assert_eq!(identify(&named(3)), Identified::New);
        assert_eq!(identify(&kf(1)), Identified::New, "the unnamed drive's id 1 is another keyframe");
        // A store from before fused blocks: a record per keyframe in `fused` and `positions`.
        let old = named(4);
        let id = keys::identity(&old.drive, old.id);
        let record = FusedRecord { pass: 1, lat: 49.0, lon: 8.4, hash: Some(hash(&old)) };
        let (pkey, pvalue) = super::super::position_record(&id, 49.0, 8.4);
        s.put_records(vec![
            Write::put(Tree::Fused, &id, &record.encode()),
            Write::put(Tree::Positions, &pkey, &pvalue),
        ])
        .unwrap();
        assert_eq!(identify(&old), Identified::Unchanged);
        assert!(matches!(identify(&StoredKeyframe { lat: 49.01, ..old }), Identified::Conflict(_)));
        let tiles = std::iter::once(TileKey::of(49.0, 8.4)).collect();
        let near = super::super::positions_near(&s, &tiles).unwrap();
        assert_eq!(near.len(), 4, "three of the pass, one of the store before");
        assert!(near.iter().all(|p| (p.0 - 49.0).abs() < 1e-9 && (p.1 - 8.4).abs() < 1e-9), "{near:?}");
        assert_eq!(s.mapped_positions().unwrap().len(), 4);
        // The tile's delete takes both kinds of positions with it.
        s.delete_tile(TileKey::of(49.0, 8.4)).unwrap();
        assert!(super::super::positions_near(&s, &tiles).unwrap().is_empty());
    }

    #[test]
    fn the_byte_totals_are_kept_by_every_write_and_equal_a_scan() {
        use crate::store::FusedKeyframe;
        let dir = tempfile::tempdir().unwrap();
        let s = SledStore::open(dir.path()).unwrap();
        assert_eq!(s.map_bytes().unwrap(), MapBytes::default());
        let (a, b) = (TileKey::of(49.0, 8.4), TileKey::of(49.01, 8.42));
        s.put(&[(a, kf(1)), (a, kf(2))]).unwrap();
        s.put(&[(a, kf(1))]).unwrap(); // unchanged: nothing moves
        let fused = vec![FusedKeyframe { drive: "d".into(), id: 5, lat: 49.01, lon: 8.42, hash: 9 }];
        s.put_landmarks(&LandmarkWrite { fused, pass: 1, ..LandmarkWrite::default() }).unwrap();
        // A record rewritten with other bytes, one written twice in one write, one removed.
        s.put_records(vec![
            Write::put(Tree::Landmarks, &b.to_bytes(), &[1; 40]),
            Write::put(Tree::Landmarks, &b.to_bytes(), &[2; 27]),
            Write::put(Tree::Drives, b"\x01d", &[0; 12]),
        ])
        .unwrap();
        s.put_records(vec![Write::remove(Tree::Drives, b"\x01d"), Write::remove(Tree::Drives, b"not there")]).unwrap();
        let now = s.map_bytes().unwrap();
        assert_eq!(now, s.scan_map_bytes().unwrap());
        assert!(
            now.keyframes > 0 && now.landmarks == (b.to_bytes().len() + 27) as u64 && now.bookkeeping > 0,
            "{now:?}"
        );
        s.delete_tile(a).unwrap();
        assert_eq!(s.map_bytes().unwrap(), s.scan_map_bytes().unwrap());
        assert_eq!(s.map_bytes().unwrap().keyframes, 0);
        // An export carries the records, not the totals; the import counts its own.
        let file = dir.path().join("map.olmap");
        s.export(&file).unwrap();
        let other = tempfile::tempdir().unwrap();
        let t = SledStore::open(other.path()).unwrap();
        t.import(&file).unwrap();
        assert_eq!(t.map_bytes().unwrap(), s.map_bytes().unwrap());
        // A store from before the totals is counted at open.
        let kept = s.map_bytes().unwrap();
        s.meta.remove(MAP_BYTES_KEY).unwrap();
        assert!(s.map_bytes().is_err(), "missing totals are an error, not zero");
        drop(s);
        let s = SledStore::open(dir.path()).unwrap();
        assert_eq!(s.map_bytes().unwrap(), kept);
    }
}
