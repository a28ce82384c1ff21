//! Localisation in a landmark map: `stages → region → register_gated → answer`.
//!
//! A fix is a hint, not a fact: receivers in urban canyons state 3 m and
//! are 15–50 m off. The search starts where the fix (fused with a stream's
//! fresh prior when the two agree) says, within the gate (`fix_gate_sigmas`
//! × σ), and when nothing there is significant it widens around the fix
//! (`fix_widening_m`, e.g. 30 m then 100 m) until a stage localises or the
//! widest gives up. Each stage registers the query once against the served
//! landmarks within its gate plus the query's extent, moved into the ENU
//! frame at its centre, with its gate as a prior (`FixGate`: a
//! correspondence must agree with it, and so must the pose). Significance
//! counts every pose the search could have tried, earlier stages included
//! (`FixGate::earlier_tests`): a wider search needs more support.
//!
//! A stream's prior and the fix check each other: when they disagree beyond
//! their gates, they are not fused; the prior's area is searched first, then
//! the fix's, and the answer says which one lied (`fix_inconsistent`, or the
//! prior dropped when only the fix's area localises or nothing does).

use std::borrow::Cow;
use std::time::Instant;

use nalgebra::{Point3, Translation3, UnitQuaternion};
use objloc_core::codec::answer::ReasonCode;
use objloc_core::geo::{Enu, TileKey};
use objloc_core::landmark::{decode_tile, query_in_range, region_radius_m, Landmark, ViewpointModel};
use objloc_core::registration::{
    indexed_inliers_of, register_gated, FixGate, PreparedSet, Registration, RegistrationParams,
};
use objloc_core::{Class, Object, ObjectSet, Pose};

use super::answer::{LocalizeAnswer, Region, Times};
use super::localize::{Query, Reference};
use super::request::DEFAULT_ATTITUDE_SIGMA_DEG;
use super::{ms, Service};
use crate::error::ServiceError;

/// A map landmark an inlier matched: its position (a stage's frame, then the tile's) and class.
type Matched = (Point3<f64>, Class);
use crate::store::StoreError;

/// Where one stage of the search looks: a centre, how far from it an
/// answer may lie (`gate_m`) and how far rivals are sought (`ring_m`: the
/// next stage's gate — a better pose just outside the gate, where a lying
/// fix put the vehicle, makes an aliased one inside it ambiguous), metres.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Stage {
    lat: f64,
    lon: f64,
    gate_m: f64,
    ring_m: f64,
    /// Whether the stage is around a stream's prior (the fix not used).
    prior_only: bool,
    /// Whether the stage answers beyond the fix's own gate (a widening).
    widened: bool,
}

/// The stages of one query's search, in order.
struct Plan {
    stages: Vec<Stage>,
    /// A fresh prior was used (fused, or searched on its own).
    used_prior: bool,
    /// The prior and the fix disagree: an answer outside the prior's stage drops it.
    disagree: bool,
    /// The gate the fix's stated accuracy asked for, when it was wider
    /// than `max_fix_gate_m` (and capped to it).
    capped_from_m: Option<f64>,
}

/// The fewest query objects a stage matches when `max_search_pairs` trims
/// a query: two fix a pose, the rest check it; fewer would refuse what a
/// sparse street can still localise.
pub const MIN_OBJECTS_USED: usize = 16;

