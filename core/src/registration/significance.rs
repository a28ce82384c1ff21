//! Is an answer's support more than chance? An a-contrario test (the number
//! of false alarms of Desolneux, Moisan & Morel) that weighs the residuals
//! as AC-RANSAC / ORSA do (Moisan & Stival 2004; Moisan, Moulon & Monasse
//! 2012), with a null model of streets as they are: objects along kerbs,
//! cars in rows (issue 31), and what lasts deciding (issue 30).
//!
//! **Null hypothesis**: the query's objects fall on the map at a pose that
//! is not the vehicle's. Objects lie along streets, so a wrong pose that
//! aligns the street still puts query objects where map objects can be: the
//! area a query object can land in is the map's *support* A — the union of
//! discs of `support_radius_m` around every map object.
//!
//! **Units of evidence.** One object is one unit, except the vehicles of a
//! row: vehicles closer than `row_link_m` (12 m, two parking bays of 5–6 m,
//! so one empty bay does not split a row) to each other, chained, are one
//! unit — a row re-parked a slot along aligns with itself, its cars agree
//! by chance *together* (measured on kitti00 with every row re-parked one or
//! two bays along: 7 of 272 single-scan answers wrong with cars counted one
//! by one, none with rows).
//!
//! **Chance of a unit within a radius.** For each inlier, its planar
//! residual d (the query codec's step, `residual_floor_m` = 3 cm, as the
//! floor) as a fraction s = d / R of its inlier radius R = `inlier_base_m` +
//! its class's σ. A unit is within scale s by chance with probability
//! p_u(s) = min(1, s · Σᵢ mᵢ·π·Rᵢ²/A) (mᵢ map objects of member i's class;
//! the union bound over a row's members). At s = 1 this is the chance the
//! count test used; it grows as s, not s²: objects stand along kerb lines,
//! and a pose that aligns a street puts them on the map's lines, so only the
//! residual *along* the line is left to chance (with s², a 30 m window of
//! eight poles and trunks off the map was localised 30 m away, 16° rotated
//! onto another street, at log₁₀ NFA −2.7; measured on kitti00).
//!
//! **The test.** A pose needs two correspondences (x, y, yaw), so the two
//! units of largest chance are set aside as the fit's. For each k, the
//! radius is the k-th smallest unit scale s₍ₖ₎ and the tail P(X ≥ k − 2) is
//! over the other units, X a sum of independent Bernoulli(p_u(s₍ₖ₎)). The
//! number of tests is the poses the search could have produced — C(N, 2)
//! over its N candidate correspondences (those a fix's ring admits), plus
//! every pose earlier stages of a widening search tried
//! ([`super::FixGate::earlier_tests`]) — times the radius choices (one per
//! unit beyond the fit's two, as ORSA counts them). NFA = tests · min_k
//! tail; the answer is significant when log₁₀ NFA ≤ `max_log10_nfa` = 0,
//! ε = 1, the a-contrario convention (at most one detection expected by
//! chance in the whole search of one query): a rule, not a fit. Where the
//! query has lasting and other units, the lasting units are also tested on
//! their own (their own tail and radius choices) and the smaller NFA of the
//! two counts twice (ε split between two tests, Bonferroni): re-parked cars
//! that explain nothing must not drown the poles that do.
//!
//! **What lasts decides** (in [`super::register_gated`]): the query's
//! lasting objects are also matched on their own, so a pose they support is
//! among those refined however many vehicles crowd the search; a different
//! pose that three or more lasting units support at least as well as the
//! best ([`Significance::lasting_log10_p`]) refuses the answer — its lead
//! would be the vehicles', which move; an answer must be significant by its
//! residuals *and* by its count (residual power must not turn structure the
//! independence model misses into evidence); and the vehicles of a pose
//! that something lasting supports count one by one as well
//! ([`StreetTest`]: the smaller NFA of the two nulls, counted twice).
//! Poses are ranked by support in units (a row of vehicles one),
//! then in objects, not by NFA: ranked by NFA, a lasting hypothesis on
//! regularly planted trees won 16 m along the street over the truth
//! (bench-city, kitti00 frame 3633, honest fix); ranked by objects, a row
//! re-parked along itself outranked the poles that stayed. A pose that
//! explains more objects than the best, in three units or more, makes the
//! answer ambiguous: each leads on one measure.
//!
//! The other bounds stay as chosen on the training side of the
//! place-disjoint split (issue 12's note): at least 4 inliers, a rival pose
//! is ambiguous from 0.8 of the best's support when it is significant
//! itself, and 2σ of the heading ≤ 2° (`UncertaintyParams`).

