//! How the map's records are named in the JetStream key-value bucket.
//!
//! A record of tree `t` with key `k` is the bucket key `r{tag}.{hex k}`
//! (`store::Tree::tag`): one key per record, so the bucket (history 1)
//! compacts to the current map. A record of a tiled tree (its key begins
//! with its tile) is named under its tile's cells first,
//! `t.{x12}-{y12}.{x14}-{y14}.{x17}-{y17}.r{tag}.{hex k}` (the tile's
//! ancestors at zoom 12 and 14, then the tile): a regional node's consumer
//! follows `t.{cell}.>` for each of its cells (`region.rs`). Buckets written
//! before regions hold tiled records as `r{tag}.{hex k}`; both are read.
//! More keys: `lease` (the write lease, `lease.rs`), `journal` (a section's
//! writes, the commit point, and `journal.{i}` its parts when it is too big
//! for one message: `journal.rs`) and
//! `layout` (the version of this naming, written with a bucket's first
//! record: a regional node follows only a bucket of [`LAYOUT_VERSION`]).

use objloc_core::geo::{TileKey, TILE_ZOOM};

use super::region::{Cell, LEVELS};
use crate::store::Tree;

/// The write lease's key.
pub const LEASE: &str = "lease";
/// The journal's key.
pub const JOURNAL: &str = "journal";
/// The key naming the layout's version.
pub const LAYOUT: &str = "layout";
/// This layout's version: tiled records under their cells.
pub const LAYOUT_VERSION: &str = "2";

/// What a bucket key names.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Key {
    /// A record of the map.
    Record(Tree, Vec<u8>),
    /// The write lease.
    Lease,
    /// The journal.
    Journal,
    /// A part of a journal too big for one message (read through the
    /// journal, `journal.rs`).
    JournalPart,
    /// The layout's version.
    Layout,
}

/// The bucket key of a record.
pub fn record(tree: Tree, key: &[u8]) -> String {
    let mut s = match tree.tile_of(key).filter(|t| t.zoom == TILE_ZOOM) {
        Some(tile) => format!("{}.", cell_tokens(tile)),
        None => String::new(),
    };
    s.push_str(&untiled_record(tree, key));
    s
}

/// A record's bucket key without its cells (every record before regions).
pub fn untiled_record(tree: Tree, key: &[u8]) -> String {
    let mut s = format!("r{}.", tree.tag());
    for b in key {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

/// `t.{x12}-{y12}.{x14}-{y14}.{x17}-{y17}` of a zoom-17 tile.
fn cell_tokens(tile: TileKey) -> String {
    let mut s = String::from("t");
    for level in LEVELS {
        let shift = tile.zoom - level;
        s.push_str(&format!(".{}-{}", tile.x >> shift, tile.y >> shift));
    }
    s
}

/// Whether a bucket key is a tiled record's name from before regions
/// (without its cells): what a migration purges (`migrate.rs`).
pub fn is_old_tiled_name(name: &str) -> bool {
    match parse(name) {
        Some(Key::Record(tree, key)) => record(tree, &key) != name,
        _ => false,
    }
}

/// The bucket keys of every record in a cell (a wildcard).
pub fn cell_filter(cell: Cell) -> String {
    let mut s = String::from("t");
    for level in LEVELS.into_iter().take_while(|&l| l <= cell.zoom) {
        let shift = cell.zoom - level;
        s.push_str(&format!(".{}-{}", cell.x >> shift, cell.y >> shift));
    }
    s.push_str(".>");
    s
}

/// The bucket keys of every untiled record of a tree (a wildcard).
pub fn tree_filter(tree: Tree) -> String {
    format!("r{}.>", tree.tag())
}

/// What a bucket key names, or `None` for a key this build does not know.
pub fn parse(key: &str) -> Option<Key> {
    match key {
        LEASE => return Some(Key::Lease),
        JOURNAL => return Some(Key::Journal),
        LAYOUT => return Some(Key::Layout),
        _ => {}
    }
    if key.strip_prefix(JOURNAL).and_then(|k| k.strip_prefix('.')).is_some_and(|i| i.parse::<u32>().is_ok()) {
        return Some(Key::JournalPart);
    }
    if let Some(rest) = key.strip_prefix("t.") {
        // Three cell tokens, then the record as before: the cells must be
        // the ones its tile is named under.
        let mut parts = rest.splitn(4, '.');
        let cells = [parts.next()?, parts.next()?, parts.next()?];
        let record = parse(parts.next()?)?;
        let Key::Record(tree, bytes) = &record else { return None };
        let tile = tree.tile_of(bytes).filter(|t| t.zoom == TILE_ZOOM)?;
        return (cell_tokens(tile) == format!("t.{}", cells.join("."))).then_some(record);
    }
    let (tag, hex) = key.strip_prefix('r')?.split_once('.')?;
    let tree = Tree::of_tag(tag.parse().ok()?)?;
    if hex.len() % 2 != 0 || hex.is_empty() {
        return None;
    }
    let bytes =
        (0..hex.len()).step_by(2).map(|i| u8::from_str_radix(&hex[i..i + 2], 16).ok()).collect::<Option<_>>()?;
    Some(Key::Record(tree, bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_bad_ones_are_refused() {
        for tree in Tree::ALL {
            let k = record(tree, &[0, 1, 0xab, 0xff]);
            assert_eq!(parse(&k), Some(Key::Record(tree, vec![0, 1, 0xab, 0xff])), "{k}");
        }
        assert_eq!(parse("lease"), Some(Key::Lease));
        assert_eq!(parse("layout"), Some(Key::Layout));
        for bad in ["r99.00", "r0.0", "r0.", "x0.00", "r0.zz", "r0"] {
            assert_eq!(parse(bad), None, "{bad}");
        }
        // A tiled record is named under its cells; the old name still reads.
        let tile = TileKey { zoom: TILE_ZOOM, x: 68_438, y: 44_966 };
        let mut key = tile.to_bytes().to_vec();
        key.extend_from_slice(b"drive");
        let named = record(Tree::Landmarks, &key);
        assert!(named.starts_with("t.2138-1405.8554-5620.68438-44966.r2."), "{named}");
        assert_eq!(parse(&named), Some(Key::Record(Tree::Landmarks, key.clone())));
        assert_eq!(parse(&untiled_record(Tree::Landmarks, &key)), Some(Key::Record(Tree::Landmarks, key.clone())));
        assert!(is_old_tiled_name(&untiled_record(Tree::Landmarks, &key)));
        assert!(!is_old_tiled_name(&named) && !is_old_tiled_name(&record(Tree::Drives, &key)));
        assert!(!is_old_tiled_name("layout") && !is_old_tiled_name("journal"));
        assert!(record(Tree::Drives, &key).starts_with("r7."), "untiled trees keep their name");
        let moved = named.replacen("68438-44966", "68439-44966", 1);
        assert_eq!(parse(&moved), None, "cells that are not the tile's");
        assert_eq!(parse("t.1-1.r2.00"), None);
        let cell = |zoom, x, y| Cell { zoom, x, y };
        assert_eq!(cell_filter(cell(12, 2138, 1405)), "t.2138-1405.>");
        assert_eq!(cell_filter(cell(14, 8554, 5620)), "t.2138-1405.8554-5620.>");
        assert_eq!(cell_filter(cell(17, 68_438, 44_966)), "t.2138-1405.8554-5620.68438-44966.>");
        assert_eq!(parse("journal"), Some(Key::Journal));
        assert_eq!(parse("journal.12"), Some(Key::JournalPart));
        assert_eq!(parse("journal.x"), None);
    }
}
