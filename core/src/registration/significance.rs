//! Is an answer's support more than chance? An a-contrario test (the number
//! of false alarms of Desolneux, Moisan & Morel; as in AC-RANSAC, Moisan &
//! Stival 2004) in place of fixed inlier counts.
//!
//! Null hypothesis: the query's objects fall on the map at a pose that is not
//! the vehicle's. Objects lie along streets, so a wrong pose that aligns the
//! street still puts query objects where map objects can be: the area a
//! query object can land in is the map's *support* — the union of discs of
//! `support_radius_m` around every map object — not the map's bounding box.
//! A query object of class c is then an inlier by chance with probability
//! p_c = min(1, m_c·π·r_c² / A_support) (m_c map objects of class c, r_c the
//! inlier radius of `count_inliers`). The inlier count under the null is a
//! sum of independent Bernoulli(p_c(i)) over the query objects.
//!
//! A pose needs two correspondences (a level sensor: x, y, yaw), so of k
//! inliers two are given by the fit: the tail is P(X ≥ k − 2) over the other
//! query objects (the two with the largest p set aside, conservatively). The
//! search could have produced a pose from any two same-class candidate
//! correspondences: N_tests = C(Σ_c n_c·m_c, 2) — against a landmark region
//! with a fix, the pairs the fix's ring admits (what the search really
//! considered), plus every pose the earlier stages of a widening search
//! tried ([`super::FixGate::earlier_tests`]): a wider search needs more
//! support. NFA = N_tests · P; the answer is significant when
//! log₁₀ NFA ≤ `max_log10_nfa`.
//!
//! `max_log10_nfa` is 0 — NFA ≤ ε = 1, the a-contrario convention
//! (Desolneux, Moisan & Morel: at most one detection expected by chance in
//! the whole search of one query): a rule, not a fit. Until issue 23 it was
//! 2.5, the most permissive value with no wrong answer on the training side,
//! which let 4–5 chance inliers through where a lying fix put the search
//! (≈ 300 false alarms expected). The other bounds stay as chosen on the
//! training side of the place-disjoint split (issue 12's note): at least 4
//! inliers, a rival pose is ambiguous from 0.8 of the best's support when it
//! is significant itself, and 2σ of the heading ≤ 2° (`UncertaintyParams`).

use serde::{Deserialize, Serialize};

use super::gate::{range_m, FixGate};
use super::prepared::PreparedSet;

/// Parameters of the significance test.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SignificanceParams {
    /// Radius around each map object where query objects can fall under the
    /// null hypothesis, metres (about a lane's width).
    pub support_radius_m: f64,
    /// Cell of the support raster, metres.
    pub support_cell_m: f64,
    /// Largest log₁₀ NFA of a localised answer.
    pub max_log10_nfa: f64,
    /// Fewest inliers of a localised answer, however significant (3 fix a
    /// pose exactly and leave nothing to check it).
    pub min_inliers: usize,
    /// A significant rival pose with at least this fraction of the best's
    /// inliers makes the answer ambiguous.
    pub rival_ratio: f64,
}

impl Default for SignificanceParams {
    fn default() -> Self {
        SignificanceParams {
            support_radius_m: 4.0,
            support_cell_m: 0.5,
            max_log10_nfa: 0.0,
            min_inliers: 4,
            rival_ratio: 0.8,
        }
    }
}

impl SignificanceParams {
    /// Sanity checks.
    ///
    /// # Errors
    /// A radius or cell that is not finite and positive, a ratio outside
    /// [0, 1], fewer than 3 inliers.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let ok = positive(self.support_radius_m)
            && positive(self.support_cell_m)
            && !self.max_log10_nfa.is_nan()
            && (0.0..=1.0).contains(&self.rival_ratio)
            && self.min_inliers >= 3;
        if !ok {
            return Err(
                "significance: support_radius_m and support_cell_m must be > 0, rival_ratio in [0, 1], min_inliers ≥ 3"
                    .into(),
            );
        }
        Ok(())
    }
}

/// Most raster rows [`support_area_m2`] sets, over all discs.
const MAX_RASTER_ROWS: f64 = 4096.0;

