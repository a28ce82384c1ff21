//! Registration: the pose `t_map_from_query` of a query object set in a map
//! keyframe's frame, with no heading prior — or an honest "not localised".
//!
//! ```text
//! match_objects (Matcher)  →  hypotheses (consistent correspondence groups)
//!   → estimate_pose (weighted SVD | RANSAC) per hypothesis
//!   → refine_icp on all objects → count_inliers
//!   → decide: enough support, no rival of similar support → localised
//! ```

mod clique;
mod gate;
mod geometric;
mod grid;
mod icp;
mod kabsch;
mod matcher;
mod noise;
mod prepared;
mod ransac;
mod significance;
mod uncertainty;

pub use clique::{max_clique, BitGraph, CliqueSearch};
pub use gate::FixGate;
pub use geometric::{GeometricMatcher, GeometricParams};
pub use icp::{count_inliers, indexed_inliers_of, inliers_of, refine_icp, yaw_rad, IcpMode, IcpParams, IcpResult};
pub use kabsch::{kabsch_level, kabsch_planar_weighted, kabsch_weighted, tilt_deg};
pub use matcher::{gate_admits, Correspondence, Hypothesis, MatchError, Matcher, Matches};
pub use noise::{centroid_sigma_m, CentroidNoise};
pub use prepared::{signature_similarity, PreparedSet, Signature};
pub use ransac::{estimate_pose_ransac, RansacParams, RansacResult};
pub use significance::{
    log10_tail, residuals_of, search_tests, support_area_m2, ChanceModel, Significance, SignificanceParams, StreetTest,
    LASTING_FOR_SINGLE_VEHICLES, MIN_UNITS,
};
pub use uncertainty::{pose_uncertainty, ClassNoise, Inlier, PairNoise, PoseUncertainty, UncertaintyParams};

use std::time::Instant;

use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

use crate::object::Pose;

/// How a hypothesis' correspondences become an initial pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Estimator {
    /// Weighted SVD (Kabsch) on the hypothesis' core.
    #[default]
    Svd,
    /// RANSAC over the hypothesis' pool, then SVD on its inliers.
    Ransac,
}

impl Estimator {
    /// Name on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Estimator::Svd => "svd",
            Estimator::Ransac => "ransac",
        }
    }
}

/// How an answer's support is judged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum DecisionRule {
    /// Fixed counts: `min_inliers`, `min_inlier_fraction`, `ambiguity_ratio`
    /// (chosen on the dev pairs; does not carry over to other places).
    Counts,
    /// The a-contrario significance test ([`SignificanceParams`]) and the
    /// uncertainty budget ([`UncertaintyParams`]); a rival pose makes the
    /// answer ambiguous only if it is significant itself.
    #[default]
    Significance,
}

/// Everything registration needs to decide.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegistrationParams {
    /// Initial-pose estimator.
    pub estimator: Estimator,
    /// RANSAC settings.
    pub ransac: RansacParams,
    /// ICP settings.
    pub icp: IcpParams,
    /// Fewest inliers (after ICP) of a localised answer…
    pub min_inliers: usize,
    /// …and at least this fraction of the smaller set: in dense sets a wrong
    /// pose collects a few chance inliers (measured: 5 of 28 on the negative
    /// pair kitti00 88↔850).
    pub min_inlier_fraction: f64,
    /// A rival pose (≥ `rival_distance_m` or `rival_angle_deg` away) with at
    /// least this fraction of the best pose's inliers makes the answer ambiguous.
    pub ambiguity_ratio: f64,
    /// How far a rival must be to count as a different pose, metres…
    pub rival_distance_m: f64,
    /// …or degrees.
    pub rival_angle_deg: f64,
    /// Larger sets are refused (bounded work per request). The one
    /// definition of the object limit: the server's settings default to it.
    pub max_objects: usize,
    /// A query object is an inlier of a pose when a same-class map object
    /// lies within this + its class's centroid σ, metres.
    pub inlier_base_m: f64,
    /// A hypothesis whose consistent core is below this × `ambiguity_ratio` ×
    /// the best refined support so far cannot reach the ambiguity ratio
    /// after ICP in practice: its ICP is skipped.
    pub rival_core_skip_ratio: f64,
    /// Centroid noise per class (the matcher's slack, ICP's weights, the
    /// inlier radius).
    pub centroid_noise: CentroidNoise,
    /// How support is judged.
    pub decision: DecisionRule,
    /// The significance test.
    pub significance: SignificanceParams,
    /// The pose uncertainty model and its budget.
    pub uncertainty: UncertaintyParams,
    /// Seed of RANSAC's RNG.
    pub seed: u64,
    /// The sensor is kept level (a ground vehicle): initial poses are fitted in
    /// 4 DoF (yaw, x, y, z) and poses tilted beyond `max_tilt_deg` are rejected.
    /// Nearly coplanar objects (a row of cars) otherwise admit an upside-down fit.
    pub gravity_aligned: bool,
    /// Largest roll/pitch difference a pose may have when `gravity_aligned`, degrees.
    pub max_tilt_deg: f64,
    /// The query was levelled into the map's vertical with the vehicle's
    /// own roll and pitch (an IMU knows them to a fraction of a degree; 4–8
    /// centroids do not): poses are level — x, y, z and yaw only — from the
    /// initial estimate to ICP.
    pub levelled_query: bool,
}

