//! An object set prepared for registration: f64 points, a grid over them
//! for the local questions (signature neighbours, ICP's nearest partner), and
//! a rotation-invariant neighbourhood signature per object for candidate
//! pruning. A map keyframe is prepared once and reused by every query
//! against it; a landmark region is prepared per query, so preparation is
//! kept near linear in the set's size: the pairwise-distance table the
//! consistency graph reads is built for small sets only (a keyframe's few
//! dozen objects), a region's distances are computed when asked.

use nalgebra::Point3;

use std::sync::OnceLock;
use std::time::Instant;

use super::grid::Grid;
use super::noise::CentroidNoise;
use super::significance::support_area_m2;
use crate::class::Class;
use crate::object::ObjectSet;

/// Neighbours kept in an object's signature.
pub const SIGNATURE_NEIGHBOURS: usize = 12;
/// Radius of an object's signature neighbourhood, metres.
pub const SIGNATURE_RADIUS_M: f64 = 25.0;

/// One object's signature: its nearest neighbours as (distance m, class),
/// sorted by distance — unchanged by any rotation or translation. Held
/// inline (no allocation per object): matching a region compares one
/// query object's signature with hundreds of map objects' in a row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Signature {
    len: u8,
    /// Distances, metres (f32, as the distances they are taken from).
    dist_m: [f32; SIGNATURE_NEIGHBOURS],
    class: [Class; SIGNATURE_NEIGHBOURS],
}

impl Signature {
    /// From (distance m, class) pairs sorted by distance; past
    /// [`SIGNATURE_NEIGHBOURS`] they are dropped.
    pub fn from_sorted(neighbours: impl IntoIterator<Item = (f32, Class)>) -> Signature {
        let mut s = Signature {
            len: 0,
            dist_m: [0.0; SIGNATURE_NEIGHBOURS],
            class: [Class::PLACEHOLDER; SIGNATURE_NEIGHBOURS],
        };
        for (d, c) in neighbours.into_iter().take(SIGNATURE_NEIGHBOURS) {
            s.dist_m[s.len as usize] = d;
            s.class[s.len as usize] = c;
            s.len += 1;
        }
        s
    }

    /// How many neighbours it holds.
    pub fn len(&self) -> usize {
        self.len as usize
    }

    /// Whether it holds none (a lone object).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Its (distance m, class) pairs, nearest first.
    pub fn iter(&self) -> impl Iterator<Item = (f64, Class)> + '_ {
        self.dist_m[..self.len()].iter().zip(&self.class[..self.len()]).map(|(d, c)| (f64::from(*d), *c))
    }
}

/// A set's lasting objects prepared on their own, and each one's index in the set.
type LastingPart = (PreparedSet, Vec<u32>);

/// An object set ready to be matched.
pub struct PreparedSet {
    /// Object centroids.
    pub points: Vec<Point3<f64>>,
    /// Object classes.
    pub classes: Vec<Class>,
    /// Per-object neighbourhood signature.
    pub signatures: Vec<Signature>,
    /// Per-object centroid uncertainty, metres (its class's σ in [`CentroidNoise`]).
    pub sigma_m: Vec<f64>,
    /// Row-major n×n pairwise distances, metres, for sets of at most
    /// [`DISTANCE_TABLE_MAX`] objects; empty for larger ones.
    distances_m: Vec<f32>,
    /// Object indices per class, each with a grid over that class's objects
    /// alone (positions in the list): ICP asks for the nearest partner *of
    /// its class* for every query object at every iteration, and a grid of
    /// all classes made it visit the other classes' objects too (a third of
    /// a keyframe answer's association time).
    by_class: Vec<(Class, Vec<u32>, Grid)>,
    /// The objects bucketed by x, y ([`Grid`]).
    grid: Grid,
    /// The lasting objects on their own, prepared once ([`PreparedSet::lasting_part`]):
    /// a keyframe query meets up to `max_keyframes_tried` keyframes.
    lasting: OnceLock<Option<Box<LastingPart>>>,
    /// Time preparing took, milliseconds (reported as `prepare_ms`).
    pub prepare_ms: f64,
    /// The support area of the first (radius, cell) asked, by their bits
    /// ([`PreparedSet::support_area_m2`]).
    support_area: OnceLock<([u64; 2], f64)>,
}

