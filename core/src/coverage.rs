//! How much road a map covers: the length of the uploaded trajectories,
//! each stretch counted once however many drives cover it — the
//! denominator of the map's bytes per km.
//!
//! An upload's keyframes, in id order, make segments; a segment longer
//! than [`MAX_GAP_M`] is a jump between drives, not road. A segment adds its
//! length unless a keyframe stored before lies within [`SAME_ROAD_M`] of its
//! midpoint (that road is mapped already).

use std::collections::{BTreeMap, HashMap, HashSet};

use crate::geo::{Enu, TileKey};

/// Consecutive keyframes farther apart than this are not one road, metres.
pub const MAX_GAP_M: f64 = 50.0;
/// A segment this close to an earlier keyframe is road already mapped, metres.
pub const SAME_ROAD_M: f64 = 10.0;

/// Metres of new road that `batch` ((id, lat, lon)) adds to a map whose
/// keyframes so far lie at `before` ((lat, lon)).
pub fn added_length_m(before: &[(f64, f64)], batch: &[(u64, f64, f64)]) -> f64 {
    added_by_tile(before, batch).values().sum()
}

/// [`added_length_m`] per tile, each new segment in the tile of its
/// midpoint: what deleting a tile takes away again.
pub fn added_by_tile(before: &[(f64, f64)], batch: &[(u64, f64, f64)]) -> BTreeMap<TileKey, f64> {
    let mut by_tile = BTreeMap::new();
    let Some(&(_, lat0, lon0)) = batch.first() else {
        return by_tile;
    };
    let enu = Enu { lat0, lon0 };
    let cell = |(e, n): (f64, f64)| ((e / SAME_ROAD_M).floor() as i64, (n / SAME_ROAD_M).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<(f64, f64)>> = HashMap::new();
    for &(lat, lon) in before {
        let p = enu.to_enu(lat, lon);
        grid.entry(cell(p)).or_default().push(p);
    }
    let mut sorted: Vec<(u64, f64, f64)> = batch.to_vec();
    sorted.sort_by_key(|k| k.0);
    let mut seen = HashSet::new();
    sorted.retain(|k| seen.insert(k.0));
    let mapped_before = |grid: &HashMap<(i64, i64), Vec<(f64, f64)>>, m: (f64, f64)| {
        let (cx, cy) = cell(m);
        (-1..=1).any(|dx| {
            (-1..=1).any(|dy| {
                grid.get(&(cx + dx, cy + dy))
                    .is_some_and(|v| v.iter().any(|p| (p.0 - m.0).hypot(p.1 - m.1) <= SAME_ROAD_M))
            })
        })
    };
    // The batch's own keyframes count as mapped once the drive is more than
    // `BEHIND_M` past them along its path (so a second drive, or a loop,
    // in one upload is counted once; the road just driven is not "mapped
    // before" itself).
    const BEHIND_M: f64 = 2.0 * SAME_ROAD_M;
    let points: Vec<(f64, f64)> = sorted.iter().map(|k| enu.to_enu(k.1, k.2)).collect();
    let (mut path, mut pending) = (0.0, std::collections::VecDeque::new());
    for w in 0..points.len().saturating_sub(1) {
        let (a, b) = (points[w], points[w + 1]);
        pending.push_back((path, a));
        while pending.front().is_some_and(|&(s, _)| path - s > BEHIND_M) {
            let (_, p) = pending.pop_front().expect("front exists");
            grid.entry(cell(p)).or_default().push(p);
        }
        let d = (b.0 - a.0).hypot(b.1 - a.1);
        if d > MAX_GAP_M {
            // A jump: what was pending is behind the drive now.
            for (_, p) in pending.drain(..) {
                grid.entry(cell(p)).or_default().push(p);
            }
            continue;
        }
        path += d;
        let mid = ((a.0 + b.0) / 2.0, (a.1 + b.1) / 2.0);
        if !mapped_before(&grid, mid) {
            let (lat, lon) = enu.to_geodetic(mid.0, mid.1);
            *by_tile.entry(TileKey::of(lat, lon)).or_insert(0.0) += d;
        }
    }
    by_tile
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_road_counts_once_and_jumps_not_at_all() {
        let enu = Enu { lat0: 49.0, lon0: 8.4 };
        let at = |id: u64, e: f64| {
            let (lat, lon) = enu.to_geodetic(e, 0.0);
            (id, lat, lon)
        };
        // 100 m of road in 2 m steps, then a 500 m jump and 10 m more.
        let mut drive: Vec<_> = (0..=50).map(|i| at(i, 2.0 * i as f64)).collect();
        drive.extend((0..=5).map(|i| at(100 + i, 600.0 + 2.0 * i as f64)));
        let first = added_length_m(&[], &drive);
        assert!((first - 110.0).abs() < 0.01, "{first}");
        // The same road again (another drive, other ids) adds nothing.
        let before: Vec<(f64, f64)> = drive.iter().map(|k| (k.1, k.2)).collect();
        let again: Vec<_> = drive.iter().map(|k| (k.0 + 1000, k.1, k.2)).collect();
        assert_eq!(added_length_m(&before, &again), 0.0);
        // Both drives in one upload: still one road.
        let both: Vec<_> = drive.iter().chain(&again).copied().collect();
        let once = added_length_m(&[], &both);
        assert!((once - 110.0).abs() < 0.01, "{once}");
    }
}