impl Default for RegistrationParams {
    fn default() -> Self {
        RegistrationParams {
            estimator: Estimator::Svd,
            ransac: RansacParams::default(),
            icp: IcpParams::default(),
            min_inliers: 4,
            min_inlier_fraction: 0.2,
            ambiguity_ratio: 0.6,
            rival_distance_m: 1.0,
            rival_angle_deg: 5.0,
            max_objects: 2_000,
            inlier_base_m: 0.3,
            rival_core_skip_ratio: 0.5,
            centroid_noise: CentroidNoise::default(),
            decision: DecisionRule::default(),
            significance: SignificanceParams::default(),
            uncertainty: UncertaintyParams::default(),
            seed: 0,
            gravity_aligned: true,
            max_tilt_deg: 10.0,
            levelled_query: false,
        }
    }
}

/// Why a registration did not localise. An expected outcome, not an error.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum NotLocalised {
    /// One of the sets is empty.
    EmptyInput,
    /// A set exceeds the object limit.
    TooManyObjects {
        /// Objects given.
        objects: usize,
        /// The limit.
        limit: usize,
    },
    /// The matcher found no group of ≥ 3 consistent correspondences.
    NoConsistentMatches,
    /// The best pose has too little support.
    TooFewInliers {
        /// Inliers found.
        found: usize,
        /// Inliers needed.
        needed: usize,
    },
    /// The support could arise by chance (see [`SignificanceParams`]).
    NotSignificant {
        /// log₁₀ of the number of false alarms.
        log10_nfa: f64,
        /// The largest accepted.
        limit: f64,
    },
    /// The inliers leave the pose too uncertain for the 2 m / 5° budget.
    Uncertain {
        /// 2σ of the position (largest axis), metres.
        two_sigma_position_m: f64,
        /// 2σ of the heading, degrees.
        two_sigma_yaw_deg: f64,
    },
    /// What lasts (poles, trunks, signs, buildings) supports a different
    /// pose at least as well as the best one: the best pose's lead is the
    /// vehicles', which move between drives.
    LastingDisagree {
        /// Lasting objects explained by the best pose.
        best: usize,
        /// Lasting objects explained by the other pose.
        other: usize,
    },
    /// Two different poses have similar support.
    Ambiguous {
        /// Inliers of the best pose.
        best: usize,
        /// Inliers of the rival pose.
        rival: usize,
    },
}

impl std::fmt::Display for NotLocalised {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            NotLocalised::EmptyInput => write!(f, "empty object set"),
            NotLocalised::TooManyObjects { objects, limit } => {
                write!(f, "{objects} objects exceed the limit of {limit}")
            }
            NotLocalised::NoConsistentMatches => {
                write!(f, "no three mutually consistent object matches")
            }
            NotLocalised::TooFewInliers { found, needed } => {
                write!(f, "{found} inliers < {needed} needed")
            }
            NotLocalised::NotSignificant { log10_nfa, limit } => {
                write!(f, "support could be chance: log10 NFA {log10_nfa:.1} > {limit:.1}")
            }
            NotLocalised::Uncertain { two_sigma_position_m, two_sigma_yaw_deg } => {
                write!(f, "too uncertain: 2σ {two_sigma_position_m:.2} m, {two_sigma_yaw_deg:.1}°")
            }
            NotLocalised::Ambiguous { best, rival } => {
                write!(f, "ambiguous: a different pose has {rival} inliers against the best's {best}")
            }
            NotLocalised::LastingDisagree { best, other } => write!(
                f,
                "what lasts disagrees: a different pose explains {other} poles, trunks and other lasting objects as well as the best's {best}"
            ),
        }
    }
}

/// Time per stage, milliseconds.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct StageTimes {
    /// Preparing the query (signatures, trees).
    pub prepare_ms: f64,
    /// Matching.
    pub match_ms: f64,
    /// Initial estimates and ICP over all hypotheses.
    pub estimate_ms: f64,
    /// Whole registration.
    pub total_ms: f64,
}

