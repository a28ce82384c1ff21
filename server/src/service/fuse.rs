//! Upload into a landmark map: the checked keyframes of one upload are one
//! pass of fusion (core/src/landmark). Keyframes fused before (by id) are
//! skipped, so a re-upload changes nothing; the landmarks of every tile the
//! pass can reach are read, merged in one working frame, and written back
//! with the fused ids in the upload's write section (one transaction; one
//! writer at a time, cluster-wide in a cluster).

use std::collections::{BTreeMap, BTreeSet};

use objloc_core::geo::TileKey;
use objloc_core::landmark::{decode_tile, encode_tile, fuse_pass, served_mask, FusionReport, Landmark, PosedFrame};

use super::Service;
use crate::error::ServiceError;
use crate::store::{LandmarkWrite, PutOutcome, StoreError, StoredKeyframe, FUSION_PASS_KEY};

impl Service {
    /// Fuses checked keyframe records (blocking: call on the blocking pool).
    /// Returns what was stored (fused keyframes) and the fusion's report.
    ///
    /// # Errors
    /// Store failure or a corrupt record; then nothing was written.
    pub(super) fn fuse_blocking(
        &self,
        records: Vec<(TileKey, StoredKeyframe)>,
    ) -> Result<(PutOutcome, FusionReport, Vec<TileKey>), ServiceError> {
        // (Inside the upload's write section: no other write, here or on
        // another node of a cluster, runs between the reads and the write.)
        let mut fresh: Vec<(TileKey, StoredKeyframe)> = Vec::new();
        let mut unchanged = 0;
        // (An id twice in one upload was refused before: upload.rs.)
        for r in records {
            if self.store.fused(r.1.id)? {
                unchanged += 1;
            } else {
                fresh.push(r);
            }
        }
        if fresh.is_empty() {
            return Ok((
                PutOutcome { stored: 0, unchanged, moved_from: Vec::new() },
                FusionReport::default(),
                Vec::new(),
            ));
        }
        // Ids are taken as drive order (a mapping car numbers its frames).
        fresh.sort_by_key(|r| r.1.id);
        let work = fresh[0].0.enu();
        let sets = fresh
            .iter()
            .map(|(tile, k)| {
                objloc_core::codec::decode(&k.objects).map_err(|e| corrupt(&format!("{tile}/{}", k.id), &e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let frames: Vec<PosedFrame> = fresh
            .iter()
            .zip(&sets)
            .map(|((tile, k), objects)| PosedFrame {
                t_map_from_frame: tile.enu().moved_pose(&k.t_tile_from_keyframe, &work),
                objects,
            })
            .collect();
        // Every tile an observation of the pass (or a landmark it may miss)
        // can lie in.
        let reach =
            self.settings.fusion.max_range_m.max(self.settings.fusion.view_range_m) + self.settings.fusion.max_radius_m;
        let mut tiles: BTreeSet<TileKey> = BTreeSet::new();
        for (_, k) in &fresh {
            tiles.extend(TileKey::within(k.lat, k.lon, reach));
        }
        let mut landmarks = Vec::new();
        for &t in &tiles {
            landmarks.extend(
                self.book(t)?.into_iter().map(|l| Landmark { position: t.enu().moved(&l.position, &work), ..l }),
            );
        }
        let pass = self
            .store
            .meta(FUSION_PASS_KEY)?
            .and_then(|v| v.try_into().ok())
            .map_or(0, u32::from_le_bytes)
            .saturating_add(1);
        let report = fuse_pass(&mut landmarks, &frames, pass, &self.settings.fusion);
        let mut by_tile: BTreeMap<TileKey, Vec<Landmark>> = tiles.iter().map(|&t| (t, Vec::new())).collect();
        for l in landmarks {
            let (lat, lon) = work.to_geodetic(l.position.x, l.position.y);
            let t = TileKey::of(lat, lon);
            let home = match by_tile.entry(t) {
                std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                // A landmark moved into a tile the pass did not read: keep
                // that tile's landmarks too.
                std::collections::btree_map::Entry::Vacant(e) => e.insert(self.book(t)?),
            };
            home.push(Landmark { position: work.moved(&l.position, &t.enu()), ..l });
        }
        let write = LandmarkWrite {
            tiles: by_tile
                .iter()
                .map(|(&t, ls)| {
                    let (served, book) = encode_tile(ls, &served_mask(ls, &self.settings.fusion));
                    (t, served, book)
                })
                .collect(),
            fused: fresh.iter().map(|r| (r.1.id, r.1.lat, r.1.lon)).collect(),
            pass,
        };
        self.store.put_landmarks(&write)?;
        let written: Vec<TileKey> = by_tile.keys().copied().collect();
        Ok((PutOutcome { stored: fresh.len() as u32, unchanged, moved_from: Vec::new() }, report, written))
    }

    /// A tile's bookkeeping landmarks (all of them, served or not).
    fn book(&self, tile: TileKey) -> Result<Vec<Landmark>, ServiceError> {
        match self.store.landmark_record(tile, true)? {
            None => Ok(Vec::new()),
            Some(bytes) => decode_tile(&bytes, true).map_err(|e| corrupt(&format!("{tile} (book)"), &e.to_string())),
        }
    }
}

fn corrupt(key: &str, detail: &str) -> ServiceError {
    ServiceError::Store(StoreError::Corrupt { key: key.into(), detail: detail.into() })
}
