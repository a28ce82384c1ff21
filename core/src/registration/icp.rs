//! Class-aware ICP on object centroids (Besl & McKay 1992, point-to-point):
//! each query object pairs with the nearest map object *of its class*
//! (within the stage's gate, from the set's grid), residuals above the stage's gate are dropped
//! (trimming), the rest are weighted by class reliability and a Cauchy kernel,
//! and the gate shrinks stage by stage (coarse to fine). A planar mode solves
//! 4 DoF (yaw, x, y, z) for ground vehicles whose roll/pitch the centroids
//! cannot resolve.

use nalgebra::{Matrix6, Point3, Vector3};
use serde::{Deserialize, Serialize};

use super::kabsch::{kabsch_planar_weighted, kabsch_weighted};
use super::prepared::PreparedSet;
use super::uncertainty::Inlier;
use crate::class::Class;
use crate::object::Pose;

/// Parameters of [`refine_icp`].
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IcpParams {
    /// Correspondence gates of the successive stages, metres.
    pub gates_m: Vec<f64>,
    /// Iterations per stage at most.
    pub max_iterations_per_stage: usize,
    /// A stage ends when an update moves less than this, metres…
    pub translation_eps_m: f64,
    /// …and turns less than this, radians.
    pub rotation_eps_rad: f64,
    /// Degrees of freedom solved.
    pub mode: IcpMode,
    /// In [`IcpMode::Auto`], the fewest last-gate correspondences for the 6-DoF polish.
    pub full_dof_min_correspondences: usize,
    /// An object of centroid σ weighs `(reference_sigma_m / σ)²`: 1 for the
    /// most compact classes (poles, trunks, signs), less for large structures.
    pub reference_sigma_m: f64,
    /// Scale of the Cauchy kernel as a fraction of the stage's gate: a
    /// residual of `cauchy_scale_of_gate · gate` weighs ½.
    pub cauchy_scale_of_gate: f64,
}

/// Which degrees of freedom ICP solves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IcpMode {
    /// All six at every stage.
    Full,
    /// Yaw and x, y, z only (roll and pitch kept from the initial pose).
    Planar,
    /// Planar stages, then a 6-DoF polish at the last gate when enough
    /// correspondences pin roll and pitch (few objects overfit them).
    Auto,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            gates_m: vec![2.0, 1.0, 0.5],
            max_iterations_per_stage: 20,
            translation_eps_m: 1e-4,
            rotation_eps_rad: 1e-5,
            mode: IcpMode::Auto,
            full_dof_min_correspondences: 16,
            reference_sigma_m: 0.15,
            cauchy_scale_of_gate: 0.5,
        }
    }
}

/// How much an object's centroid is trusted in ICP: compact objects pin the
/// pose; large structures' centroids shift with the viewpoint.
fn weight_of_sigma(sigma_m: f64, params: &IcpParams) -> f64 {
    (params.reference_sigma_m / sigma_m).powi(2)
}

/// ICP's answer.
#[derive(Debug, Clone)]
pub struct IcpResult {
    /// Refined `t_map_from_query`.
    pub pose: Pose,
    /// Iterations run over all stages.
    pub iterations: usize,
    /// Whether the last stage stopped because an update fell below the
    /// `*_eps` thresholds (not at its iteration cap or for want of pairs).
    pub converged: bool,
    /// Correspondences within the last gate.
    pub correspondences: usize,
    /// Weighted RMS residual of those, metres.
    pub rmse_m: f64,
    /// 6×6 covariance over (x, y, z, roll, pitch, yaw) of the small-angle
    /// perturbation, from the Gauss–Newton Hessian scaled by the residual
    /// variance; `None` when the problem is degenerate.
    pub covariance: Option<Matrix6<f64>>,
}

type Pairs = Vec<(Point3<f64>, Point3<f64>, f64)>;

/// What one query object's last look-up found: where the object stood, its
/// partner there, and how near any other same-class object could be.
#[derive(Debug, Clone, Copy)]
struct Found {
    at: Point3<f64>,
    partner: Option<usize>,
    others_beyond_m: f64,
}

/// A margin for rounding, metres (distances here carry errors of ~1e-13 m).
const MARGIN_M: f64 = 1e-9;

/// ICP's association of `query` with `map`: each query object's nearest
/// same-class map object, kept over the iterations. An iteration moves the
/// objects by millimetres, and an object that moved by s keeps its partner
/// while that partner is nearer than every other object's bound less s (the
/// triangle inequality): then the answer is the partner's distance alone,
/// the same answer a look-up gives (strictly nearest, so no tie to break);
/// else it looks up again.
struct Association<'a> {
    query: &'a PreparedSet,
    map: &'a PreparedSet,
    params: &'a IcpParams,
    /// Per query object: its last look-up.
    found: Vec<Option<Found>>,
}

