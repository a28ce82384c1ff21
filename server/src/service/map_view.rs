//! What the operator console reads: a tile's content as glyphs in its own
//! metric frame, when each tile last changed, the mapped trajectory, and
//! the last localisations. Read-only (the token rules of any read).

use objloc_core::geo::TileKey;
use serde::Serialize;
use utoipa::ToSchema;

use super::auth::Caller;
use super::recent::RecentPage;
use super::Service;
use crate::error::ServiceError;
use crate::settings::MapKind;
use crate::store::StoreError;

/// Most trajectory points handed out (a long map is thinned evenly).
pub const MAX_TRAJECTORY_POINTS: usize = 20_000;

/// One drawn thing of a tile: a landmark, or an object of a keyframe.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Glyph {
    /// SemanticKITTI class id.
    pub class: u16,
    /// Class name.
    pub name: &'static str,
    /// East of the tile's centre, metres.
    pub x: f64,
    /// North of the tile's centre, metres.
    pub y: f64,
}

/// When a tile last changed.
#[derive(Debug, Clone, Copy, Serialize, ToSchema)]
pub struct TileUpdate {
    /// Unix ms.
    pub unix_ms: u64,
    /// The map version that write made.
    pub map_version: u64,
}

/// A tile as the console draws it.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct TileView {
    /// `z-x-y`.
    pub key: String,
    /// Landmarks (a landmark map) or keyframe objects, tile frame.
    pub glyphs: Vec<Glyph>,
    /// The keyframes' positions, tile frame (a keyframe map).
    pub keyframes: Vec<[f64; 2]>,
    /// Its last write, when the server recorded one.
    pub updated: Option<TileUpdate>,
}

fn update_key(tile: TileKey) -> String {
    format!("tile-updated/{tile}")
}

impl Service {
    /// Records that a write changed `tiles` (with the version it made).
    pub(super) fn mark_updated(&self, tiles: &[TileKey], map_version: u64) -> Result<(), ServiceError> {
        let mut value = super::unix_ms().to_le_bytes().to_vec();
        value.extend_from_slice(&map_version.to_le_bytes());
        let mut seen = std::collections::HashSet::new();
        for t in tiles.iter().filter(|t| seen.insert(**t)) {
            self.store.set_meta(&update_key(*t), &value)?;
        }
        Ok(())
    }

    /// Forgets a deleted tile's last write.
    pub(super) fn clear_updated(&self, tile: TileKey) -> Result<(), ServiceError> {
        Ok(self.store.set_meta(&update_key(tile), &[])?)
    }

    /// A tile's last recorded write.
    fn tile_update(&self, tile: TileKey) -> Result<Option<TileUpdate>, ServiceError> {
        let Some(v) = self.store.meta(&update_key(tile))? else { return Ok(None) };
        let word = |at: usize| v.get(at..at + 8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
        Ok(match (word(0), word(8)) {
            (Some(unix_ms), Some(map_version)) => Some(TileUpdate { unix_ms, map_version }),
            _ => None, // a deleted tile's record is emptied
        })
    }

    /// A tile's content as glyphs in its frame; `key` in text form.
    ///
    /// # Errors
    /// Auth, a malformed key, an unknown tile, a corrupt record, store failure.
    pub fn tile_view(&self, caller: &Caller, key: &str) -> Result<TileView, ServiceError> {
        self.auth.read(caller)?;
        let tile = TileKey::parse(key).map_err(ServiceError::InvalidArgument)?;
        let mut view = TileView { key: tile.to_string(), glyphs: Vec::new(), keyframes: Vec::new(), updated: None };
        match self.map_kind {
            MapKind::Landmarks => {
                for l in self.served_landmarks(tile)?.iter() {
                    let (class, name) = (l.class.id(), l.class.name());
                    view.glyphs.push(Glyph { class, name, x: l.position.x, y: l.position.y });
                }
            }
            MapKind::Keyframes => {
                for k in self.store.tile(tile)? {
                    let set = objloc_core::codec::decode(&k.objects).map_err(|e| {
                        ServiceError::Store(StoreError::Corrupt {
                            key: format!("{tile}/{}", k.id),
                            detail: e.to_string(),
                        })
                    })?;
                    let t = k.t_tile_from_keyframe;
                    view.keyframes.push([t.translation.x, t.translation.y]);
                    for o in &set.objects {
                        let p = t * o.point();
                        view.glyphs.push(Glyph { class: o.class.id(), name: o.class.name(), x: p.x, y: p.y });
                    }
                }
            }
        }
        if view.glyphs.is_empty() && view.keyframes.is_empty() {
            return Err(ServiceError::NotFound(format!("tile {tile}")));
        }
        view.updated = self.tile_update(tile)?;
        Ok(view)
    }

    /// The mapped trajectory: every keyframe's (or fused frame's) WGS84
    /// position, thinned evenly to at most [`MAX_TRAJECTORY_POINTS`].
    ///
    /// Where the mapping vehicles drove: an operator's or a viewer's token.
    ///
    /// # Errors
    /// Auth or store failure.
    pub fn trajectory(&self, caller: &Caller) -> Result<Vec<[f64; 2]>, ServiceError> {
        let client = self.auth.view(caller)?;
        self.rate.check(&client.0)?;
        let thinned = self.reads.trajectory.get(self.read_state(), || {
            let all = self.store.mapped_positions()?;
            let step = all.len().div_ceil(MAX_TRAJECTORY_POINTS).max(1);
            Ok(all.iter().step_by(step).map(|&(lat, lon)| [lat, lon]).collect())
        })?;
        Ok((*thinned).clone())
    }

    /// The last localisations numbered after `after`: where vehicles were,
    /// so an operator's or a viewer's token, always.
    ///
    /// # Errors
    /// Auth.
    pub fn recent(&self, caller: &Caller, after: u64) -> Result<RecentPage, ServiceError> {
        let client = self.auth.view(caller)?;
        self.rate.check(&client.0)?;
        Ok(self.recent.after(after))
    }
}
