//! RANSAC over correspondences (Fischler & Bolles 1981): minimal 3-point
//! samples, a seeded RNG (same seed, same answer), early termination by the
//! usual bound N = log(1 − p) / log(1 − w³), an iteration cap, and a final
//! weighted-SVD refit on the inliers.

use nalgebra::Point3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::kabsch::{kabsch_level, kabsch_planar_weighted, kabsch_weighted};
use super::matcher::Correspondence;
use super::prepared::PreparedSet;
use crate::object::Pose;

/// Parameters of [`estimate_pose_ransac`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacParams {
    /// A correspondence is an inlier when its residual is below this, metres.
    pub inlier_tol_m: f64,
    /// Hard cap on iterations.
    pub max_iterations: usize,
    /// Probability of drawing one all-inlier sample, for early termination.
    pub confidence: f64,
}

impl Default for RansacParams {
    fn default() -> Self {
        RansacParams { inlier_tol_m: 0.8, max_iterations: 500, confidence: 0.999 }
    }
}

/// RANSAC's answer.
#[derive(Debug, Clone)]
pub struct RansacResult {
    /// `t_map_from_query`.
    pub pose: Pose,
    /// Indices into the correspondences that are inliers.
    pub inliers: Vec<usize>,
    /// Iterations run.
    pub iterations: usize,
}

/// Robustly fits `t_map_from_query` to `corr`; `None` with fewer than 3.
/// With `level_max_tilt_deg` (a level sensor), samples are fitted in 4 DoF
/// and the refit falls back to 4 DoF when tilted beyond it.
pub fn estimate_pose_ransac(
    query: &PreparedSet,
    map: &PreparedSet,
    corr: &[Correspondence],
    params: &RansacParams,
    level_max_tilt_deg: Option<f64>,
    seed: u64,
) -> Option<RansacResult> {
    let n = corr.len();
    if n < 3 {
        return None;
    }
    let q = |c: &Correspondence| query.points[c.query as usize];
    let m = |c: &Correspondence| map.points[c.map as usize];
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let tol2 = params.inlier_tol_m * params.inlier_tol_m;
    let mut best: Option<(usize, f64, Pose)> = None;
    let mut needed = params.max_iterations;
    let mut it = 0;
    while it < needed.min(params.max_iterations) {
        it += 1;
        let a = rng.random_range(0..n);
        let b = rng.random_range(0..n);
        let c = rng.random_range(0..n);
        if a == b || b == c || a == c {
            continue;
        }
        let s = [&corr[a], &corr[b], &corr[c]];
        // Cheap rejection: a rigid motion keeps the sample's side lengths.
        let rigid = (0..3).all(|k| {
            let (u, v) = (s[k], s[(k + 1) % 3]);
            ((q(u) - q(v)).norm() - (m(u) - m(v)).norm()).abs() < 2.0 * params.inlier_tol_m
        });
        if !rigid {
            continue;
        }
        let sample: Vec<(Point3<f64>, Point3<f64>, f64)> = s.iter().map(|c| (q(c), m(c), 1.0)).collect();
        let sample_pose =
            if level_max_tilt_deg.is_some() { kabsch_planar_weighted(&sample) } else { kabsch_weighted(&sample) };
        let Some(pose) = sample_pose else {
            continue;
        };
        let (mut count, mut cost) = (0usize, 0.0);
        for c in corr {
            let r2 = (pose * q(c) - m(c)).norm_squared();
            if r2 < tol2 {
                count += 1;
                cost += r2;
            }
        }
        if best.as_ref().is_none_or(|(bc, bcost, _)| count > *bc || (count == *bc && cost < *bcost)) {
            best = Some((count, cost, pose));
            let w = count as f64 / n as f64;
            let p_fail = 1.0 - w.powi(3);
            if p_fail <= f64::EPSILON {
                needed = it;
            } else {
                needed = ((1.0 - params.confidence).ln() / p_fail.ln()).ceil() as usize;
            }
        }
    }
    let (_, _, pose) = best?;
    let inliers: Vec<usize> = (0..n).filter(|&i| (pose * q(&corr[i]) - m(&corr[i])).norm_squared() < tol2).collect();
    let refit: Vec<_> = inliers.iter().map(|&i| (q(&corr[i]), m(&corr[i]), f64::from(corr[i].score))).collect();
    let refit_pose = match level_max_tilt_deg {
        Some(max_tilt_deg) => kabsch_level(&refit, max_tilt_deg),
        None => kabsch_weighted(&refit),
    };
    let pose = refit_pose.unwrap_or(pose);
    Some(RansacResult { pose, inliers, iterations: it })
}