impl<'a> Association<'a> {
    fn new(query: &'a PreparedSet, map: &'a PreparedSet, params: &'a IcpParams) -> Association<'a> {
        Association { query, map, params, found: vec![None; query.len()] }
    }

    /// The nearest object of `class` to `moved` within `gate_m` (as
    /// [`PreparedSet::nearest_of_class_within`]) for query object `i`.
    fn nearest(&mut self, i: usize, class: Class, moved: &Point3<f64>, gate_m: f64) -> Option<(usize, f64)> {
        if let Some(f) = self.found[i] {
            let shift = (moved - f.at).norm();
            let others_m = f.others_beyond_m - shift - MARGIN_M;
            match f.partner {
                Some(j) => {
                    let d = (self.map.points[j] - moved).norm_squared().sqrt();
                    if d < others_m {
                        return (d <= gate_m).then_some((j, d));
                    }
                }
                None if gate_m < others_m => return None,
                None => {}
            }
        }
        let (partner, others_beyond_m) = self.map.nearest_of_class_with_margin(class, moved, gate_m);
        self.found[i] = Some(Found { at: *moved, partner: partner.map(|(j, _)| j), others_beyond_m });
        partner
    }

    /// The pairs under `pose` within `gate_m`: (query object, its partner, weight).
    fn pairs(&mut self, pose: &Pose, gate_m: f64) -> Pairs {
        let mut pairs = Vec::with_capacity(self.query.len());
        self.pairs_into(&mut pairs, pose, gate_m);
        pairs
    }

    /// [`Association::pairs`] into `pairs` (cleared first): an iteration's buffer reused by the next.
    fn pairs_into(&mut self, pairs: &mut Pairs, pose: &Pose, gate_m: f64) {
        pairs.clear();
        let (query, params) = (self.query, self.params);
        for (i, ((p, c), sigma)) in query.points.iter().zip(&query.classes).zip(&query.sigma_m).enumerate() {
            let moved = pose * p;
            if let Some((j, d)) = self.nearest(i, *c, &moved, gate_m) {
                let robust = 1.0 / (1.0 + (d / (params.cauchy_scale_of_gate * gate_m)).powi(2));
                pairs.push((*p, self.map.points[j], weight_of_sigma(*sigma, params) * robust));
            }
        }
    }
}

/// Refines `initial` (`t_map_from_query`) on all objects.
pub fn refine_icp(query: &PreparedSet, map: &PreparedSet, initial: &Pose, params: &IcpParams) -> IcpResult {
    let mut pose = *initial;
    let mut iterations = 0;
    let mut converged = false;
    let planar = params.mode != IcpMode::Full;
    let mut association = Association::new(query, map, params);
    for &gate in &params.gates_m {
        let (n, c) = run_stage(&mut association, &mut pose, gate, planar);
        iterations += n;
        converged = c;
    }
    let last_gate = params.gates_m.last().copied().unwrap_or(IcpParams::default().gates_m[2]);
    if params.mode == IcpMode::Auto && association.pairs(&pose, last_gate).len() >= params.full_dof_min_correspondences
    {
        let (n, c) = run_stage(&mut association, &mut pose, last_gate, false);
        iterations += n;
        converged = c;
    }
    let pairs = association.pairs(&pose, last_gate);
    let wsum: f64 = pairs.iter().map(|p| p.2).sum();
    let sse: f64 = pairs.iter().map(|(q, m, w)| w * (pose * q - m).norm_squared()).sum();
    let rmse_m = if wsum > 0.0 { (sse / wsum).sqrt() } else { f64::NAN };
    IcpResult {
        pose,
        iterations,
        converged,
        correspondences: pairs.len(),
        rmse_m,
        covariance: covariance(&pairs, &pose),
    }
}

fn run_stage(association: &mut Association, pose: &mut Pose, gate: f64, planar: bool) -> (usize, bool) {
    let (params, n) = (association.params, association.query.len());
    let (mut pairs, mut levelled) = (Vec::with_capacity(n), Vec::with_capacity(n));
    for it in 1..=params.max_iterations_per_stage {
        association.pairs_into(&mut pairs, pose, gate);
        let next =
            if planar { kabsch_planar_planar_from(&pairs, pose, &mut levelled) } else { kabsch_weighted(&pairs) };
        let Some(next) = next else { return (it, false) };
        let delta = pose.inverse() * next;
        *pose = next;
        if delta.translation.vector.norm() < params.translation_eps_m
            && delta.rotation.angle() < params.rotation_eps_rad
        {
            return (it, true);
        }
    }
    (params.max_iterations_per_stage, false)
}

/// Planar update keeping the current roll/pitch: the query points are first
/// levelled by the current tilt (into `levelled`, a buffer), then a 4-DoF
/// fit finds yaw and translation.
fn kabsch_planar_planar_from(pairs: &Pairs, current: &Pose, levelled: &mut Pairs) -> Option<Pose> {
    let (roll, pitch, _) = current.rotation.euler_angles();
    let tilt = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
    levelled.clear();
    levelled.extend(pairs.iter().map(|(q, m, w)| (tilt * q, *m, *w)));
    let yaw_t = kabsch_planar_weighted(levelled)?;
    Some(yaw_t * Pose::from_parts(nalgebra::Translation3::identity(), tilt))
}

fn covariance(pairs: &Pairs, pose: &Pose) -> Option<Matrix6<f64>> {
    if pairs.len() < 4 {
        return None;
    }
    let mut h = Matrix6::zeros();
    let mut sse = 0.0;
    for (q, m, w) in pairs {
        let p = pose * q;
        // d(T·q)/d[δt, δθ] = [I, −[p]×] for a left-multiplied perturbation.
        let mut j = nalgebra::Matrix3x6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&nalgebra::Matrix3::identity());
        j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-p.coords.cross_matrix()));
        h += *w * j.transpose() * j;
        sse += w * (p - m).norm_squared();
    }
    // Weighted least squares: Cov = s² H⁻¹, s² = Σ w r² / (3N − 6).
    let s2 = sse / (3.0 * pairs.len() as f64 - 6.0);
    let cov = h.try_inverse()? * s2;
    cov.iter().all(|v| v.is_finite()).then_some(cov)
}

