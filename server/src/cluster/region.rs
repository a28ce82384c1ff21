//! A regional node's part of the map: a set of slippy-map cells.
//!
//! A city's map outgrows what one node should copy. A regional node
//! (`--region 12/2138/1404,14/8556/5619`) follows only the records of the
//! tiles inside its cells — JetStream filters them by subject, the cells
//! being tokens of the bucket keys (`keys.rs`) — plus the map's `meta`
//! records. It answers localisations whose whole search area lies inside
//! the region and refuses the others (`outside_region`): a search area cut
//! at the region's edge would be matched against part of the map, which is
//! how wrong answers are made. It takes no writes: fusion and conflict
//! checks read records of the whole map (drives, ids, other tiles) that a
//! regional node does not hold, so uploads go to a node that follows all of
//! it (`regional_read_only`).
//!
//! Cells are accepted at any zoom from 0 to 17 and kept at the key's levels
//! ([`LEVELS`]): a cell between two levels is split into its children at the
//! next finer one (a zoom-13 cell is four zoom-14 cells).

use std::fmt;

use objloc_core::geo::{TileKey, TILE_ZOOM};

use super::keys;
use crate::store::Tree;

/// The zoom levels that are tokens of a tile record's bucket key, coarse to
/// fine: a district (zoom 12, ≈ 9.8 km × cos(lat)), a quarter (14, ≈ 2.4 km)
/// and the tile itself (17, ≈ 300 m).
pub const LEVELS: [u8; 3] = [12, 14, TILE_ZOOM];

/// Most cells a region may expand to (each is one JetStream subject filter
/// of the node's consumer).
pub const MAX_CELLS: usize = 4096;

/// A cell at one of [`LEVELS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Cell {
    /// Zoom level (one of [`LEVELS`]).
    pub zoom: u8,
    /// Column.
    pub x: u32,
    /// Row (from the north).
    pub y: u32,
}

impl Cell {
    /// Whether the tile lies inside the cell.
    pub fn contains(self, tile: TileKey) -> bool {
        let shift = tile.zoom.saturating_sub(self.zoom);
        tile.zoom >= self.zoom && tile.x >> shift == self.x && tile.y >> shift == self.y
    }

    fn covers(self, other: Cell) -> bool {
        let shift = other.zoom.saturating_sub(self.zoom);
        other.zoom >= self.zoom && other.x >> shift == self.x && other.y >> shift == self.y
    }
}

impl fmt::Display for Cell {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}/{}", self.zoom, self.x, self.y)
    }
}

/// The cells a regional node follows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Region {
    cells: Vec<Cell>,
}

impl Region {
    /// Parses cells written `z/x/y` (or `z-x-y`), one per item.
    ///
    /// # Errors
    /// None given, a malformed cell, one beyond its zoom's grid, or more than
    /// [`MAX_CELLS`] once split.
    pub fn parse<S: AsRef<str>>(items: &[S]) -> Result<Region, String> {
        let mut cells = Vec::new();
        for item in items {
            let text = item.as_ref().trim();
            let parts: Vec<&str> = text.split(['/', '-']).collect();
            let bad = || format!("region cell {text:?}: expected z/x/y with zoom 0–{TILE_ZOOM} (a slippy-map tile)");
            let [z, x, y] = parts[..] else { return Err(bad()) };
            let (Ok(zoom), Ok(x), Ok(y)) = (z.parse::<u8>(), x.parse::<u32>(), y.parse::<u32>()) else {
                return Err(bad());
            };
            if zoom > TILE_ZOOM {
                return Err(bad());
            }
            let side = 1u64 << zoom;
            if u64::from(x) >= side || u64::from(y) >= side {
                return Err(format!("region cell {text:?}: x and y must be below {side} at zoom {zoom}"));
            }
            let level = LEVELS.into_iter().find(|&l| l >= zoom).expect("the last level is the tiles'");
            let split = 1u32 << (level - zoom);
            if cells.len() + (split as usize).pow(2) > MAX_CELLS {
                return Err(format!(
                    "the region splits into more than {MAX_CELLS} cells at zoom levels {LEVELS:?}: give coarser cells"
                ));
            }
            for dx in 0..split {
                for dy in 0..split {
                    cells.push(Cell { zoom: level, x: x * split + dx, y: y * split + dy });
                }
            }
        }
        if cells.is_empty() {
            return Err("a region needs at least one cell (z/x/y)".into());
        }
        // Nested or repeated cells would be overlapping subject filters,
        // which JetStream refuses: keep the outermost.
        cells.sort();
        cells.dedup();
        let all = cells.clone();
        cells.retain(|c| !all.iter().any(|o| o != c && o.covers(*c)));
        Ok(Region { cells })
    }