/// A registration's answer with its diagnostics.
#[derive(Debug, Clone)]
pub struct Registration {
    /// `None` when localised; the reason otherwise.
    pub not_localised: Option<NotLocalised>,
    /// The best pose found (also when not localised, for diagnostics).
    pub t_map_from_query: Option<Pose>,
    /// 0–1: support and distinctness of the answer (see [`confidence`]).
    pub confidence: f64,
    /// Query objects explained by the pose.
    pub inliers: usize,
    /// Inliers of the best rival pose (0 without one).
    pub rival_inliers: usize,
    /// ICP's weighted RMS residual, metres.
    pub rmse_m: f64,
    /// ICP iterations of the chosen hypothesis.
    pub icp_iterations: usize,
    /// Correspondences in the chosen hypothesis' core.
    pub hypothesis_size: usize,
    /// Hypotheses tried.
    pub hypotheses: usize,
    /// Candidate correspondences considered.
    pub candidates: usize,
    /// Whether a search bound was hit.
    pub search_truncated: bool,
    /// Pose covariance over (x, y, z, roll, pitch, yaw) of the query sensor
    /// in the map frame (translation = its position), m² and rad², from the
    /// inliers and the measured centroid noise ([`UncertaintyParams`]).
    pub covariance: Option<Matrix6<f64>>,
    /// √ of the largest eigenvalue of the covariance's x, y block, metres (∞ without one).
    pub sigma_position_m: f64,
    /// σ of the heading, degrees (∞ without a covariance).
    pub sigma_yaw_deg: f64,
    /// log₁₀ of the number of false alarms of the best pose's support.
    pub log10_nfa: f64,
    /// Units of evidence (objects; a row of vehicles as one) within the
    /// radius that decided the NFA ([`Significance`]).
    pub nfa_units: usize,
    /// That radius, as a fraction of each object's inlier radius.
    pub nfa_radius_scale: f64,
    /// Lasting objects (units) the best pose explains.
    pub lasting_inliers: usize,
    /// The lasting objects of a different pose they support at least as
    /// well, if there is one (the answer is then refused).
    pub lasting_rival_inliers: Option<usize>,
    /// The same for the best rival pose (∞ without one).
    pub rival_log10_nfa: f64,
    /// The rival lies beyond the gate's answer radius: the map outvotes the fix.
    pub rival_beyond_gate: bool,
    /// The poses the search could have tried ([`search_tests`]: earlier
    /// stages of a widening search included), what its significance counts.
    pub search_tests: f64,
    /// Time per stage.
    pub times: StageTimes,
}

impl Registration {
    /// Whether the answer is a pose.
    pub fn is_localised(&self) -> bool {
        self.not_localised.is_none()
    }

    fn refused(reason: NotLocalised, start: Instant) -> Registration {
        Registration {
            not_localised: Some(reason),
            t_map_from_query: None,
            confidence: 0.0,
            inliers: 0,
            rival_inliers: 0,
            rmse_m: f64::NAN,
            icp_iterations: 0,
            hypothesis_size: 0,
            hypotheses: 0,
            candidates: 0,
            search_truncated: false,
            covariance: None,
            sigma_position_m: f64::INFINITY,
            sigma_yaw_deg: f64::INFINITY,
            log10_nfa: f64::INFINITY,
            nfa_units: 0,
            nfa_radius_scale: 1.0,
            lasting_inliers: 0,
            lasting_rival_inliers: None,
            rival_log10_nfa: f64::INFINITY,
            rival_beyond_gate: false,
            search_tests: 0.0,
            times: StageTimes { total_ms: ms_since(start), ..StageTimes::default() },
        }
    }
}