/// Area of the union of discs of `radius_m` around the map's objects (x, y),
/// m², on a raster of `cell_m` (cell centres inside a disc count).
pub fn support_area_m2(map: &PreparedSet, radius_m: f64, cell_m: f64) -> f64 {
    if map.is_empty() {
        return 0.0;
    }
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in &map.points {
        lo = [lo[0].min(p.x), lo[1].min(p.y)];
        hi = [hi[0].max(p.x), hi[1].max(p.y)];
    }
    // Bounded work: a hostile map spread over kilometres gets coarser cells,
    // and so does a region of hundreds of objects (at most ~4096 raster rows
    // over all discs; a keyframe's hundred objects keep `cell_m`, a 500-
    // landmark region gets ~1 m cells, measured to move the area < 2 %).
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]) + 2.0 * radius_m;
    let cell = cell_m.max(span / 512.0).max(2.0 * radius_m * map.len() as f64 / MAX_RASTER_ROWS);
    let (nx, ny) = (
        ((hi[0] - lo[0] + 2.0 * radius_m) / cell).ceil() as usize + 1,
        ((hi[1] - lo[1] + 2.0 * radius_m) / cell).ceil() as usize + 1,
    );
    // One bit per cell; each disc sets, row by row, the run of cells whose
    // centres it holds. A run's ends start from the chord's closed form and
    // are settled with the inside test itself, so the area is a cell-by-cell
    // scan's to the last cell.
    let mut covered = vec![0u64; (nx * ny).div_ceil(64)];
    let r_cells = (radius_m / cell).ceil() as i64;
    let r2 = radius_m * radius_m;
    let centre = |i: i64, lo: f64| lo - radius_m + (i as f64 + 0.5) * cell;
    let inv_cell = 1.0 / cell;
    for p in &map.points {
        let cy = ((p.y - lo[1] + radius_m) / cell) as i64;
        for iy in (cy - r_cells).max(0)..=(cy + r_cells).min(ny as i64 - 1) {
            let dy2 = (centre(iy, lo[1]) - p.y).powi(2);
            if dy2 > r2 {
                continue;
            }
            let inside = |ix: i64| (centre(ix, lo[0]) - p.x).powi(2) + dy2 <= r2;
            let half = (r2 - dy2).sqrt();
            // Truncation, not rounding, and below 0 it is clamped anyway:
            // an estimate within a cell of the end, which the tests settle.
            let cell_at = |x: f64| ((x - lo[0] + radius_m) * inv_cell) as i64;
            let (mut a, mut b) =
                (cell_at(p.x - half).clamp(0, nx as i64 - 1), cell_at(p.x + half).clamp(0, nx as i64 - 1));
            while a > 0 && inside(a - 1) {
                a -= 1;
            }
            while a <= b && !inside(a) {
                a += 1;
            }
            while b + 1 < nx as i64 && inside(b + 1) {
                b += 1;
            }
            while b >= a && !inside(b) {
                b -= 1;
            }
            if a <= b {
                let row = iy as usize * nx;
                set_bits(&mut covered, row + a as usize, row + b as usize + 1);
            }
        }
    }
    covered.iter().map(|w| w.count_ones() as usize).sum::<usize>() as f64 * cell * cell
}

/// Sets bits `start..end` of a bitset, a word at a time.
fn set_bits(words: &mut [u64], start: usize, end: usize) {
    let mut i = start;
    while i < end {
        let (word, bit) = (i / 64, i % 64);
        let n = (end - i).min(64 - bit);
        let mask = if n == 64 { u64::MAX } else { ((1u64 << n) - 1) << bit };
        words[word] |= mask;
        i += n;
    }
}

/// log₁₀ P(X ≥ k) for X a sum of independent Bernoulli(pᵢ) (exact, by
/// dynamic programming over the count; −∞ when impossible).
pub fn log10_tail(p: &[f64], k: usize) -> f64 {
    if k == 0 {
        return 0.0;
    }
    if k > p.len() {
        return f64::NEG_INFINITY;
    }
    // dist[j] = P(exactly j so far), j < k; the mass reaching k is accumulated.
    let mut dist = vec![0.0f64; k];
    dist[0] = 1.0;
    let mut reached = 0.0f64;
    for &pi in p {
        reached += dist[k - 1] * pi;
        for j in (1..k).rev() {
            dist[j] = dist[j] * (1.0 - pi) + dist[j - 1] * pi;
        }
        dist[0] *= 1.0 - pi;
    }
    if reached > 0.0 {
        reached.log10()
    } else {
        f64::NEG_INFINITY
    }
}

/// The null model of one registration (a query set on a map set): each
/// query object's chance of being an inlier, and how many poses the search
/// could have tried. Built once, it gives the NFA of any support count (the
/// best pose's and its rival's).
pub struct ChanceModel {
    /// Per query object whose class the map has, p of a chance inlier, largest first.
    p_sorted: Vec<f64>,
    /// log₁₀ of the number of two-correspondence poses.
    log10_tests: f64,
}

impl ChanceModel {
    /// The model of `query` on `map`, inliers counted within `inlier_base_m` +
    /// the object's σ (as [`super::count_inliers`] does), for a search that
    /// could have tried `tests` poses ([`search_tests`]).
    pub fn new(
        query: &PreparedSet,
        map: &PreparedSet,
        inlier_base_m: f64,
        params: &SignificanceParams,
        tests: f64,
    ) -> ChanceModel {
        let area = support_area_m2(map, params.support_radius_m, params.support_cell_m).max(1.0);
        let mut p_sorted: Vec<f64> = Vec::with_capacity(query.len());
        for (class, members) in map.classes_with_members() {
            let m = members.len() as f64;
            for (c, sigma) in query.classes.iter().zip(&query.sigma_m) {
                if *c == class {
                    let r = inlier_base_m + sigma;
                    p_sorted.push((m * std::f64::consts::PI * r * r / area).min(1.0));
                }
            }
        }
        p_sorted.sort_by(|a, b| b.total_cmp(a));
        ChanceModel { p_sorted, log10_tests: tests.max(1.0).log10() }
    }