    /// The cells, outermost only.
    pub fn cells(&self) -> &[Cell] {
        &self.cells
    }

    /// Whether the tile lies inside the region.
    pub fn contains(&self, tile: TileKey) -> bool {
        self.cells.iter().any(|c| c.contains(tile))
    }

    /// Whether a regional node keeps a record: a tiled tree's inside the
    /// region, and the map's `meta`.
    pub fn keeps(&self, tree: Tree, key: &[u8]) -> bool {
        match tree.tile_of(key) {
            Some(tile) => self.contains(tile),
            None => tree == Tree::Meta,
        }
    }

    /// The bucket keys (wildcards) the node's consumer follows.
    pub fn filters(&self) -> Vec<String> {
        let mut f: Vec<String> = self.cells.iter().map(|&c| keys::cell_filter(c)).collect();
        f.push(keys::tree_filter(Tree::Meta));
        f.push(keys::JOURNAL.into());
        f
    }
}

impl fmt::Display for Region {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let shown: Vec<String> = self.cells.iter().take(8).map(ToString::to_string).collect();
        write!(f, "{}", shown.join(","))?;
        if self.cells.len() > 8 {
            write!(f, ",… ({} cells)", self.cells.len())?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cells_are_split_to_the_key_levels_and_nested_ones_dropped() {
        let r = Region::parse(&["13/10/20", "14/20/40", "12/3/4", "14/12/16"]).unwrap();
        // 13/10/20 → four zoom-14 cells (20/40 among them, given twice);
        // 14/12/16 lies inside 12/3/4 and is dropped.
        let want: Vec<String> = ["12/3/4", "14/20/40", "14/20/41", "14/21/40", "14/21/41"].map(String::from).into();
        let mut got: Vec<String> = r.cells().iter().map(ToString::to_string).collect();
        got.sort();
        assert_eq!(got, want);
        let tile = |x, y| TileKey { zoom: TILE_ZOOM, x, y };
        assert!(r.contains(tile(3 << 5, 4 << 5)) && r.contains(tile((3 << 5) + 31, (4 << 5) + 31)));
        assert!(!r.contains(tile(4 << 5, 4 << 5)));
        assert!(r.contains(tile(20 << 3, 41 << 3)) && !r.contains(tile(22 << 3, 41 << 3)));
        assert!(r.keeps(Tree::Meta, b"map_id") && !r.keeps(Tree::Drives, b"\x01a"));
        assert!(!r.keeps(Tree::Landmarks, &tile(0, 0).to_bytes()));
        assert!(r.keeps(Tree::Book, &tile(3 << 5, 4 << 5).to_bytes()));
    }

    #[test]
    fn bad_cells_are_refused_with_what_is_wrong() {
        for (bad, says) in [
            ("18/1/1", "zoom 0–17"),
            ("12/4096/0", "below 4096"),
            ("12/a/0", "z/x/y"),
            ("12/1", "z/x/y"),
            ("0/0/0", "more than 4096"),
        ] {
            let e = Region::parse(&[bad]).unwrap_err();
            assert!(e.contains(says), "{bad}: {e}");
        }
        assert!(Region::parse::<&str>(&[]).unwrap_err().contains("at least one"));
    }
}