fn ms_since(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Confidence of an answer in 0–1: grows with support above the minimum and
/// shrinks as a rival's support approaches the best's.
pub fn confidence(inliers: usize, rival_inliers: usize, min_inliers: usize) -> f64 {
    if inliers == 0 {
        return 0.0;
    }
    let support = 1.0 - (-(inliers as f64) / (min_inliers.max(1) as f64)).exp();
    let distinct = 1.0 - (rival_inliers as f64 / inliers as f64).min(1.0);
    support * distinct
}

impl RegistrationParams {
    /// The share of the best's inliers from which another pose is a close
    /// rival, under the decision rule in use.
    fn rival_ratio(&self) -> f64 {
        match self.decision {
            DecisionRule::Counts => self.ambiguity_ratio,
            DecisionRule::Significance => self.significance.rival_ratio,
        }
    }

    /// Sanity checks.
    ///
    /// # Errors
    /// The first parameter out of range, named.
    pub fn validate(&self) -> Result<(), String> {
        if self.max_objects == 0 {
            return Err("max_objects must be ≥ 1".into());
        }
        if !(self.inlier_base_m.is_finite() && self.inlier_base_m >= 0.0) {
            return Err(format!("inlier_base_m = {} must be finite and ≥ 0", self.inlier_base_m));
        }
        if !(0.0..=1.0).contains(&self.min_inlier_fraction) || !(0.0..=1.0).contains(&self.ambiguity_ratio) {
            return Err("min_inlier_fraction and ambiguity_ratio must be in [0, 1]".into());
        }
        if self.icp.gates_m.is_empty() || self.icp.gates_m.iter().any(|g| !(g.is_finite() && *g > 0.0)) {
            return Err("icp.gates_m must be a non-empty list of positive gates".into());
        }
        self.centroid_noise.validate()?;
        self.significance.validate()?;
        self.uncertainty.validate()
    }
}

/// Localised, or why not, under `params.decision`.
/// Whether the tilted fit (6 degrees of freedom, residual sum of squares
/// `ssr_tilted`) beats the level one (4, `ssr_level`) over `observations`
/// residual coordinates: an F-test at 5 % on the two extra parameters
/// (F(2, d) has the closed-form tail (1 + 2f/d)^(−d/2), so the critical
/// value needs no table). Four centroids always fit better with roll and
/// pitch free; this asks whether better by more than their noise explains.
fn tilt_pays(ssr_level: f64, ssr_tilted: f64, observations: usize) -> bool {
    const ALPHA: f64 = 0.05;
    let Some(d) = observations.checked_sub(6).filter(|d| *d > 0) else { return false };
    let d = d as f64;
    if ssr_tilted <= 0.0 {
        return ssr_level > 0.0;
    }
    let f = ((ssr_level - ssr_tilted) / 2.0) / (ssr_tilted / d);
    f > d / 2.0 * (ALPHA.powf(-2.0 / d) - 1.0)
}

fn decide(
    reg: &Registration,
    smaller_set: usize,
    uncertainty: Option<&PoseUncertainty>,
    params: &RegistrationParams,
) -> Option<NotLocalised> {
    let (inliers, rival) = (reg.inliers, reg.rival_inliers);
    match params.decision {
        DecisionRule::Counts => {
            let rival_close = rival as f64 >= params.rival_ratio() * inliers as f64;
            let needed = params.min_inliers.max((params.min_inlier_fraction * smaller_set as f64).ceil() as usize);
            if inliers < needed {
                Some(NotLocalised::TooFewInliers { found: inliers, needed })
            } else if rival_close {
                Some(NotLocalised::Ambiguous { best: inliers, rival })
            } else {
                None
            }
        }
        DecisionRule::Significance => {
            let (limit, needed) = (params.significance.max_log10_nfa, params.significance.min_inliers);
            if inliers < needed {
                return Some(NotLocalised::TooFewInliers { found: inliers, needed });
            }
            if reg.log10_nfa > limit {
                return Some(NotLocalised::NotSignificant { log10_nfa: reg.log10_nfa, limit });
            }
            let rival_close = rival as f64 >= params.rival_ratio() * inliers as f64;
            if rival_close && reg.rival_log10_nfa <= limit {
                return Some(NotLocalised::Ambiguous { best: inliers, rival });
            }
            if let Some(other) = reg.lasting_rival_inliers {
                return Some(NotLocalised::LastingDisagree { best: reg.lasting_inliers, other });
            }
            match uncertainty {
                Some(u) if u.within_budget(&params.uncertainty) => None,
                Some(u) => Some(NotLocalised::Uncertain {
                    two_sigma_position_m: 2.0 * u.sigma_position_m,
                    two_sigma_yaw_deg: 2.0 * u.sigma_yaw_deg,
                }),
                None => Some(NotLocalised::Uncertain {
                    two_sigma_position_m: f64::INFINITY,
                    two_sigma_yaw_deg: f64::INFINITY,
                }),
            }
        }
    }
}

/// The rotation that levels a sensor of roll and pitch (radians, its frame
/// against the local level, R = Rz(yaw)·Ry(pitch)·Rx(roll)): the frame with
/// the same yaw and z up, what a query's IMU attitude is applied with
/// before a [`RegistrationParams::levelled_query`] registration.
pub fn t_level_from_tilted(roll_rad: f64, pitch_rad: f64) -> Pose {
    Pose::from_parts(
        nalgebra::Translation3::identity(),
        nalgebra::UnitQuaternion::from_euler_angles(roll_rad, pitch_rad, 0.0),
    )
}

/// A pose with its roll and pitch taken out: the same translation and yaw.
pub fn level(pose: &Pose) -> Pose {
    let (_, _, yaw) = pose.rotation.euler_angles();
    Pose::from_parts(pose.translation, nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw))
}

/// Whether `b` is another answer than `a`: another place or heading.
/// For a gravity-aligned search (vehicles on roads) poses that differ in
/// roll and pitch only are one place — the tilt the data leave open is the
/// answer's uncertainty, settled level ([`register_gated`]), not a rival
/// place; otherwise any difference of the full pose counts.
fn poses_differ(a: &Pose, b: &Pose, params: &RegistrationParams) -> bool {
    let (d, apart_m) = if params.gravity_aligned {
        let d = level(a).inverse() * level(b);
        (d, d.translation.vector.xy().norm())
    } else {
        let d = a.inverse() * b;
        (d, d.translation.vector.norm())
    };
    apart_m > params.rival_distance_m || d.rotation.angle().to_degrees() > params.rival_angle_deg
}