impl Service {
    /// Localises `query` against the landmarks around its fix, widening the
    /// search when nothing near the fix is significant.
    ///
    /// # Errors
    /// Store failure, a corrupt record, a matcher failure, a fix whose first
    /// area spans more tiles than `max_search_tiles`, the deadline.
    pub(super) fn localize_in_landmarks(&self, query: &Query) -> Result<LocalizeAnswer, ServiceError> {
        let t_lookup = Instant::now();
        let plan = self.plan(query);
        // A local map's objects were moved to their vehicles' centres scan by
        // scan by the builder, and lie up to its window behind the sensor.
        let (mut vehicle_set, extent_m) = match &query.window {
            None => query_in_range(&query.objects, self.settings.landmark_range_m, &self.settings.fusion.viewpoint),
            Some(w) => {
                let centred = ViewpointModel { boxes: Default::default(), gain: 0.0 };
                query_in_range(&query.objects, self.settings.landmark_range_m + w.window_m, &centred)
            }
        };
        // With the vehicle's roll and pitch the query is levelled into the
        // region's ENU vertical: the pose left to find is x, y, z and yaw.
        let levelled = query.attitude.map(|a| a.t_level_from_vehicle());
        if let Some(t_level_from_vehicle) = &levelled {
            vehicle_set = vehicle_set.transformed(t_level_from_vehicle);
        }
        let noise = &self.params.centroid_noise;
        // A window's objects carry its odometry's error besides their own.
        let vehicle_noise = match &query.window {
            None => Cow::Borrowed(noise),
            Some(w) => Cow::Owned(noise.with_extra_sigma(w.odometry_sigma_m())),
        };
        let vehicle = PreparedSet::with_noise(&vehicle_set, &vehicle_noise);
        let mut answer = LocalizeAnswer {
            times: Times { lookup_ms: ms(t_lookup), ..Times::default() },
            used_prior: plan.used_prior,
            ..LocalizeAnswer::default()
        };
        // The refusal to report when no stage localises: the one with the
        // most support (the fix's own area on a tie).
        let mut best: Option<(Registration, Reference, Vec<Matched>)> = None;
        let mut earlier_tests = 0.0;
        let mut searched = 0u32;
        let mut trimmed_queries = 0u32;
        for stage in &plan.stages {
            self.check_deadline(query.deadline)?;
            let radius_m = region_radius_m(stage.ring_m, extent_m, self.settings.fusion.max_radius_m);
            // The fix's own area beyond the tile bound is the caller's error;
            // a wider stage beyond it (or beyond the matcher's object bound)
            // is a search the server does not make.
            let own = !stage.widened && !stage.prior_only;
            let region = match self.region(stage, radius_m) {
                Ok(r) => r,
                Err(e) if own => return Err(e),
                Err(_) if stage.prior_only => continue,
                Err(_) => break,
            };
            if region.0.len() > self.params.max_objects {
                if !own {
                    continue;
                }
                // The map is too dense here for the area asked: the server's
                // bound, said as such (not the vehicle's objects).
                metrics::counter!("objloc_search_too_wide_total").increment(1);
                answer.reason = Some(format!(
                    "the search area ({radius_m:.0} m around the fix) holds {} map landmarks, more than this server \
                     matches at once ({}): send a fix with a smaller accuracy_m",
                    region.0.len(),
                    self.params.max_objects
                ));
                answer.reason_code = Some(ReasonCode::SearchTooWide);
                answer.region =
                    Some(Region { landmarks: region.0.len() as u32, tiles: region.1, radius_m, stages: searched + 1 });
                return Ok(answer);
            }
            searched += 1;
            answer.region =
                Some(Region { landmarks: region.0.len() as u32, tiles: region.1, radius_m, stages: searched });
            if region.0.is_empty() {
                continue;
            }
            let t_register = Instant::now();
            let landmarks = region.0.len();
            let map = PreparedSet::region(&ObjectSet::new(region.0), noise);
            // Preparing the sets is a third of the work: a caller gone meanwhile gets no
            // matching (a job overruns its deadline by one registration at most).
            self.check_deadline(query.deadline)?;
            let gate = FixGate { x: 0.0, y: 0.0, radius_m: stage.ring_m, answer_radius_m: stage.gate_m, earlier_tests };
            let params = self.stage_params(stage, levelled.is_some());
            let trimmed = self.within_pair_budget(&vehicle_set, landmarks, &vehicle_noise);
            if trimmed.is_some() {
                trimmed_queries += 1;
            }
            let vehicle = trimmed.as_ref().unwrap_or(&vehicle);
            let mut reg = register_gated(vehicle, &map, self.region_matcher.as_ref(), &params, Some(&gate))
                .map_err(|e| ServiceError::Internal(e.to_string()))?;
            // The landmarks the answer's inliers are (in the stage's frame, before levelling moves the pose).
            let matched = match (&reg.t_map_from_query, query.return_matches && reg.is_localised()) {
                (Some(pose), true) => indexed_inliers_of(vehicle, &map, pose, params.inlier_base_m)
                    .map(|(_, (class, _, partner))| (partner, class))
                    .collect(),
                _ => Vec::new(),
            };
            if let (Some(t_level_from_vehicle), Some(a)) = (&levelled, &query.attitude) {
                reg.t_map_from_query = reg.t_map_from_query.map(|t| t * t_level_from_vehicle);
                // Roll and pitch are the IMU's: their variance is its.
                let s = a.sigma_deg.unwrap_or(DEFAULT_ATTITUDE_SIGMA_DEG).to_radians().powi(2);
                if let Some(c) = reg.covariance.as_mut() {
                    for i in 3..5 {
                        for j in 0..6 {
                            c[(i, j)] = 0.0;
                            c[(j, i)] = 0.0;
                        }
                        c[(i, i)] = s;
                    }
                }
            }
            earlier_tests = reg.search_tests;
            answer.times.register_ms += ms(t_register);
            answer.keyframes_tried += 1;
            let reference = reference(stage, &reg);
            let done = reg.is_localised();
            // Something significant where the fix says, outvoted by a pose
            // beyond the fix's gate: the fix and the map disagree, and one
            // query cannot tell an honest fix on a sparse stretch from a
            // lying one beside an alias. The search widens only when
            // nothing near the fix is significant.
            let outvoted =
                !stage.prior_only && reg.rival_beyond_gate && reg.log10_nfa <= params.significance.max_log10_nfa;
            if done || outvoted || best.as_ref().is_none_or(|(b, _, _)| reg.inliers > b.inliers) {
                best = Some((reg, reference, matched));
            }
            if done || outvoted {
                break;
            }
        }
        let Some((reg, reference, matched)) = best else {
            let radius_m = answer.region.map_or(0.0, |r| r.radius_m);
            answer.reason = Some(format!("no map landmark within {radius_m:.0} m of the fix"));
            answer.reason_code = Some(ReasonCode::NoMapHere);
            answer.prior_dropped = plan.disagree;
            return Ok(answer);
        };
        self.answer(&mut answer, &reg, &reference, query.fix.heading_deg);
        if answer.localised {
            answer.matches =
                matched.into_iter().map(|(p, class)| (reference.t_tile_from_reference * p, class)).collect();
            let fix = Enu { lat0: query.fix.lat, lon0: query.fix.lon };
            let (e, n) = fix.to_enu(answer.lat, answer.lon);
            let error_m = e.hypot(n);
            answer.fix_error_m = Some(error_m);
            answer.fix_inconsistent = error_m > self.settings.fix_gate_sigmas * self.fix_sigma_m(query);
        } else {
            let mut notes = Vec::new();
            if searched > 1 {
                let widest = answer.region.map_or(0.0, |r| r.radius_m);
                notes.push(format!("searched {searched} stages, up to {widest:.0} m from the fix"));
            }
            if let Some(asked) = plan.capped_from_m {
                notes.push(format!(
                    "the stated accuracy asked for a {asked:.0} m gate; this server searches at most {:.0} m \
                     (max_fix_gate_m)",
                    self.settings.max_fix_gate_m
                ));
            }
            if trimmed_queries > 0 {
                notes.push(format!(
                    "the nearest objects only: objects × landmarks is bounded by max_search_pairs = {}",
                    self.settings.max_search_pairs
                ));
            }
            if !notes.is_empty() {
                let reason = answer.reason.take().unwrap_or_default();
                answer.reason = Some(format!("{reason} ({})", notes.join("; ")));
            }
        }
        if plan.capped_from_m.is_some() {
            metrics::counter!("objloc_fix_gate_capped_total").increment(1);
        }
        let kept = answer.localised && plan.stages.first().is_some_and(|s| s.prior_only && reg_in(s, &answer));
        answer.prior_dropped = plan.disagree && !kept;
        Ok(answer)
    }