impl PreparedSet {
    /// Prepares `set` with the standard centroid noise table.
    pub fn new(set: &ObjectSet) -> PreparedSet {
        PreparedSet::with_noise(set, CentroidNoise::standard())
    }

    /// Prepares `set`, each object's σ from `noise`.
    pub fn with_noise(set: &ObjectSet, noise: &CentroidNoise) -> PreparedSet {
        PreparedSet::prepare(set, noise, DISTANCE_TABLE_MAX)
    }

    /// Prepares a landmark region (the map side of one query, prepared for
    /// it and matched once): without the pairwise-distance table — the
    /// consistency graph takes the distances among the map objects its
    /// candidates name ([`PreparedSet::distances_among`]), a fraction of a
    /// region's n² (a quarter of its preparation, measured).
    pub fn region(set: &ObjectSet, noise: &CentroidNoise) -> PreparedSet {
        PreparedSet::prepare(set, noise, 0)
    }

    /// Prepares `set`, with the distance table when it has at most `table_max` objects.
    fn prepare(set: &ObjectSet, noise: &CentroidNoise, table_max: usize) -> PreparedSet {
        let start = Instant::now();
        let points: Vec<Point3<f64>> = set.objects.iter().map(|o| o.point()).collect();
        let classes: Vec<Class> = set.objects.iter().map(|o| o.class).collect();
        let mut members: Vec<(Class, Vec<u32>)> = Vec::new();
        for (i, c) in classes.iter().enumerate() {
            match members.iter_mut().find(|(k, _)| k == c) {
                Some((_, v)) => v.push(i as u32),
                None => members.push((*c, vec![i as u32])),
            }
        }
        let by_class = members
            .into_iter()
            .map(|(c, v)| {
                let own: Vec<Point3<f64>> = v.iter().map(|&i| points[i as usize]).collect();
                let grid = Grid::new(&own, GRID_CELL_M);
                (c, v, grid)
            })
            .collect();
        let n = points.len();
        let mut distances_m = Vec::new();
        if n <= table_max {
            distances_m = vec![0f32; n * n];
            for i in 0..n {
                for j in i + 1..n {
                    let d = pair_distance_m(&points, i, j);
                    distances_m[i * n + j] = d;
                    distances_m[j * n + i] = d;
                }
            }
        }
        let grid = Grid::new(&points, GRID_CELL_M);
        let mut near: Vec<(f64, u32)> = Vec::new();
        let signatures = (0..points.len())
            .map(|i| {
                near.clear();
                grid.for_each_near(&points[i], SIGNATURE_RADIUS_M, |j| {
                    // The square root only for those near the radius or
                    // inside (the margin keeps the f32 test's verdict); it
                    // is `pair_distance_m`'s (a norm is the root of its square).
                    let d2 = (points[i] - points[j]).norm_squared();
                    if j == i || d2 > SIGNATURE_RADIUS_M.powi(2) * (1.0 + 1e-5) {
                        return;
                    }
                    let d = f64::from(d2.sqrt() as f32);
                    if d <= SIGNATURE_RADIUS_M {
                        near.push((d, j as u32));
                    }
                });
                // Nearest first, ties by index: the order of a stable sort of
                // all objects by distance.
                let keep = SIGNATURE_NEIGHBOURS.min(near.len());
                if keep < near.len() {
                    near.select_nth_unstable_by(keep, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                }
                near[..keep].sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                Signature::from_sorted(near[..keep].iter().map(|&(d, j)| (d as f32, classes[j as usize])))
            })
            .collect();
        let sigma_m = classes.iter().map(|c| noise.sigma_m(*c)).collect();
        let prepare_ms = start.elapsed().as_secs_f64() * 1e3;
        PreparedSet {
            points,
            classes,
            signatures,
            sigma_m,
            distances_m,
            by_class,
            grid,
            lasting: OnceLock::new(),
            prepare_ms,
            support_area: OnceLock::new(),
        }
    }

    /// The area of the union of discs of `radius_m` around its objects
    /// ([`support_area_m2`]): computed once for the first (radius, cell)
    /// asked and kept — a keyframe is prepared once and met by every query
    /// against it (the raster was 3 % of a keyframe map's CPU per answer) —
    /// and computed afresh for any other.
    pub fn support_area_m2(&self, radius_m: f64, cell_m: f64) -> f64 {
        let key = [radius_m.to_bits(), cell_m.to_bits()];
        let (held, area) = self.support_area.get_or_init(|| (key, support_area_m2(self, radius_m, cell_m)));
        if *held == key {
            *area
        } else {
            support_area_m2(self, radius_m, cell_m)
        }
    }

    /// The set's lasting objects on their own ([`crate::class::Permanence`]),
    /// prepared (once, then kept), with each one's index in this set; `None`
    /// when every object lasts or fewer than three do (no pose of their own).
    pub fn lasting_part(&self) -> Option<(&PreparedSet, &[u32])> {
        self.lasting.get_or_init(|| self.prepare_lasting().map(Box::new)).as_deref().map(|(p, i)| (p, i.as_slice()))
    }

    fn prepare_lasting(&self) -> Option<LastingPart> {
        let keep: Vec<u32> = (0..self.len() as u32)
            .filter(|&i| self.classes[i as usize].permanence() == crate::class::Permanence::Lasting)
            .collect();
        if keep.len() < 3 || keep.len() == self.len() {
            return None;
        }
        let objects = keep
            .iter()
            .map(|&i| {
                let p = &self.points[i as usize];
                crate::object::Object {
                    position_m: [p.x as f32, p.y as f32, p.z as f32],
                    class: self.classes[i as usize],
                }
            })
            .collect();
        let mut part = PreparedSet::with_noise(&ObjectSet::new(objects), CentroidNoise::standard());
        part.points = keep.iter().map(|&i| self.points[i as usize]).collect();
        part.sigma_m = keep.iter().map(|&i| self.sigma_m[i as usize]).collect();
        Some((part, keep))
    }

    /// Bytes it holds on the heap (what a cache of prepared sets is bounded by).
    pub fn heap_bytes(&self) -> usize {
        use std::mem::size_of;
        let signatures = self.signatures.capacity() * size_of::<Signature>();
        let by_class: usize = self
            .by_class
            .iter()
            .map(|(_, v, g)| size_of::<(Class, Vec<u32>, Grid)>() + v.capacity() * size_of::<u32>() + g.heap_bytes())
            .sum();
        self.points.capacity() * size_of::<Point3<f64>>()
            + self.classes.capacity() * size_of::<Class>()
            + self.sigma_m.capacity() * size_of::<f64>()
            + self.distances_m.capacity() * size_of::<f32>()
            + self.grid.heap_bytes()
            + signatures
            + by_class
            + self
                .lasting
                .get()
                .and_then(Option::as_ref)
                .map_or(0, |l| l.0.heap_bytes() + l.1.capacity() * size_of::<u32>())
    }

    /// Number of objects.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there are no objects.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Distance between objects `i` and `j`, metres.
    pub fn distance_m(&self, i: usize, j: usize) -> f32 {
        match self.distances_m.is_empty() {
            false => self.distances_m[i * self.points.len() + j],
            true => pair_distance_m(&self.points, i, j),
        }
    }

    /// The pairwise-distance table (row-major, n²), when the set has one.
    pub fn distance_table(&self) -> Option<&[f32]> {
        (!self.distances_m.is_empty()).then_some(self.distances_m.as_slice())
    }

    /// The distances among objects `indices` (row-major, `indices.len()`²),
    /// metres: what the consistency graph reads for its candidates' map
    /// objects, from the table when the set has one, else computed (the same
    /// f32 distances either way).
    pub fn distances_among(&self, indices: &[u32]) -> Vec<f32> {
        let k = indices.len();
        let mut out = vec![0f32; k * k];
        for a in 0..k {
            for b in a + 1..k {
                let d = self.distance_m(indices[a] as usize, indices[b] as usize);
                out[a * k + b] = d;
                out[b * k + a] = d;
            }
        }
        out
    }

    /// [`PreparedSet::nearest_of_class_within`] (of equally near objects the
    /// lowest index), and how near any *other* object of `class` can be to
    /// `p`: the second nearest's distance among
    /// those looked at, or `max_m` (what was not looked at lies beyond it).
    /// A point that then moves by s keeps its answer while its partner
    /// stays nearer than that bound less s (ICP's next iteration).
    pub fn nearest_of_class_with_margin(
        &self,
        class: Class,
        p: &Point3<f64>,
        max_m: f64,
    ) -> (Option<(usize, f64)>, f64) {
        let Some((_, members, grid)) = self.by_class.iter().find(|(c, _, _)| *c == class) else {
            return (None, f64::INFINITY);
        };
        let mut best: Option<(usize, f64)> = None;
        let mut second = f64::INFINITY;
        grid.for_each_near(p, max_m, |m| {
            let j = members[m] as usize;
            let d2 = (self.points[j] - p).norm_squared();
            match best {
                Some((b, bd2)) if d2 < bd2 || (d2 == bd2 && j < b) => {
                    second = bd2;
                    best = Some((j, d2));
                }
                Some(_) => second = second.min(d2),
                None => best = Some((j, d2)),
            }
        });
        match best.map(|(j, d2)| (j, d2.sqrt())) {
            Some((j, d)) if d <= max_m => (Some((j, d)), second.sqrt().min(max_m)),
            // Nothing within reach: every object lies beyond it.
            _ => (None, max_m),
        }
    }

    /// The nearest object of `class` to `p` if one lies within `max_m`:
    /// (index, distance m); of equally near ones the lowest index.
    pub fn nearest_of_class_within(&self, class: Class, p: &Point3<f64>, max_m: f64) -> Option<(usize, f64)> {
        self.nearest_of_class_with_margin(class, p, max_m).0
    }

    /// Each class present, with the indices of its objects.
    pub fn classes_with_members(&self) -> impl Iterator<Item = (Class, &[u32])> {
        self.by_class.iter().map(|(c, v, _)| (*c, v.as_slice()))
    }

    /// Indices of the objects of `class`.
    pub fn of_class(&self, class: Class) -> &[u32] {
        self.by_class.iter().find(|(c, _, _)| *c == class).map_or(&[], |(_, v, _)| v)
    }
}

/// Cell of a prepared set's grid, metres: ICP's gates (≤ 2 m) then look in
/// at most 2 × 2 cells, a signature (25 m) in about 7 × 7.
const GRID_CELL_M: f64 = 8.0;

/// Largest set given a pairwise-distance table: the consistency graph reads
/// a distance per candidate pair, and a lookup beats a square root (measured:
/// 25 % of a keyframe pair's matching); at 256 objects the table is 256 KiB,
/// beyond that, O(n²) memory and preparation per landmark region is not.
const DISTANCE_TABLE_MAX: usize = 256;

/// The distance of objects `i` and `j`, metres (in f32, as the consistency
/// graph compares them).
fn pair_distance_m(points: &[Point3<f64>], i: usize, j: usize) -> f32 {
    (points[i] - points[j]).norm() as f32
}

/// How many of `a`'s signature neighbours find a same-class neighbour in `b`
/// at a distance within `tol_m`: a rotation-invariant similarity of two objects'
/// surroundings.
pub fn signature_similarity(a: &Signature, b: &Signature, tol_m: f64) -> u32 {
    signature_similarity_over(&Windows::new(a, tol_m), b, None).unwrap_or(0)
}

/// [`signature_similarity`] if it exceeds `floor` (`None`: any); gives up
/// as soon as the neighbours left in `a` cannot lift it above.
pub fn signature_similarity_over(a: &Windows, b: &Signature, floor: Option<u32>) -> Option<u32> {
    // Both are sorted by distance: only a window of `b` can match each entry
    // of `a`, and the window only moves forward.
    let mut used = [false; SIGNATURE_NEIGHBOURS];
    let (b_dist, b_class) = (&b.dist_m[..b.len()], &b.class[..b.len()]);
    let mut start = 0;
    let mut score = 0u32;
    let n = a.len as usize;
    for i in 0..n {
        if floor.is_some_and(|f| score + (n - i) as u32 <= f) {
            return None;
        }
        while start < b_dist.len() && b_dist[start] < a.lo[i] {
            start += 1;
        }
        let mut k = start;
        while k < b_dist.len() && b_dist[k] <= a.hi[i] {
            if !used[k] && b_class[k] == a.class[i] {
                used[k] = true;
                score += 1;
                break;
            }
            k += 1;
        }
    }
    floor.is_none_or(|f| score > f).then_some(score)
}

/// A signature as the one side of many comparisons: each neighbour's
/// window `[d − tol, d + tol]` as f32 bounds that give the f64 test's
/// verdict on any f32 distance (so a comparison is f32 only).
#[derive(Debug, Clone, Copy)]
pub struct Windows {
    len: u8,
    lo: [f32; SIGNATURE_NEIGHBOURS],
    hi: [f32; SIGNATURE_NEIGHBOURS],
    class: [Class; SIGNATURE_NEIGHBOURS],
}

impl Windows {
    /// The windows of `s` at tolerance `tol_m`.
    pub fn new(s: &Signature, tol_m: f64) -> Windows {
        let mut w =
            Windows { len: s.len, lo: [0.0; SIGNATURE_NEIGHBOURS], hi: [0.0; SIGNATURE_NEIGHBOURS], class: s.class };
        for (i, (d, _)) in s.iter().enumerate() {
            w.lo[i] = f32_at_least(d - tol_m);
            w.hi[i] = f32_at_most(d + tol_m);
        }
        w
    }
}

/// The least f32 ≥ `v` (`b < v` ⇔ `b < f32_at_least(v)` for any f32 `b`).
fn f32_at_least(v: f64) -> f32 {
    let t = v as f32;
    if f64::from(t) >= v || t == f32::INFINITY {
        t
    } else if t == 0.0 {
        f32::from_bits(1)
    } else if t > 0.0 {
        f32::from_bits(t.to_bits() + 1)
    } else {
        f32::from_bits(t.to_bits() - 1)
    }
}

/// The greatest f32 ≤ `v` (`b ≤ v` ⇔ `b ≤ f32_at_most(v)` for any f32 `b`).
fn f32_at_most(v: f64) -> f32 {
    -f32_at_least(-v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_bounds_give_the_f64_comparison_s_verdict() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..10_000 {
            let v: f64 = rng.random_range(-1.0..29.0);
            let lo = f32_at_least(v);
            let hi = f32_at_most(v);
            // The f32 neighbours of v and v's own rounding.
            let t = v as f32;
            for b in
                [t, f32::from_bits(t.to_bits().wrapping_add(1)), f32::from_bits(t.to_bits().wrapping_sub(1)), lo, hi]
            {
                assert_eq!(f64::from(b) < v, b < lo, "{b} < {v}");
                assert_eq!(f64::from(b) <= v, b <= hi, "{b} <= {v}");
            }
        }
        assert_eq!(f32_at_least(0.0), 0.0);
        assert!(f32_at_least(1e-300) > 0.0);
    }

    #[test]
    fn a_signature_is_the_nearest_neighbours_in_order_and_similarity_counts_shared_ones() {
        let pole = Class::from_name("pole").unwrap();
        let car = Class::from_name("car").unwrap();
        let objects = [[0.0, 0.0], [3.0, 0.0], [0.0, 5.0], [10.0, 0.0], [40.0, 0.0]]
            .iter()
            .enumerate()
            .map(|(i, p)| crate::Object { position_m: [p[0], p[1], 0.0], class: if i == 3 { car } else { pole } })
            .collect();
        let set = PreparedSet::new(&ObjectSet::new(objects));
        let s: Vec<(f64, Class)> = set.signatures[0].iter().collect();
        // The object 40 m away is beyond the signature radius.
        assert_eq!(s, vec![(3.0, pole), (5.0, pole), (10.0, car)]);
        assert_eq!(signature_similarity(&set.signatures[0], &set.signatures[0], 0.1), 3);
        // Object 1 sees poles at 3 m and √34 m, the car at 7 m: only the 3 m pole is shared.
        assert_eq!(signature_similarity(&set.signatures[0], &set.signatures[1], 0.1), 1);
        assert_eq!(
            signature_similarity_over(&Windows::new(&set.signatures[0], 0.1), &set.signatures[1], Some(1)),
            None
        );
    }
}
