//! Fusion into a landmark map: one pass of core/src/landmark over a drive's
//! keyframes (or an unnamed upload's), in drive order (by id). The
//! landmarks of every tile the pass can reach are read, merged in one
//! working frame, and written back with the fused identities, the drive's
//! record and the staged records' removal in the caller's write section
//! (one transaction; one writer at a time, cluster-wide in a cluster).

use std::collections::{BTreeMap, BTreeSet};

use objloc_core::geo::TileKey;
use objloc_core::landmark::{decode_tile, encode_tile, fuse_pass, served_mask, FusionReport, Landmark, PosedFrame};

use super::Service;
use crate::error::ServiceError;
use crate::store::{DriveRecord, Fresh, FusedKeyframe, LandmarkWrite, StoreError, FUSION_PASS_KEY};

impl Service {
    /// Fuses keyframes new to the map as one pass (blocking, inside a write
    /// section), with `drive`'s record after it (a named drive).
    ///
    /// # Errors
    /// Store failure or a corrupt record; then nothing was written.
    pub(super) fn fuse_blocking(
        &self,
        mut fresh: Vec<Fresh>,
        drive: Option<(String, DriveRecord)>,
    ) -> Result<FusionReport, ServiceError> {
        if fresh.is_empty() {
            return Ok(FusionReport::default());
        }
        // Ids are drive order (a mapping car numbers its frames): the pass
        // is the same however the drive's keyframes were batched.
        fresh.sort_by_key(|r| r.1.id);
        let batch: Vec<(u64, f64, f64)> = fresh.iter().map(|(_, k, _)| (k.id, k.lat, k.lon)).collect();
        let before = self.positions_before(&batch)?;
        let work = fresh[0].0.enu();
        let sets = fresh
            .iter()
            .map(|(tile, k, _)| {
                objloc_core::codec::decode(&k.objects).map_err(|e| corrupt(&format!("{tile}/{}", k.id), &e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let frames: Vec<PosedFrame> = fresh
            .iter()
            .zip(&sets)
            .map(|((tile, k, _), objects)| PosedFrame {
                t_map_from_frame: tile.enu().moved_pose(&k.t_tile_from_keyframe, &work),
                objects,
            })
            .collect();
        // Every tile an observation of the pass (or a landmark it may miss)
        // can lie in.
        let reach =
            self.settings.fusion.max_range_m.max(self.settings.fusion.view_range_m) + self.settings.fusion.max_radius_m;
        let mut tiles: BTreeSet<TileKey> = BTreeSet::new();
        for (_, k, _) in &fresh {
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
            fused: fresh
                .iter()
                .map(|(_, k, hash)| FusedKeyframe {
                    drive: k.drive.clone(),
                    id: k.id,
                    lat: k.lat,
                    lon: k.lon,
                    hash: *hash,
                })
                .collect(),
            pass,
            drive,
        };
        self.store.put_landmarks(&write)?;
        let written: Vec<TileKey> = by_tile.keys().copied().collect();
        self.served_changed(&before, &batch, &written)?;
        Ok(report)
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
