//! How the map's records are named in the JetStream key-value bucket, and
//! the journal that makes one write section one message.
//!
//! A record of tree `t` with key `k` is the bucket key `r{tag}.{hex k}`
//! (`store::Tree::tag`): one key per record, so the bucket (history 1)
//! compacts to the current map. A record of a tiled tree (its key begins
//! with its tile) is named under its tile's cells first,
//! `t.{x12}-{y12}.{x14}-{y14}.{x17}-{y17}.r{tag}.{hex k}` (the tile's
//! ancestors at zoom 12 and 14, then the tile): a regional node's consumer
//! follows `t.{cell}.>` for each of its cells (`region.rs`). Buckets written
//! before regions hold tiled records as `r{tag}.{hex k}`; both are read.
//! Three more keys: `lease` (the write lease, `lease.rs`), `journal` (a
//! section's writes, in one message, the commit point: `store.rs`) and
//! `layout` (the version of this naming, written with a bucket's first
//! record: a regional node follows only a bucket of [`LAYOUT_VERSION`]).

use objloc_core::geo::{TileKey, TILE_ZOOM};

use super::region::{Cell, LEVELS};
use crate::store::{StoreError, Tree, Write};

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

/// A journal: `count u32 LE`, then per write `tag u8 · key len u32 LE · key
/// · present u8 · value len u32 LE · value`.
pub fn encode_journal(writes: &[Write]) -> Vec<u8> {
    let mut out = (writes.len() as u32).to_le_bytes().to_vec();
    for w in writes {
        out.push(w.tree.tag());
        out.extend_from_slice(&(w.key.len() as u32).to_le_bytes());
        out.extend_from_slice(&w.key);
        match &w.value {
            Some(v) => {
                out.push(1);
                out.extend_from_slice(&(v.len() as u32).to_le_bytes());
                out.extend_from_slice(v);
            }
            None => out.push(0),
        }
    }
    out
}

/// Parses [`encode_journal`].
///
/// # Errors
/// A truncated or malformed journal.
pub fn decode_journal(bytes: &[u8]) -> Result<Vec<Write>, StoreError> {
    let bad = |d: &str| StoreError::Corrupt { key: JOURNAL.into(), detail: d.into() };
    let mut pos = 0usize;
    let mut take = |len: usize| -> Result<&[u8], StoreError> {
        let s = bytes.get(pos..pos + len).ok_or_else(|| bad("runs past its end"))?;
        pos += len;
        Ok(s)
    };
    let word = |b: &[u8]| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize;
    let n = word(take(4)?);
    let mut writes = Vec::with_capacity(n.min(1 << 16));
    for _ in 0..n {
        let tree = Tree::of_tag(take(1)?[0]).ok_or_else(|| bad("unknown tree"))?;
        let kl = word(take(4)?);
        let key = take(kl)?.to_vec();
        let value = match take(1)?[0] {
            0 => None,
            1 => {
                let vl = word(take(4)?);
                Some(take(vl)?.to_vec())
            }
            _ => return Err(bad("bad presence byte")),
        };
        writes.push(Write { tree, key, value });
    }
    if pos != bytes.len() {
        return Err(bad("bytes after its last write"));
    }
    Ok(writes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_journals_round_trip_and_bad_ones_are_refused() {
        for tree in Tree::ALL {
            let k = record(tree, &[0, 1, 0xab, 0xff]);
            assert_eq!(parse(&k), Some(Key::Record(tree, vec![0, 1, 0xab, 0xff])), "{k}");
        }
        assert_eq!(parse("lease"), Some(Key::Lease));
        assert_eq!(parse("layout"), Some(Key::Layout));
        for bad in ["r9.00", "r0.0", "r0.", "x0.00", "r0.zz", "r0"] {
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
        let writes = vec![
            Write { tree: Tree::Keyframes, key: vec![1; 17], value: Some(vec![7; 300]) },
            Write { tree: Tree::Ids, key: vec![2; 8], value: None },
            Write { tree: Tree::Meta, key: b"map_version".to_vec(), value: Some(vec![]) },
        ];
        let j = encode_journal(&writes);
        assert_eq!(decode_journal(&j).unwrap(), writes);
        for cut in 0..j.len() {
            assert!(decode_journal(&j[..cut]).is_err(), "a journal cut at {cut} is refused");
        }
        let mut longer = j.clone();
        longer.push(0);
        assert!(decode_journal(&longer).is_err());
    }
}