    /// The query's nearest objects, as many as `max_search_pairs` allows
    /// against `landmarks` (at least [`MIN_OBJECTS_USED`]), prepared; `None`
    /// when the whole query fits. Nearest first: near objects are seen
    /// best and lie where the map is densest around the vehicle.
    fn within_pair_budget(
        &self,
        query: &ObjectSet,
        landmarks: usize,
        noise: &objloc_core::registration::CentroidNoise,
    ) -> Option<PreparedSet> {
        let fits = usize::try_from(self.settings.max_search_pairs / landmarks.max(1) as u64).unwrap_or(usize::MAX);
        let keep = fits.max(MIN_OBJECTS_USED);
        if query.len() <= keep {
            return None;
        }
        let range = |o: &Object| f64::from(o.position_m[0]).hypot(f64::from(o.position_m[1]));
        let mut objects = query.objects.clone();
        objects.sort_by(|a, b| range(a).total_cmp(&range(b)));
        objects.truncate(keep);
        let nearest = ObjectSet { objects, label_set_version: query.label_set_version };
        Some(PreparedSet::with_noise(&nearest, noise))
    }

    /// A stage's registration parameters. The false-alarm budget ε is split
    /// between the fix's own gate and beyond it by the prior share of fixes
    /// that lie beyond their gate (`fix_outlier_prior`, weighted Bonferroni):
    /// a widened answer needs NFA ≤ ε·w (without it an alias along a row of
    /// parked cars, 16 m from an honest fix on a sparsely mapped stretch, was
    /// accepted). A levelled query solves x, y, z and yaw only.
    fn stage_params(&self, stage: &Stage, levelled: bool) -> Cow<'_, RegistrationParams> {
        let base = if stage.widened { &self.widened_params } else { &self.params };
        if !levelled {
            return Cow::Borrowed(base);
        }
        Cow::Owned(RegistrationParams { levelled_query: true, ..base.clone() })
    }

    /// The fix's stated σ (the settings' default when it states none), metres.
    fn fix_sigma_m(&self, query: &Query) -> f64 {
        query.fix.accuracy_m.unwrap_or(self.settings.default_accuracy_m)
    }

    /// The search's stages: the fix's area (fused with a stream's fresh
    /// prior when they agree; after the prior's own when they do not), then
    /// the widening around the fix. Each fix stage seeks rivals out to the
    /// next one's gate; a stage whose ring equals the next one's would give
    /// no answer the next would not, and is left out.
    fn plan(&self, query: &Query) -> Plan {
        let k = self.settings.fix_gate_sigmas;
        let fix = query.fix;
        let s_fix = self.fix_sigma_m(query);
        let cap = self.settings.max_fix_gate_m;
        let mut plan = Plan { stages: Vec::new(), used_prior: false, disagree: false, capped_from_m: None };
        let mut first = (fix.lat, fix.lon, k * s_fix);
        if let Some(p) = query.prior.and_then(|p| p.predict(query.timestamp_ns)) {
            plan.used_prior = true;
            let (e, n) = Enu { lat0: fix.lat, lon0: fix.lon }.to_enu(p.lat, p.lon);
            // Both within their gates of one position: the gates overlap.
            if e.hypot(n) <= k * (s_fix + p.sigma_m) {
                let (lat, lon, sigma) = p.fused_with(fix.lat, fix.lon, s_fix);
                first = (lat, lon, k * sigma);
            } else {
                plan.disagree = true;
                let gate_m = (k * p.sigma_m).min(cap);
                let (lat, lon) = (p.lat, p.lon);
                plan.stages.push(Stage { lat, lon, gate_m, ring_m: gate_m, prior_only: true, widened: false });
            }
        }
        if first.2 > cap {
            plan.capped_from_m = Some(first.2);
            first.2 = cap;
        }
        let mut gates = vec![first.2];
        for &w in &self.settings.fix_widening_m {
            if w > *gates.last().expect("one gate") {
                gates.push(w);
            }
        }
        let n = gates.len();
        for (i, &gate_m) in gates.iter().enumerate() {
            let ring_m = gates[(i + 1).min(n - 1)];
            // The last but one stage seeks rivals as far as the last one
            // answers: the last gives every answer it would (the first is
            // kept: it is the cheap one, and may be centred elsewhere).
            if i > 0 && i + 2 == n {
                continue;
            }
            let (lat, lon) = if i == 0 { (first.0, first.1) } else { (fix.lat, fix.lon) };
            plan.stages.push(Stage { lat, lon, gate_m, ring_m, prior_only: false, widened: i > 0 });
        }
        plan
    }

    /// The served landmarks within `radius_m` of a stage's centre, in the
    /// ENU frame there, and how many tiles they came from.
    fn region(&self, stage: &Stage, radius_m: f64) -> Result<(Vec<Object>, u32), ServiceError> {
        let here = Enu { lat0: stage.lat, lon0: stage.lon };
        let mut region = Vec::new();
        let mut tiles = 0;
        for tile in self.search_tiles(stage.lat, stage.lon, radius_m)? {
            let before = region.len();
            for l in self.served_landmarks(tile)?.iter() {
                let p = tile.enu().moved(&l.position, &here);
                if p.x.hypot(p.y) <= radius_m {
                    region.push(Object { position_m: [p.x as f32, p.y as f32, p.z as f32], class: l.class });
                }
            }
            tiles += u32::from(region.len() > before);
        }
        Ok((region, tiles))
    }

    /// A tile's served landmarks (tile frame), from the cache or the store.
    pub(super) fn served_landmarks(&self, tile: TileKey) -> Result<std::sync::Arc<Vec<Landmark>>, ServiceError> {
        self.landmarks.get_or_load(tile, || match self.store.landmark_record(tile, false)? {
            None => Ok(Vec::new()),
            Some(bytes) => decode_tile(&bytes, false)
                .map_err(|e| ServiceError::Store(StoreError::Corrupt { key: tile.to_string(), detail: e.to_string() })),
        })
    }
}

/// The answer's frame for a stage's registration: the tile under the pose
/// (else under the stage's centre), the stage's ENU frame placed in it.
fn reference(stage: &Stage, reg: &Registration) -> Reference {
    let here = Enu { lat0: stage.lat, lon0: stage.lon };
    let at = reg.t_map_from_query.map_or((stage.lat, stage.lon), |p| {
        let t = p.translation.vector;
        here.to_geodetic(t.x, t.y)
    });
    let tile = TileKey::of(at.0, at.1);
    let origin = here.moved(&Point3::origin(), &tile.enu());
    Reference {
        tile,
        keyframe: None,
        t_tile_from_reference: Pose::from_parts(Translation3::from(origin.coords), UnitQuaternion::identity()),
    }
}

/// Whether a localised answer lies within a stage's gate.
fn reg_in(stage: &Stage, answer: &LocalizeAnswer) -> bool {
    let (e, n) = Enu { lat0: stage.lat, lon0: stage.lon }.to_enu(answer.lat, answer.lon);
    e.hypot(n) <= stage.gate_m
}
