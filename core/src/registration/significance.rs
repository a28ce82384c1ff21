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
//! correspondences: N_tests = C(Σ_c n_c·m_c, 2). NFA = N_tests · P; the
//! answer is significant when log₁₀ NFA ≤ `max_log10_nfa`.
//!
//! Chosen on the **training side** of the place-disjoint split only
//! (train/split/*_train.csv, kitti00 revisits, 2–10 m and 10–20 m pairs,
//! kitti07 revisits; random yaw, geometric matcher): the most permissive
//! setting with no wrong answer there — `max_log10_nfa` 2.5, at least 4
//! inliers, a rival pose is ambiguous from 0.8 of the best's support when it
//! is significant itself, and 2σ of the heading ≤ 2° (`UncertaintyParams`).
//! The test side was measured only after the choice (issue 12's note).

use serde::{Deserialize, Serialize};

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
            max_log10_nfa: 2.5,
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
    // Bounded work: a hostile map spread over kilometres gets coarser cells.
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]) + 2.0 * radius_m;
    let cell = cell_m.max(span / 512.0);
    let (nx, ny) = (
        ((hi[0] - lo[0] + 2.0 * radius_m) / cell).ceil() as usize + 1,
        ((hi[1] - lo[1] + 2.0 * radius_m) / cell).ceil() as usize + 1,
    );
    let mut covered = vec![false; nx * ny];
    let r_cells = (radius_m / cell).ceil() as i64;
    let r2 = radius_m * radius_m;
    for p in &map.points {
        let (cx, cy) = (((p.x - lo[0] + radius_m) / cell) as i64, ((p.y - lo[1] + radius_m) / cell) as i64);
        for dy in -r_cells..=r_cells {
            for dx in -r_cells..=r_cells {
                let (ix, iy) = (cx + dx, cy + dy);
                if ix < 0 || iy < 0 || ix >= nx as i64 || iy >= ny as i64 {
                    continue;
                }
                let x = lo[0] - radius_m + (ix as f64 + 0.5) * cell;
                let y = lo[1] - radius_m + (iy as f64 + 0.5) * cell;
                if (x - p.x).powi(2) + (y - p.y).powi(2) <= r2 {
                    covered[iy as usize * nx + ix as usize] = true;
                }
            }
        }
    }
    covered.iter().filter(|c| **c).count() as f64 * cell * cell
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
    /// the object's σ (as [`super::count_inliers`] does).
    pub fn new(query: &PreparedSet, map: &PreparedSet, inlier_base_m: f64, params: &SignificanceParams) -> ChanceModel {
        let area = support_area_m2(map, params.support_radius_m, params.support_cell_m).max(1.0);
        let mut p_sorted: Vec<f64> = Vec::with_capacity(query.len());
        let mut candidates = 0f64;
        for (class, members) in map.classes_with_members() {
            let m = members.len() as f64;
            for (c, sigma) in query.classes.iter().zip(&query.sigma_m) {
                if *c == class {
                    let r = inlier_base_m + sigma;
                    p_sorted.push((m * std::f64::consts::PI * r * r / area).min(1.0));
                    candidates += m;
                }
            }
        }
        p_sorted.sort_by(|a, b| b.total_cmp(a));
        let log10_tests = (candidates * (candidates - 1.0) / 2.0).max(1.0).log10();
        ChanceModel { p_sorted, log10_tests }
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
}
