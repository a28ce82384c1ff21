//! The writes of each store operation, planned from what the store holds:
//! the sled store applies them, the cluster store publishes them.

use objloc_core::geo::TileKey;

use super::drives::{describe, identify, Identified};
use super::keys::{encode_record, fused_blocks, identity, record_key, tile_positions};
use super::{LandmarkWrite, PutOutcome, SledStore, StoreError, StoredKeyframe, Tree, Write};

/// How many conflicts an error names one by one.
const CONFLICTS_NAMED: usize = 5;

/// A refusal naming keyframes whose identity the map holds with other
/// content: `(uploaded, what the map holds)` each.
pub fn conflict(found: &[(&StoredKeyframe, String)]) -> StoreError {
    let mut text = format!(
        "{} keyframe{} of this upload reuse{} an identity (drive, id) the map holds with other content; nothing was \
         written:",
        found.len(),
        if found.len() == 1 { "" } else { "s" },
        if found.len() == 1 { "s" } else { "" },
    );
    for (k, held) in found.iter().take(CONFLICTS_NAMED) {
        text.push_str(&format!(" (drive {:?}, id {}) is {held}, the upload's {};", k.drive, k.id, describe(k)));
    }
    if found.len() > CONFLICTS_NAMED {
        text.push_str(&format!(" and {} more;", found.len() - CONFLICTS_NAMED));
    }
    text.push_str(" upload other content under a new drive name (or delete the old keyframes' tiles first)");
    StoreError::Conflict(text)
}

impl SledStore {
    /// The writes that store `keyframes` in a keyframe map, and what they
    /// change: a new identity is written, the same identity with the same
    /// content is unchanged.
    ///
    /// # Errors
    /// [`StoreError::Conflict`] when an identity is held with other content
    /// (then nothing is written); engine failure.
    pub fn plan_put(&self, keyframes: &[(TileKey, StoredKeyframe)]) -> Result<(Vec<Write>, PutOutcome), StoreError> {
        let mut out = PutOutcome::default();
        let mut writes = Vec::new();
        let mut conflicts = Vec::new();
        for (tile, k) in keyframes {
            let value = encode_record(k);
            match identify(self, k, &value)? {
                Identified::Unchanged => out.unchanged += 1,
                Identified::Conflict(held) => conflicts.push((k, held)),
                Identified::New => {
                    writes.push(Write::put(Tree::Keyframes, &record_key(*tile, &k.drive, k.id), &value));
                    writes.push(Write::put(Tree::Ids, &identity(&k.drive, k.id), &tile.to_bytes()));
                    out.stored += 1;
                }
            }
        }
        if !conflicts.is_empty() {
            return Err(conflict(&conflicts));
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
        let held = super::MapStore::scan(self, Tree::Keyframes, &key.to_bytes())?;
        for (k, _) in &held {
            writes.push(Write::remove(Tree::Keyframes, k));
            writes.push(Write::remove(Tree::Ids, &k[9..]));
            n += 1;
        }
        if let Some(v) = super::MapStore::get(self, Tree::Landmarks, &key.to_bytes())? {
            n += (v.len().saturating_sub(1) / objloc_core::landmark::SERVED_BYTES) as u32;
            writes.push(Write::remove(Tree::Landmarks, &key.to_bytes()));
        }
        if super::MapStore::get(self, Tree::Book, &key.to_bytes())?.is_some() {
            writes.push(Write::remove(Tree::Book, &key.to_bytes()));
        }
        // The tile's road is unmapped again: its fused positions go with it.
        for tree in [Tree::Positions, Tree::TilePositions] {
            for (k, _) in super::MapStore::scan(self, tree, &key.to_bytes())? {
                writes.push(Write::remove(tree, &k));
            }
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
        // What the pass fused, in a record per drive and id block and one
        // per tile (`keys::fused_blocks`, `keys::tile_positions`).
        for k in &write.fused {
            writes.push(Write::remove(Tree::Staged, &identity(&k.drive, k.id)));
        }
        for (key, value) in fused_blocks(write.pass, &write.fused) {
            writes.push(Write::put(Tree::FusedBlocks, &key, &value));
        }
        for (key, value) in tile_positions(write.pass, &write.fused) {
            writes.push(Write::put(Tree::TilePositions, &key, &value));
        }
        if let Some((name, record)) = &write.drive {
            writes.push(Write::put(Tree::Drives, name.as_bytes(), &record.encode()));
        }
        writes.push(Write::put(Tree::Meta, super::FUSION_PASS_KEY.as_bytes(), &write.pass.to_le_bytes()));
        writes
    }
}