/// The objects of `query` with a same-class map object within `base_m + σ`
/// (σ: the object's centroid noise) under `pose`, each with its position in
/// the map frame and its partner: the support a pose has.
pub fn inliers_of<'a>(
    query: &'a PreparedSet,
    map: &'a PreparedSet,
    pose: &'a Pose,
    base_m: f64,
) -> impl Iterator<Item = Inlier> + 'a {
    indexed_inliers_of(query, map, pose, base_m).map(|(_, inlier)| inlier)
}

/// [`inliers_of`] with each inlier's index in `query`.
pub fn indexed_inliers_of<'a>(
    query: &'a PreparedSet,
    map: &'a PreparedSet,
    pose: &'a Pose,
    base_m: f64,
) -> impl Iterator<Item = (usize, Inlier)> + 'a {
    query.points.iter().zip(&query.classes).zip(&query.sigma_m).enumerate().filter_map(move |(i, ((p, c), sigma))| {
        let moved = pose * p;
        map.nearest_of_class_within(*c, &moved, base_m + sigma).map(|(j, _)| (i, (*c, moved, map.points[j])))
    })
}

/// How many objects [`inliers_of`] finds.
pub fn count_inliers(query: &PreparedSet, map: &PreparedSet, pose: &Pose, base_m: f64) -> usize {
    inliers_of(query, map, pose, base_m).count()
}

/// `Vector3` helper for tests and callers: the yaw of a pose, radians.
pub fn yaw_rad(pose: &Pose) -> f64 {
    let v: Vector3<f64> = pose.rotation * Vector3::x();
    v.y.atan2(v.x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::object::{Object, ObjectSet};

    /// A street of poles and cars with repeated positions (ties) and
    /// objects at equal distances from the walk's points.
    fn street() -> PreparedSet {
        let (pole, car) = (Class::from_name("pole").unwrap(), Class::from_name("car").unwrap());
        let mut objects: Vec<Object> = (0..60)
            .map(|i| {
                let class = if i % 3 == 0 { car } else { pole };
                let x = (i as f32 * 1.7) % 41.0 - 20.0;
                let y = if i % 2 == 0 { 4.0 } else { -4.0 } + (i % 5) as f32 * 0.3;
                Object { position_m: [x, y, 1.0], class }
            })
            .collect();
        objects.extend((0..3).map(|_| Object { position_m: [0.5, 4.0, 1.0], class: pole }));
        PreparedSet::new(&ObjectSet::new(objects))
    }

    #[test]
    fn a_kept_partner_is_the_partner_a_look_up_finds() {
        let map = street();
        let pole = Class::from_name("pole").unwrap();
        let one = PreparedSet::new(&ObjectSet::new(vec![Object { position_m: [0.0, 0.0, 1.0], class: pole }]));
        let params = IcpParams::default();
        let mut partners = Association::new(&one, &map, &params);
        let (mut p, mut kept, mut looked) = (Point3::new(-21.0, 3.0, 1.2), 0, 0);
        for step in 0..4000 {
            // Millimetre steps, as ICP's iterations move an object, with a jump now and then.
            let t = step as f64;
            p += Vector3::new(0.004 + 0.003 * (t * 0.37).sin(), 0.002 * (t * 0.11).cos(), 0.0);
            if step % 97 == 0 {
                p.y = -p.y;
            }
            for gate in [2.0, 1.0, 0.5] {
                let before = partners.found[0].map(|f| f.at);
                let got = partners.nearest(0, pole, &p, gate);
                assert_eq!(got, map.nearest_of_class_within(pole, &p, gate), "step {step} gate {gate} at {p:?}");
                if partners.found[0].map(|f| f.at) == before {
                    kept += 1;
                } else {
                    looked += 1;
                }
            }
        }
        // Both ways are exercised: answers kept without a look-up, and look-ups.
        assert!(kept > 1000 && looked > 100, "{kept} kept, {looked} looked up");
    }
}