/// Whether `a` and `b` are one place and heading at tilts further apart
/// than a rival's angle: roll and pitch that the objects do not pin.
fn tilt_open(a: &Pose, b: &Pose, params: &RegistrationParams) -> bool {
    params.gravity_aligned
        && !params.levelled_query
        && !poses_differ(a, b, params)
        && (a.rotation.inverse() * b.rotation).angle().to_degrees() > params.rival_angle_deg
}

/// Registers a query set against a map set (both prepared; `prepare_ms` is
/// the query's preparation time, taken from it).
///
/// # Errors
/// The matcher failed to run ([`MatchError`]); every expected outcome,
/// "not localised" included, is an `Ok` [`Registration`].
pub fn register(
    query: &PreparedSet,
    map: &PreparedSet,
    matcher: &dyn Matcher,
    params: &RegistrationParams,
) -> Result<Registration, MatchError> {
    register_gated(query, map, matcher, params, None)
}

/// [`register`] with a fix as a prior (a landmark region): correspondences
/// the fix rules out are never considered, and poses outside the fix's
/// radius are not answers ([`FixGate`]).
///
/// # Errors
/// As [`register`].
pub fn register_gated(
    query: &PreparedSet,
    map: &PreparedSet,
    matcher: &dyn Matcher,
    params: &RegistrationParams,
    gate: Option<&FixGate>,
) -> Result<Registration, MatchError> {
    let start = Instant::now();
    if query.is_empty() || map.is_empty() {
        return Ok(Registration::refused(NotLocalised::EmptyInput, start));
    }
    let tests = search_tests(query, map, gate);
    let objects = query.len().max(map.len());
    if objects > params.max_objects {
        let mut out = Registration::refused(NotLocalised::TooManyObjects { objects, limit: params.max_objects }, start);
        out.search_tests = tests;
        return Ok(out);
    }
    let t_match = Instant::now();
    let matches = match gate {
        Some(g) => matcher.match_gated(query, map, g)?,
        None => matcher.match_objects(query, map)?,
    };
    // What lasts decides: where the query's vehicles could crowd the
    // search with their own cliques (a re-parked row, cars shuffled), its
    // lasting objects are matched on their own as well, and their
    // hypotheses are always refined (ICP on every object, as the others),
    // after the whole set's (which keep their order: the whole set's best
    // clique first, as before).
    let mut matches = matches;
    let whole_set = matches.hypotheses.len();
    if params.decision == DecisionRule::Significance {
        if let Some((lasting, index)) = query.lasting_part() {
            let own = match gate {
                Some(g) => matcher.match_gated(lasting, map, g)?,
                None => matcher.match_objects(lasting, map)?,
            };
            let back = |c: &Correspondence| Correspondence { query: index[c.query as usize], ..*c };
            matches.hypotheses.extend(own.hypotheses.iter().map(|h| Hypothesis {
                core: h.core.iter().map(back).collect(),
                pool: h.pool.iter().map(back).collect(),
            }));
            matches.candidates += own.candidates;
            matches.truncated |= own.truncated;
        }
    }
    let match_ms = ms_since(t_match);

    let t_est = Instant::now();
    let icp_params = if params.levelled_query {
        IcpParams { mode: IcpMode::Planar, ..params.icp.clone() }
    } else {
        params.icp.clone()
    };
    // One ICP refinement from `initial`: (inliers, their squared residuals,
    // the result), or none when its pose tilts too far or leaves the gate.
    let fit = |initial: &Pose, icp_params: &IcpParams| -> Option<(usize, f64, IcpResult)> {
        let icp = refine_icp(query, map, initial, icp_params);
        if params.gravity_aligned && tilt_deg(&icp.pose) > params.max_tilt_deg {
            return None;
        }
        if gate.is_some_and(|g| !g.holds(&icp.pose)) {
            return None;
        }
        let (mut inliers, mut ssr) = (0usize, 0.0);
        for (_, moved, partner) in inliers_of(query, map, &icp.pose, params.inlier_base_m) {
            inliers += 1;
            ssr += (moved - partner).norm_squared();
        }
        Some((inliers, ssr, icp))
    };
    // (inliers, −rmse) ranks the refined hypotheses: (inliers, ICP, core
    // size, whether the pose may be an answer — a gate's rivals may not).
    let mut refined: Vec<(usize, IcpResult, usize, bool)> = Vec::new();
    for (h, hyp) in matches.hypotheses.iter().enumerate() {
        // A rival whose consistent core is well below the best pose's support
        // cannot reach the ambiguity ratio after ICP in practice: skip its
        // ICP — not a lasting hypothesis, whose few objects may decide.
        let best_so_far = refined.iter().map(|r| r.0).max().unwrap_or(0);
        if h < whole_set
            && (hyp.core.len() as f64) < params.rival_core_skip_ratio * params.ambiguity_ratio * best_so_far as f64
        {
            continue;
        }
        // Roll and pitch from a handful of centroids overfit their noise
        // (measured on kitti00 near/far: answers with yaw within 0.6° but 5–8°
        // of tilt from 4-object cores), yet a real relative tilt of a few
        // degrees loses inliers when ignored: below the count ICP's 6-DoF
        // polish needs, both the level and the tilted start are refined; the
        // one that explains more objects wins, and on a tie the tilted one
        // only if its smaller residual is significant for two more degrees
        // of freedom ([`tilt_pays`]).
        let mut starts: Vec<(Pose, usize)> = Vec::with_capacity(2);
        match params.estimator {
            Estimator::Svd => {
                let pairs: Vec<_> = hyp
                    .core
                    .iter()
                    .map(|c| (query.points[c.query as usize], map.points[c.map as usize], f64::from(c.score)))
                    .collect();
                if params.levelled_query {
                    starts.extend(kabsch_planar_weighted(&pairs).map(|p| (p, 4)));
                } else if !params.gravity_aligned {
                    starts.extend(kabsch_weighted(&pairs).map(|p| (p, 6)));
                } else if pairs.len() < params.icp.full_dof_min_correspondences {
                    starts.extend(kabsch_planar_weighted(&pairs).map(|p| (p, 4)));
                    starts
                        .extend(kabsch_weighted(&pairs).filter(|p| tilt_deg(p) <= params.max_tilt_deg).map(|p| (p, 6)));
                } else {
                    starts.extend(kabsch_level(&pairs, params.max_tilt_deg).map(|p| (p, 6)));
                }
            }
            Estimator::Ransac => {
                let pool = if hyp.pool.len() >= 3 { &hyp.pool } else { &hyp.core };
                starts.extend(
                    estimate_pose_ransac(
                        query,
                        map,
                        pool,
                        &params.ransac,
                        params.gravity_aligned.then_some(params.max_tilt_deg),
                        params.seed.wrapping_add(h as u64),
                    )
                    .map(|r| if params.levelled_query { (level(&r.pose), 4) } else { (r.pose, 6) }),
                );
            }
        }
        let mut best: Option<(usize, f64, usize, IcpResult)> = None;
        for (initial, dof) in &starts {
            let Some((inliers, ssr, icp)) = fit(initial, &icp_params) else { continue };
            let better = match &best {
                None => true,
                Some((b, _, _, _)) if inliers != *b => inliers > *b,
                Some((_, b_ssr, b_dof, _)) => *dof > *b_dof && tilt_pays(*b_ssr, ssr, 3 * inliers),
            };
            if better {
                best = Some((inliers, ssr, *dof, icp));
            }
        }
        let Some((inliers, _, _, icp)) = best else { continue };
        let answers = gate.is_none_or(|g| g.answers(&icp.pose));
        refined.push((inliers, icp, hyp.core.len(), answers));
    }
    // Each refined pose's significance ([`StreetTest`]: a row of parked cars
    // one piece of evidence unless what lasts agrees, residuals weighed).
    let chance = StreetTest::new(query, map, params.inlier_base_m, &params.significance, tests);
    let assess = |pose: &Pose| chance.assess(&residuals_of(query, map, pose, params.inlier_base_m));
    let mut refined: Vec<(usize, IcpResult, usize, bool, Significance)> = refined
        .into_iter()
        .map(|(i, icp, size, answers)| {
            let sig = assess(&icp.pose);
            (i, icp, size, answers, sig)
        })
        .collect();
    let by_support = |a: &(usize, IcpResult, usize, bool, Significance),
                      b: &(usize, IcpResult, usize, bool, Significance)| {
        b.4.inlier_units.cmp(&a.4.inlier_units).then(b.0.cmp(&a.0)).then(a.1.rmse_m.total_cmp(&b.1.rmse_m))
    };
    // Ranked by support in units of evidence (a row of vehicles one, as the
    // test counts it), then in objects: a row re-parked along itself
    // explains more objects than the poles that stayed, not more evidence.
    // Not by NFA: ranked by NFA, a lasting hypothesis on street trees
    // planted at a regular spacing won 16 m along the street over the truth
    // (kitti00 frame 3633 in bench-city, an honest fix); where that makes
    // the trees' pose the best, the truth's objects make it ambiguous (below).
    refined.sort_by(by_support);
    // The best pose that may be an answer; every other (beyond the answer
    // radius too) may be its rival.
    if let Some(i) = refined.iter().position(|r| r.3) {
        refined[..=i].rotate_right(1);
    } else {
        refined.clear();
    }
    // Roll and pitch the objects leave open: another refinement puts the
    // same place and heading at a tilt more than a rival's angle away (a
    // few objects along one kerb pin no roll about it: kitti00 30 m windows
    // of seven poles and trunks, fitted at +4.8° and −6.9° of roll 5 cm
    // apart; the truth's is under 1°). Vehicles drive on roads, so the
    // answer is that place refined level (x, y, z and yaw), as a tilt that
    // does not pay is ([`tilt_pays`]) — never another place's rival.
    // The level refinement answers when it explains as many units as the
    // tilted best; otherwise the objects disagree on the tilt (each tilt
    // catching other centroids' heights): ambiguous, as two poses are.
    // Alternatives below the rival ratio leave the best's tilt as it is.
    let tilt_rival = refined
        .first()
        .and_then(|b| {
            refined[1..]
                .iter()
                .find(|r| r.0 as f64 >= params.rival_ratio() * b.0 as f64 && tilt_open(&r.1.pose, &b.1.pose, params))
        })
        .map(|r| r.0);
    let mut tilt_unsettled = None;
    if let Some(rival_inliers) = tilt_rival {
        let planar = IcpParams { mode: IcpMode::Planar, ..icp_params.clone() };
        let units = refined[0].4.inlier_units;
        let levelled = fit(&level(&refined[0].1.pose), &planar)
            .filter(|f| gate.is_none_or(|g| g.answers(&f.2.pose)))
            .map(|(inliers, _, icp)| (inliers, assess(&icp.pose), icp))
            .filter(|(_, sig, _)| sig.inlier_units >= units);
        match levelled {
            Some((inliers, sig, icp)) => refined[0] = (inliers, icp, refined[0].2, true, sig),
            None => tilt_unsettled = Some(rival_inliers),
        }
    }
    let estimate_ms = ms_since(t_est);

    let mut out = Registration::refused(NotLocalised::NoConsistentMatches, start);
    out.hypotheses = matches.hypotheses.len();
    out.candidates = matches.candidates;
    out.search_truncated = matches.truncated;
    out.search_tests = tests;
    out.times = StageTimes { prepare_ms: query.prepare_ms, match_ms, estimate_ms, total_ms: 0.0 };
    if let Some((inliers, best, size, _, sig)) = refined.first() {
        // Inside the answer radius the fix's prior holds: a rival there needs
        // only similar support. Beyond it the map must outvote the fix: a
        // pose there is a rival when it explains at least as many objects or
        // is at least as significant (the fix lies) — either, as a lying fix
        // beside a row can give the alias the better NFA and the truth the
        // more objects — not when it is an alias the fix rules out. The
        // rival is the one explaining most (what the ambiguity ratio weighs).
        let as_strong = |r: &(usize, IcpResult, usize, bool, Significance)| {
            r.0 >= *inliers || (params.decision == DecisionRule::Significance && r.4.log10_nfa <= sig.log10_nfa)
        };
        let rival = refined[1..]
            .iter()
            .filter(|r| (r.3 || as_strong(r)) && poses_differ(&r.1.pose, &best.pose, params))
            .max_by(|a, b| a.0.cmp(&b.0).then(b.4.log10_nfa.total_cmp(&a.4.log10_nfa)));
        let rival_inliers = rival.map_or(0, |r| r.0);
        out.t_map_from_query = Some(best.pose);
        out.inliers = *inliers;
        out.rival_inliers = rival_inliers;
        out.rmse_m = best.rmse_m;
        out.icp_iterations = best.iterations;
        out.hypothesis_size = *size;
        out.confidence = confidence(*inliers, rival_inliers, params.min_inliers);
        // The street's test ([`StreetTest`]: residuals and count, rows, and
        // vehicles one by one where what lasts agrees).
        out.log10_nfa = sig.log10_nfa;
        out.nfa_units = sig.units;
        out.nfa_radius_scale = sig.radius_scale;
        out.rival_log10_nfa = rival.map_or(f64::INFINITY, |r| r.4.log10_nfa);
        out.rival_beyond_gate = rival.is_some_and(|r| !r.3);
        // What lasts decides: a different pose (any, beyond the gate too)
        // that the lasting objects support at least as well as the best
        // takes the best's lead from the vehicles alone — a row re-parked a
        // slot along, with street trees planted at its spacing.
        let lasting_rival = (params.decision == DecisionRule::Significance)
            .then(|| {
                refined[1..].iter().find(|r| {
                    r.4.lasting_units >= 3
                        && r.4.lasting_log10_p <= sig.lasting_log10_p
                        && poses_differ(&r.1.pose, &best.pose, params)
                })
            })
            .flatten();
        out.lasting_inliers = sig.lasting_units;
        out.lasting_rival_inliers = lasting_rival.map(|r| r.4.lasting_units);
        let inliers_at_best: Vec<Inlier> = inliers_of(query, map, &best.pose, params.inlier_base_m).collect();
        // A region's frame is centred on the fix, not on a sensor.
        let baseline = gate.map(|_| params.uncertainty.region_baseline_m);
        let uncertainty = pose_uncertainty(&best.pose, &inliers_at_best, baseline, &params.uncertainty);
        if let Some(u) = &uncertainty {
            out.covariance = Some(u.covariance);
            out.sigma_position_m = u.sigma_position_m;
            out.sigma_yaw_deg = u.sigma_yaw_deg;
        }
        out.not_localised = decide(&out, query.len().min(map.len()), uncertainty.as_ref(), params);
        // Ranked by units of evidence, the best may explain fewer objects
        // than another pose: unless that one holds fewer than three units
        // (vehicles' rows alone, which decide nothing), each leads on one
        // measure and one query cannot tell which is right — ambiguous
        // (kitti00 3628 ↔ 3613: street trees a planting apart, six units on
        // centimetre residuals, against the truth's twelve objects in three).
        // Any pose, beyond the answer radius too, as for a lasting rival.
        if let (None, Some(rival)) = (&out.not_localised, tilt_unsettled) {
            out.not_localised = Some(NotLocalised::Ambiguous { best: *inliers, rival });
        }
        if out.not_localised.is_none() {
            let outnumbered = refined[1..].iter().find(|r| {
                r.0 > *inliers && r.4.inlier_units >= MIN_UNITS && poses_differ(&r.1.pose, &best.pose, params)
            });
            if let Some(r) = outnumbered {
                out.not_localised = Some(NotLocalised::Ambiguous { best: *inliers, rival: r.0 });
            }
        }
    }
    out.times.total_ms = ms_since(start);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::{poses_differ, tilt_open, tilt_pays, RegistrationParams};
    use crate::object::Pose;
    use nalgebra::{Translation3, UnitQuaternion};

    fn pose(x: f64, y: f64, z: f64, roll_deg: f64, pitch_deg: f64, yaw_deg: f64) -> Pose {
        let r = UnitQuaternion::from_euler_angles(roll_deg.to_radians(), pitch_deg.to_radians(), yaw_deg.to_radians());
        Pose::from_parts(Translation3::new(x, y, z), r)
    }

    #[test]
    fn poses_that_differ_in_tilt_only_are_one_place_whose_tilt_is_open() {
        let params = RegistrationParams::default();
        // The kitti00 window (frame 3741): one place, rolls of +4.8° and −6.9°, 0.8 m apart in height.
        let a = pose(1.38, 1.66, 7.64, 4.8, 2.2, 93.8);
        let b = pose(1.33, 1.63, 6.84, -6.9, 1.0, 93.7);
        assert!(!poses_differ(&a, &b, &params), "not another place or heading");
        assert!(tilt_open(&a, &b, &params), "the tilt is open");
        // A tilt within a rival's angle is not open; another place or heading is a rival, whatever the tilt.
        assert!(!tilt_open(&a, &pose(1.38, 1.66, 7.6, 3.0, 1.0, 93.8), &params));
        let along = pose(3.0, 1.66, 7.64, 4.8, 2.2, 93.8);
        assert!(poses_differ(&a, &along, &params) && !tilt_open(&a, &along, &params));
        let turned = pose(1.38, 1.66, 7.64, 4.8, 2.2, 100.0);
        assert!(poses_differ(&a, &turned, &params) && !tilt_open(&a, &turned, &params));
        // Without gravity (any attitude) or with a levelled query, every difference of the pose counts.
        let free = RegistrationParams { gravity_aligned: false, ..RegistrationParams::default() };
        assert!(poses_differ(&a, &b, &free) && !tilt_open(&a, &b, &free));
        let levelled = RegistrationParams { levelled_query: true, ..RegistrationParams::default() };
        assert!(!tilt_open(&a, &b, &levelled));
    }

    #[test]
    fn the_tilt_pays_only_when_it_explains_more_than_noise() {
        // 4 inliers: 12 coordinates, 6 left to the tilted fit; F(2, 6) at 5 % ≈ 5.14.
        assert!(!tilt_pays(1.0, 0.9, 12), "10 % less residual is noise");
        assert!(tilt_pays(1.0, 0.2, 12), "F = 12");
        assert!(!tilt_pays(1.0, 0.55, 12), "F ≈ 2.5");
        // More inliers, more power: 20 inliers, F(2, 54) at 5 % ≈ 3.17.
        assert!(tilt_pays(1.0, 0.85, 60), "F ≈ 4.8");
        // Nothing left to test with, or nothing to explain.
        assert!(!tilt_pays(1.0, 0.1, 6));
        assert!(!tilt_pays(0.0, 0.0, 12));
    }
}