use serde::{Deserialize, Serialize};

use super::gate::{range_m, FixGate};
use super::prepared::PreparedSet;
use crate::class::Permanence;
use crate::object::Pose;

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
    /// Vehicles closer than this to each other (planar, chained) are one row:
    /// one piece of evidence, metres. Two parking slots (a street bay is
    /// 5–6 m long: a car and its gap), so a row with one empty slot stays one.
    pub row_link_m: f64,
    /// Residuals below this are no finer evidence, metres: the vehicles'
    /// codec step ([`crate::codec::CompactParams::query`], 3 cm planar).
    pub residual_floor_m: f64,
}

impl Default for SignificanceParams {
    fn default() -> Self {
        SignificanceParams {
            support_radius_m: 4.0,
            support_cell_m: 0.5,
            max_log10_nfa: 0.0,
            min_inliers: 4,
            rival_ratio: 0.8,
            row_link_m: 12.0,
            residual_floor_m: 0.03,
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
            && positive(self.residual_floor_m)
            && self.row_link_m.is_finite()
            && self.row_link_m >= 0.0
            && self.min_inliers >= 3;
        if !ok {
            return Err(
                "significance: support_radius_m, support_cell_m and residual_floor_m must be > 0, row_link_m ≥ 0, rival_ratio in [0, 1], min_inliers ≥ 3"
                    .into(),
            );
        }
        Ok(())
    }
}

/// Fewest units the test can call significant: the fit takes two (x, y,
/// yaw), so below three nothing is left to check it (the NFA is ∞).
pub const MIN_UNITS: usize = 3;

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
    // On the stack for the counts a query has (the test runs per k and per
    // pose: an allocation each adds up).
    let mut on_stack = [0.0f64; 64];
    let mut on_heap = Vec::new();
    let dist: &mut [f64] = if k <= on_stack.len() {
        &mut on_stack[..k]
    } else {
        on_heap.resize(k, 0.0);
        &mut on_heap
    };
    dist[0] = 1.0;
    let mut reached = 0.0f64;
    for (t, &pi) in p.iter().enumerate() {
        reached += dist[k - 1] * pi;
        // After t units at most t successes: dist[j > t] is still 0, and
        // stays 0 where dist[j − 1] is too, so only j ≤ t + 1 can change.
        for j in (1..k.min(t + 2)).rev() {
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

/// The null model of one registration (a query set on a map set): for each
/// piece of evidence a query offers, its chance of landing near a same-class
/// map object at a pose that is not the vehicle's, and how many poses the
/// search could have tried. Built once, it judges any pose's residuals (the
/// best pose's and its rivals').
///
/// A piece of evidence (a *unit*) is one object, except that the vehicles of
/// one row are one unit together: a row shifted by a parking slot aligns
/// with itself, so its cars agree by chance together, not one by one
/// (vehicles closer than `row_link_m` to each other, planar, chained). A
/// unit's chance within a radius scale s (each member's radius s·Rᵢ, Rᵢ =
/// the inlier radius `inlier_base_m` + its σ) is bounded by the union over
/// its members: p_u(s) = min(1, s·Σᵢ mᵢ·π·Rᵢ² / A_support) — linear in s,
/// not s²: objects stand along kerbs, and a wrong pose that aligns a street
/// puts the query's objects on the map's lines, where only the residual
/// along the line is left to chance.
pub struct ChanceModel {
    /// Per query object whose class the map has: its unit; `None` otherwise.
    unit_of: Vec<Option<u32>>,
    /// Per query object: its full inlier radius Rᵢ, metres.
    radius_m: Vec<f64>,
    /// Per unit: Σ mᵢ·π·Rᵢ²/A, its chance at the full radius before the cap.
    weight: Vec<f64>,
    /// Per unit: whether it lasts ([`Permanence::Lasting`]).
    lasting: Vec<bool>,
    /// Units in the tail: all but the two of largest weight (the fit's two
    /// correspondences, conservatively the likeliest units).
    tail_units: Vec<u32>,
    /// log₁₀ of the number of two-correspondence poses times the radius choices.
    log10_tests: f64,
    /// The lasting units, largest weight first.
    lasting_units: Vec<u32>,
    /// log₁₀ tests of the lasting units tested on their own, where the query
    /// has both lasting and other units (`None` otherwise: one test).
    lasting_log10_tests: Option<f64>,
    /// Residuals below this are no finer evidence (the query codec's step), metres.
    floor_m: f64,
}

/// What decided a pose's significance: the NFA at the radius scale that
/// minimises it, and the number of units within it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Significance {
    /// log₁₀ of the number of false alarms (∞ below three units).
    pub log10_nfa: f64,
    /// Units (objects, a row of vehicles as one) within the chosen radius.
    pub units: usize,
    /// The chosen radius as a fraction of each object's inlier radius (0–1].
    pub radius_scale: f64,
    /// How well what lasts supports the pose: log₁₀ of the chance of its
    /// lasting units' residuals (the least over k of P(at least k of the
    /// lasting units within the k-th residual)); 0 without a lasting inlier.
    /// A score to compare poses of one query by, not a significance.
    pub lasting_log10_p: f64,
    /// Lasting units within their inlier radius.
    pub lasting_units: usize,
    /// Units within their inlier radius (the count the residuals refine).
    pub inlier_units: usize,
}

impl Significance {
    /// No support at all.
    pub const NONE: Significance = Significance {
        log10_nfa: f64::INFINITY,
        units: 0,
        radius_scale: 1.0,
        lasting_log10_p: 0.0,
        lasting_units: 0,
        inlier_units: 0,
    };
}

/// A unit's chance within `scale` of its inlier radius, from its chance at
/// the full radius (see [`ChanceModel`]).
fn chance(weight: f64, scale: f64) -> f64 {
    (scale * weight).min(1.0)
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
        let area = map.support_area_m2(params.support_radius_m, params.support_cell_m).max(1.0);
        let n = query.len();
        let radius_m: Vec<f64> = query.sigma_m.iter().map(|s| inlier_base_m + s).collect();
        let candidate: Vec<bool> = query.classes.iter().map(|c| !map.of_class(*c).is_empty()).collect();
        // Rows: vehicles chained within `row_link_m` (union-find).
        let mut parent: Vec<usize> = (0..n).collect();
        fn root(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        let link2 = params.row_link_m * params.row_link_m;
        let vehicles: Vec<usize> = (0..n).filter(|&i| candidate[i] && query.classes[i].is_vehicle()).collect();
        for (a, &i) in vehicles.iter().enumerate() {
            for &j in &vehicles[a + 1..] {
                let (p, q) = (&query.points[i], &query.points[j]);
                if (p.x - q.x).powi(2) + (p.y - q.y).powi(2) <= link2 {
                    let (ri, rj) = (root(&mut parent, i), root(&mut parent, j));
                    parent[ri.max(rj)] = ri.min(rj);
                }
            }
        }
        let mut unit_of = vec![None; n];
        let mut weight: Vec<f64> = Vec::new();
        let mut lasting: Vec<bool> = Vec::new();
        let mut index_of_root = vec![u32::MAX; n];
        for i in 0..n {
            if !candidate[i] {
                continue;
            }
            let r = root(&mut parent, i);
            if index_of_root[r] == u32::MAX {
                index_of_root[r] = weight.len() as u32;
                weight.push(0.0);
                lasting.push(query.classes[i].permanence() == Permanence::Lasting);
            }
            let u = index_of_root[r];
            unit_of[i] = Some(u);
            let m = map.of_class(query.classes[i]).len() as f64;
            weight[u as usize] += m * std::f64::consts::PI * radius_m[i] * radius_m[i] / area;
        }
        let mut by_weight: Vec<u32> = (0..weight.len() as u32).collect();
        by_weight.sort_by(|a, b| weight[*b as usize].total_cmp(&weight[*a as usize]));
        let tail_units = by_weight.iter().skip(2).copied().collect();
        // ORSA's count of the radius choices: one per unit beyond the fit's two.
        let radius_choices = weight.len().saturating_sub(2).max(1) as f64;
        let lasting_units: Vec<u32> = by_weight.iter().copied().filter(|u| lasting[*u as usize]).collect();
        let lasting_log10_tests = (!lasting_units.is_empty() && lasting_units.len() < weight.len()).then(|| {
            let choices = lasting_units.len().saturating_sub(2).max(1) as f64;
            tests.max(1.0).log10() + choices.log10()
        });
        ChanceModel {
            unit_of,
            radius_m,
            weight,
            lasting,
            tail_units,
            log10_tests: tests.max(1.0).log10() + radius_choices.log10(),
            lasting_units,
            lasting_log10_tests,
            floor_m: params.residual_floor_m,
        }
    }

    /// The significance of a pose whose inliers are `residuals`: (query
    /// object, planar distance to its partner, metres), each within its
    /// inlier radius. For every k, the radius is the k-th smallest unit
    /// residual (scaled per object by its inlier radius) and the tail is
    /// P(at least k − 2 of the tail's units within it by chance); the NFA is
    /// the least over k, the radius choices counted among the tests
    /// (AC-RANSAC, Moisan, Moulon & Monasse 2012).
    pub fn assess(&self, residuals: impl IntoIterator<Item = (usize, f64)>) -> Significance {
        let mut unit_scale = vec![f64::INFINITY; self.weight.len()];
        for (i, d) in residuals {
            let Some(u) = self.unit_of.get(i).copied().flatten() else { continue };
            let s = (d.max(self.floor_m) / self.radius_m[i]).min(1.0);
            let slot = &mut unit_scale[u as usize];
            *slot = slot.min(s);
        }
        let lasting_scale: Vec<f64> =
            unit_scale.iter().zip(&self.lasting).map(|(s, l)| if *l { *s } else { f64::INFINITY }).collect();
        // How well what lasts supports the pose: the same least tail over k,
        // nothing given by a fit and no tests counted (a score, not a test).
        let lasting_log10_p = self.min_nfa(&lasting_scale, &self.lasting_units, 0.0, 0).0.min(0.0);
        let lasting_units = lasting_scale.iter().filter(|s| s.is_finite()).count();
        let all = self.min_nfa(&unit_scale, &self.tail_units, self.log10_tests, 2);
        let best = match self.lasting_log10_tests {
            // What lasts is tested on its own as well (the same search, the
            // lasting units only, ε split between the two tests): re-parked
            // cars that explain nothing must not drown the poles that do.
            Some(log10_tests) => {
                let tail = self.lasting_units.get(2..).unwrap_or(&[]);
                let own = self.min_nfa(&lasting_scale, tail, log10_tests, 2);
                let (nfa, k, s) = if own.0 < all.0 { own } else { all };
                (nfa + 2f64.log10(), k, s)
            }
            None => all,
        };
        let inlier_units = unit_scale.iter().filter(|s| s.is_finite()).count();
        Significance {
            log10_nfa: best.0,
            units: if best.0.is_finite() { best.1 } else { inlier_units },
            radius_scale: best.2,
            lasting_log10_p,
            lasting_units,
            inlier_units,
        }
    }

    /// The least NFA over k of the units with a finite scale in
    /// `unit_scale`, `given` of them by the fit and the tail over `tail`:
    /// (log₁₀ NFA, k, radius scale); ∞ with `given` units or fewer.
    fn min_nfa(&self, unit_scale: &[f64], tail: &[u32], log10_tests: f64, given: usize) -> (f64, usize, f64) {
        let mut scales: Vec<f64> = unit_scale.iter().copied().filter(|s| s.is_finite()).collect();
        scales.sort_by(f64::total_cmp);
        let mut best = (f64::INFINITY, scales.len(), 1.0);
        let mut p = Vec::with_capacity(tail.len());
        for k in given + 1..=scales.len() {
            // The largest k of a tie: the same radius, more units.
            if k < scales.len() && scales[k] == scales[k - 1] {
                continue;
            }
            let s = scales[k - 1];
            p.clear();
            p.extend(tail.iter().map(|&u| chance(self.weight[u as usize], s)));
            let nfa = log10_tests + log10_tail(&p, k - given);
            if nfa < best.0 {
                best = (nfa, k, s);
            }
        }
        best
    }
    /// The significance of a pose with `inliers` units all at the full
    /// radius: the count alone, no residuals.
    pub fn count_log10_nfa(&self, inliers: usize) -> f64 {
        if inliers < MIN_UNITS || self.weight.len() < MIN_UNITS {
            return f64::INFINITY;
        }
        let p: Vec<f64> = self.tail_units.iter().map(|&u| chance(self.weight[u as usize], 1.0)).collect();
        self.log10_tests + log10_tail(&p, inliers - 2)
    }
}

/// Fewest lasting inliers at which a pose's vehicles count one by one: at a
/// pose that something lasting supports, a row of cars is no longer the
/// only thing that aligns (issue 30: "vehicles add support only where the
/// lasting ones agree"; one is the least agreement there is).
pub const LASTING_FOR_SINGLE_VEHICLES: usize = 1;

/// The test an answer passes: by its residuals *and* by its count (the
/// residuals' power must not turn structure the independence model misses
/// into evidence: an 80 m lying fix put a 180° alias 72 m from the truth at
/// log₁₀ NFA −0.7 by residuals alone, kitti00 frame 3652, seed 2), under
/// the null of rows — and, where at least
/// [`LASTING_FOR_SINGLE_VEHICLES`] lasting units agree with the pose, under
/// the null of vehicles one by one too, the smaller NFA counted twice (ε
/// split between the two nulls, Bonferroni). Where nothing lasting agrees,
/// a row stays one unit: a row re-parked along itself aligns with itself.
pub struct StreetTest {
    rows: ChanceModel,
    singles: ChanceModel,
}

impl StreetTest {
    /// The test of `query` on `map` (see [`ChanceModel::new`]).
    pub fn new(
        query: &PreparedSet,
        map: &PreparedSet,
        inlier_base_m: f64,
        params: &SignificanceParams,
        tests: f64,
    ) -> StreetTest {
        let singles = SignificanceParams { row_link_m: 0.0, ..params.clone() };
        StreetTest {
            rows: ChanceModel::new(query, map, inlier_base_m, params, tests),
            singles: ChanceModel::new(query, map, inlier_base_m, &singles, tests),
        }
    }

    /// The significance of a pose whose inliers are `residuals` (as
    /// [`ChanceModel::assess`] takes them); units, lasting support and the
    /// ranking's `inlier_units` are the rows' (a row one).
    pub fn assess(&self, residuals: &[(usize, f64)]) -> Significance {
        let judged = |m: &ChanceModel| {
            let mut sig = m.assess(residuals.iter().copied());
            sig.log10_nfa = sig.log10_nfa.max(m.count_log10_nfa(sig.inlier_units));
            sig
        };
        let mut sig = judged(&self.rows);
        if sig.lasting_units >= LASTING_FOR_SINGLE_VEHICLES {
            let one_by_one = judged(&self.singles);
            if one_by_one.log10_nfa < sig.log10_nfa {
                sig.units = one_by_one.units;
                sig.radius_scale = one_by_one.radius_scale;
            }
            sig.log10_nfa = sig.log10_nfa.min(one_by_one.log10_nfa) + 2f64.log10();
        }
        sig
    }
}

/// The inliers of `query` under `pose` as [`ChanceModel::assess`] takes them:
/// (query object, planar distance to its same-class partner within the
/// inlier radius — the 3-D nearest, as [`super::inliers_of`] finds it).
pub fn residuals_of(query: &PreparedSet, map: &PreparedSet, pose: &Pose, base_m: f64) -> Vec<(usize, f64)> {
    super::icp::indexed_inliers_of(query, map, pose, base_m)
        .map(|(i, (_, moved, partner))| (i, (moved.x - partner.x).hypot(moved.y - partner.y)))
        .collect()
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

    #[test]
    fn the_tail_skips_only_counts_that_cannot_be_reached_yet() {
        // P(X ≥ k) by the full recursion: every count updated at every unit,
        // from a copy of the last unit's.
        fn full(p: &[f64], k: usize) -> f64 {
            let mut dist = vec![0.0f64; k];
            dist[0] = 1.0;
            let mut at_least_k = 0.0f64;
            for &pi in p {
                at_least_k += dist[k - 1] * pi;
                let last = dist.clone();
                dist[0] = last[0] * (1.0 - pi);
                for j in 1..k {
                    dist[j] = last[j] * (1.0 - pi) + last[j - 1] * pi;
                }
            }
            at_least_k
        }
        // Chances spread over decades, counts past the stack's 64 included.
        let p: Vec<f64> = (0..90).map(|i| ((i as f64 * 0.618).fract() * 0.3 + 1e-4).min(1.0)).collect();
        for n in [1, 2, 5, 17, 64, 65, 90] {
            for k in 1..=n {
                assert_eq!(log10_tail(&p[..n], k).to_bits(), full(&p[..n], k).log10().to_bits(), "n {n} k {k}");
            }
        }
    }

    use crate::class::Class;
    use crate::object::{Object, ObjectSet};

    fn prepared(objects: &[([f64; 2], &str)]) -> PreparedSet {
        let objects = objects
            .iter()
            .map(|(p, c)| Object { position_m: [p[0] as f32, p[1] as f32, 0.0], class: Class::from_name(c).unwrap() })
            .collect();
        PreparedSet::new(&ObjectSet::new(objects))
    }

    /// 40 poles scattered over 100 m × 100 m, and a query of 10 poles.
    fn scattered() -> (PreparedSet, PreparedSet) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let map: Vec<([f64; 2], &str)> =
            (0..40).map(|_| ([rng.random_range(0.0..100.0), rng.random_range(0.0..100.0)], "pole")).collect();
        let query: Vec<([f64; 2], &str)> = (0..10).map(|i| ([f64::from(i) * 3.0, 1.0], "pole")).collect();
        (prepared(&query), prepared(&map))
    }

    #[test]
    fn spread_residuals_are_chance_and_tight_ones_with_the_same_count_are_not() {
        let (query, map) = scattered();
        let params = SignificanceParams::default();
        let chance = ChanceModel::new(&query, &map, 0.3, &params, 1e6);
        // Six inliers each (the same k), all but at the inlier radius (0.45 m
        // for a pole) or within centimetres.
        let spread = chance.assess((0..6).map(|i| (i, 0.44)));
        let tight = chance.assess((0..6).map(|i| (i, 0.03)));
        assert_eq!((spread.units, tight.units), (6, 6));
        assert!(spread.log10_nfa > params.max_log10_nfa, "spread: {spread:?}");
        assert!(tight.log10_nfa <= params.max_log10_nfa, "tight: {tight:?}");
        // The radius chosen is the residuals' own.
        assert!((tight.radius_scale - 0.03 / 0.45).abs() < 1e-9);
    }

    #[test]
    fn the_tests_counted_include_the_radius_choices() {
        let (query, map) = scattered();
        let params = SignificanceParams::default();
        let tests = 1e5;
        let chance = ChanceModel::new(&query, &map, 0.3, &params, tests);
        let sig = chance.assess((0..6).map(|i| (i, 0.2)));
        // Every unit at the same scale: the NFA is that of k = 6, with the
        // ten units' eight radius choices among the tests.
        let area = support_area_m2(&map, params.support_radius_m, params.support_cell_m);
        let p = 40.0 * std::f64::consts::PI * 0.45f64.powi(2) / area * (0.2 / 0.45);
        let expected = tests.log10() + 8f64.log10() + log10_tail(&[p; 8], 4);
        assert!((sig.log10_nfa - expected).abs() < 1e-9, "{} vs {expected}", sig.log10_nfa);
    }

    /// Six parked cars 6 m apart and three poles, on a map with 30 more cars.
    fn row_and_poles() -> (PreparedSet, PreparedSet) {
        let mut query: Vec<([f64; 2], &str)> = (0..6).map(|i| ([f64::from(i) * 6.0, 4.0], "car")).collect();
        query.extend([([3.0, -5.0], "pole"), ([17.0, -5.0], "pole"), ([29.0, -6.0], "pole")]);
        let mut map = query.clone();
        map.extend((0..30).map(|i| ([f64::from(i) * 6.0 + 40.0, 4.0], "car")));
        let (query, map) = (prepared(&query), prepared(&map));
        (query, map)
    }

    #[test]
    fn a_row_of_cars_is_one_piece_of_evidence() {
        // Six parked cars 6 m apart and three poles; a pose that aligns the
        // whole row and nothing else.
        let (query, map) = row_and_poles();
        let row_aligned = (0..6).map(|i| (i, 0.05));
        let rows = ChanceModel::new(&query, &map, 0.3, &SignificanceParams::default(), 1e3);
        let sig = rows.assess(row_aligned.clone());
        assert_eq!(sig.units, 1);
        assert!(sig.log10_nfa.is_infinite(), "a row alone decides nothing: {sig:?}");
        assert_eq!(sig.lasting_units, 0);
        // Counted car by car, the same row would be overwhelming.
        let one_by_one = SignificanceParams { row_link_m: 0.0, ..SignificanceParams::default() };
        let cars = ChanceModel::new(&query, &map, 0.3, &one_by_one, 1e3).assess(row_aligned);
        assert!(cars.log10_nfa < -3.0, "{cars:?}");
        // The poles agreeing as well make it an answer, and they last.
        let all = rows.assess((0..9).map(|i| (i, 0.05)));
        assert!(all.log10_nfa <= 0.0 && all.lasting_units == 3, "{all:?}");
    }

    #[test]
    fn vehicles_count_one_by_one_only_where_something_lasting_agrees() {
        let (query, map) = row_and_poles();
        let test = StreetTest::new(&query, &map, 0.3, &SignificanceParams::default(), 1e3);
        // The row alone (a row re-parked along itself): one unit, nothing decided.
        let row: Vec<(usize, f64)> = (0..6).map(|i| (i, 0.05)).collect();
        assert!(test.assess(&row).log10_nfa.is_infinite(), "{:?}", test.assess(&row));
        // One pole agreeing: the cars count one by one (and the test twice).
        let mut with_pole = row.clone();
        with_pole.push((6, 0.05));
        let sig = test.assess(&with_pole);
        assert!(sig.log10_nfa <= 0.0 && sig.units == 7 && sig.inlier_units == 2, "{sig:?}");
        let rows = ChanceModel::new(&query, &map, 0.3, &SignificanceParams::default(), 1e3);
        let singles = SignificanceParams { row_link_m: 0.0, ..SignificanceParams::default() };
        let singles = ChanceModel::new(&query, &map, 0.3, &singles, 1e3);
        let by_singles = singles.assess(with_pole.iter().copied());
        let by_count = singles.count_log10_nfa(by_singles.inlier_units);
        let expected = by_singles.log10_nfa.max(by_count) + 2f64.log10();
        assert!((sig.log10_nfa - expected).abs() < 1e-9, "{} vs {expected}", sig.log10_nfa);
        assert!(rows.assess(with_pole.iter().copied()).log10_nfa.is_infinite(), "as a row: two units");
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