    /// log₁₀ of the number of false alarms of a pose with `inliers` inliers
    /// (∞ below two inliers or two candidate objects).
    pub fn log10_nfa(&self, inliers: usize) -> f64 {
        if inliers < 2 || self.p_sorted.len() < 2 {
            return f64::INFINITY;
        }
        self.log10_tests + log10_tail(&self.p_sorted[2..], inliers - 2)
    }
}

/// The two-correspondence poses a search of `query` on `map` could produce:
/// C(N, 2) over its N candidate correspondences — every same-class pair, or
/// those a fix's ring admits — plus the earlier stages' of a widening search.
pub fn search_tests(query: &PreparedSet, map: &PreparedSet, gate: Option<&FixGate>) -> f64 {
    let rings: Vec<f64> = gate.map_or_else(Vec::new, |g| map.points.iter().map(|p| g.ring_m(p)).collect());
    let mut candidates = 0f64;
    for (i, (class, sigma)) in query.classes.iter().zip(&query.sigma_m).enumerate() {
        let members = map.of_class(*class);
        candidates += match gate {
            None => members.len() as f64,
            Some(g) => {
                let range = range_m(&query.points[i]);
                let slack = |j: u32| sigma + map.sigma_m[j as usize];
                members.iter().filter(|&&j| g.admits_ranges(range, rings[j as usize], slack(j))).count() as f64
            }
        };
    }
    candidates * (candidates - 1.0) / 2.0 + gate.map_or(0.0, |g| g.earlier_tests)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tail_is_the_binomial_one_when_all_p_are_equal() {
        let p = vec![0.1; 10];
        // P(X ≥ 2) for Bin(10, 0.1) = 1 − 0.9¹⁰ − 10·0.1·0.9⁹.
        let exact = 1.0 - 0.9f64.powi(10) - 10.0 * 0.1 * 0.9f64.powi(9);
        assert!((log10_tail(&p, 2) - exact.log10()).abs() < 1e-12);
        assert_eq!(log10_tail(&p, 0), 0.0);
        assert_eq!(log10_tail(&p, 11), f64::NEG_INFINITY);
        assert!((log10_tail(&p, 10) - 10.0 * 0.1f64.log10()).abs() < 1e-9);
    }

    /// The cell-by-cell scan the run-based raster must agree with, on the
    /// raster of `cell` over the set's extent.
    fn area_by_scan(set: &PreparedSet, radius_m: f64, cell: f64) -> f64 {
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for p in &set.points {
            lo = [lo[0].min(p.x), lo[1].min(p.y)];
            hi = [hi[0].max(p.x), hi[1].max(p.y)];
        }
        let n = [
            ((hi[0] - lo[0] + 2.0 * radius_m) / cell).ceil() as usize + 1,
            ((hi[1] - lo[1] + 2.0 * radius_m) / cell).ceil() as usize + 1,
        ];
        let mut count = 0usize;
        for iy in 0..n[1] {
            for ix in 0..n[0] {
                let x = lo[0] - radius_m + (ix as f64 + 0.5) * cell;
                let y = lo[1] - radius_m + (iy as f64 + 0.5) * cell;
                if set.points.iter().any(|p| (x - p.x).powi(2) + (y - p.y).powi(2) <= radius_m * radius_m) {
                    count += 1;
                }
            }
        }
        count as f64 * cell * cell
    }

    #[test]
    fn the_support_area_is_the_cell_scan_s_and_near_the_discs_area() {
        use rand::{Rng, SeedableRng};

        use crate::class::Class;
        use crate::object::{Object, ObjectSet};
        let pole = Class::from_name("pole").unwrap();
        let set = |pts: &[[f64; 2]]| {
            let objects =
                pts.iter().map(|p| Object { position_m: [p[0] as f32, p[1] as f32, 0.0], class: pole }).collect();
            PreparedSet::new(&ObjectSet::new(objects))
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (radius, cell) = (4.0, 0.5);
        // A small cloud with overlapping discs: the scan's area to the cell.
        let few: Vec<[f64; 2]> = (0..40).map(|_| [rng.random_range(-7.3..52.7), rng.random_range(3.1..28.1)]).collect();
        let prepared = set(&few);
        assert_eq!(support_area_m2(&prepared, radius, cell), area_by_scan(&prepared, radius, cell));
        // A region of hundreds gets a coarser raster, its area within 2 %.
        let many: Vec<[f64; 2]> =
            (0..600).map(|_| [rng.random_range(0.0..400.0), rng.random_range(0.0..300.0)]).collect();
        let prepared = set(&many);
        let (coarse, fine) = (support_area_m2(&prepared, radius, cell), area_by_scan(&prepared, radius, cell));
        assert!((coarse - fine).abs() < 0.02 * fine, "{coarse} vs {fine}");
        let lone = support_area_m2(&set(&[[3.3, -1.7]]), radius, cell);
        let disc = std::f64::consts::PI * radius * radius;
        assert!((lone - disc).abs() < 0.05 * disc, "{lone} vs {disc}");
    }
}
