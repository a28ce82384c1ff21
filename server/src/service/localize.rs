//! Localisation: `select_keyframes → register_best → answer`.
//!
//! The fix (fused with a stream's prior, when it has a fresh one) names the
//! keyframes to try, nearest first; the query is registered against each
//! until one localises; the best registration becomes the answer in the
//! tile's frame and in WGS84.

use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::{Matrix3, Matrix6, UnitQuaternion, Vector3};
use objloc_core::geo::{Enu, TileKey};
use objloc_core::registration::{register, PreparedSet, Registration};
use objloc_core::{ObjectSet, Pose};

use objloc_core::codec::answer::ReasonCode;

use super::answer::{reason_code, LocalizeAnswer, Times};
use super::auth::Caller;
use super::request::{Fix, LocalizeRequest};
use super::tile_cache::{CachedKeyframe, CachedTile};
use super::{ms, validate, Service};
use crate::error::ServiceError;
use crate::settings::{MapKind, MatcherKind};

/// A keyframe selected for a query: its tile, the tile's decoded keyframes
/// and its index there, and its distance to the best position guess.
struct Candidate {
    distance_m: f64,
    tile: TileKey,
    keyframes: CachedTile,
    index: usize,
}

impl Candidate {
    fn keyframe(&self) -> &CachedKeyframe {
        &self.keyframes[self.index]
    }
}

/// The frame a registration's pose is in: a keyframe's, or (a landmark
/// map) the region around the fix; placed in a tile.
pub(super) struct Reference {
    /// The tile the answer is given in.
    pub tile: TileKey,
    /// The keyframe, in a keyframe map.
    pub keyframe: Option<u64>,
    /// The reference frame in the tile's frame.
    pub t_tile_from_reference: Pose,
}

/// What the blocking part of a localisation works on.
pub(super) struct Query {
    pub objects: ObjectSet,
    pub fix: Fix,
    pub prior: Option<super::prior::Prior>,
    /// The vehicle's roll and pitch (checked), when it sent them.
    pub attitude: Option<super::request::Attitude>,
    /// The local-map window the set was built from (checked), if it is one.
    pub window: Option<super::request::QueryWindow>,
    pub timestamp_ns: Option<i64>,
    /// Answer with the landmarks the pose matched.
    pub return_matches: bool,
    /// When the caller stops waiting: work not begun by then is not begun.
    pub deadline: Instant,
}

impl Service {
    /// Localises a vehicle.
    ///
    /// # Errors
    /// Auth, rate limit, an invalid fix or set, overload, deadline, a store
    /// or matcher failure. "Not localised" is an answer.
    pub async fn localize(
        self: &Arc<Self>,
        caller: &Caller,
        request: LocalizeRequest,
    ) -> Result<LocalizeAnswer, ServiceError> {
        let start = Instant::now();
        let fix = request.fix.map_or((f64::NAN, f64::NAN), |f| (f.lat, f.lon));
        let outcome = self.localize_checked(caller, request, start).await;
        // Refused callers (auth, rate) are not shown: the ring is for what
        // the map answered, and an attacker must not flush it cheaply.
        if !matches!(&outcome, Err(ServiceError::Unauthenticated(_) | ServiceError::RateLimited(_))) {
            self.recent.record(fix, &outcome, ms(start));
        }
        outcome
    }

    async fn localize_checked(
        self: &Arc<Self>,
        caller: &Caller,
        request: LocalizeRequest,
        start: Instant,
    ) -> Result<LocalizeAnswer, ServiceError> {
        let client = self.auth.read(caller)?;
        self.rate.check(&client.0)?;
        let fix = validate::fix(request.fix)?;
        let attitude = match request.attitude {
            Some(a) => validate::attitude_parts(Some(a.roll_deg), Some(a.pitch_deg), a.sigma_deg)?,
            None => None,
        };
        if request.odometry.is_some() {
            return Err(ServiceError::InvalidArgument(
                "odometry is for LocalizeStream items (the stream keeps the window); a single request sends its window"
                    .into(),
            ));
        }
        let window = request.window.map(validate::window).transpose()?;
        let objects = validate::object_set(&request.objects, &self.set_limits()?)?;
        self.check_fingerprint(request.extraction_fingerprint, "the query")?;
        let decode_ms = ms(start);
        let ticket = self.work.admit(&client.0)?;
        let this = Arc::clone(self);
        let deadline = Duration::from_millis(self.settings.deadline_ms);
        let query = Query {
            objects,
            fix,
            prior: request.prior,
            attitude,
            window,
            timestamp_ns: request.timestamp_ns,
            return_matches: request.return_matches,
            deadline: start + deadline,
        };
        // Matching and ICP are CPU work, bounded by the fair gate and run
        // inside the request's span so its log lines carry the id: a
        // scan-sized job where it was admitted, a larger one on the blocking
        // pool (`Settings::inline_max_objects`).
        let span = tracing::info_span!("localize", client_request_id = %request.request_id);
        let work = Arc::clone(&self.work);
        let inline = self.runs_inline(&query);
        let job = async move {
            // In the client's turn; the deadline covers the wait.
            let slot = work.run(&ticket).await?;
            let run = move || {
                let _running = (slot, ticket);
                let _in = span.enter();
                this.localize_job(query)
            };
            if inline {
                metrics::counter!("objloc_localize_jobs_total", "runs_on" => "worker").increment(1);
                // A panic is this request's failure, answered as on the pool
                // (the slot and ticket go back as it unwinds).
                let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(run));
                return Ok::<_, ServiceError>(caught.map_err(|_| "the job panicked".to_string()));
            }
            metrics::counter!("objloc_localize_jobs_total", "runs_on" => "pool").increment(1);
            Ok(tokio::task::spawn_blocking(run).await.map_err(|e| e.to_string()))
        };
        let mut answer = match tokio::time::timeout(deadline, job).await {
            Err(_) => return Err(ServiceError::DeadlineExceeded(self.settings.deadline_ms)),
            Ok(Err(e)) => return Err(e),
            Ok(Ok(Err(why))) => return Err(ServiceError::Internal(format!("localisation task failed: {why}"))),
            Ok(Ok(Ok(r))) => r.inspect_err(|e| {
                if matches!(e, ServiceError::Internal(_)) {
                    metrics::counter!("objloc_matcher_failures_total").increment(1);
                }
            })?,
        };
        answer.request_id = request.request_id;
        answer.map_version = self.map_version();
        answer.map_sequence = self.store.replication().map(|r| r.applied_sequence);
        answer.timestamp_ns = request.timestamp_ns;
        answer.times.decode_ms = decode_ms;
        answer.times.total_ms = ms(start);
        let status = if answer.localised { "localised" } else { "not_localised" };
        metrics::counter!("objloc_localisations_total", "status" => status).increment(1);
        metrics::histogram!("objloc_register_seconds").record(answer.times.register_ms * 1e-3);
        tracing::debug!(
            client_request_id = %answer.request_id,
            status,
            reason = answer.reason.as_deref().unwrap_or(""),
            inliers = answer.inliers,
            keyframes_tried = answer.keyframes_tried,
            total_ms = answer.times.total_ms,
            "localize"
        );
        Ok(answer)
    }

    /// Whether `query`'s job runs on the async worker that admitted it
    /// rather than on the blocking pool ([`Settings::inline_max_objects`]).
    fn runs_inline(&self, query: &Query) -> bool {
        self.settings.matcher == MatcherKind::Geometric && query.objects.len() <= self.settings.inline_max_objects
    }

    /// The localisation itself, on whichever thread [`Service::runs_inline`] chose.
    fn localize_job(&self, query: Query) -> Result<LocalizeAnswer, ServiceError> {
        // A job that waited for a worker past its deadline has no caller left:
        // it gives its slot back at once instead of matching for nobody.
        self.check_deadline(query.deadline)?;
        if self.map_kind == MapKind::Landmarks {
            return self.localize_in_landmarks(&query);
        }
        let t_lookup = Instant::now();
        let (candidates, radius_m, used_prior) = self.select_keyframes(&query)?;
        let mut answer = LocalizeAnswer {
            times: Times { lookup_ms: ms(t_lookup), ..Times::default() },
            used_prior,
            ..LocalizeAnswer::default()
        };
        if candidates.is_empty() {
            answer.reason = Some(format!("no map keyframe within {radius_m:.0} m of the fix"));
            answer.reason_code = Some(ReasonCode::NoMapHere);
            return Ok(answer);
        }
        let t_register = Instant::now();
        let (registration, best, tried) = self.register_best(&query.objects, &candidates, query.deadline)?;
        answer.times.register_ms = ms(t_register);
        answer.keyframes_tried = tried;
        let reference = Reference {
            tile: best.tile,
            keyframe: Some(best.keyframe().stored.id),
            t_tile_from_reference: best.keyframe().stored.t_tile_from_keyframe,
        };
        self.answer(&mut answer, &registration, &reference, query.fix.heading_deg);
        Ok(answer)
    }

    /// The keyframes to try, nearest first (at most `max_keyframes_tried`):
    /// those within the fix's accuracy + margin, and, with a fresh stream
    /// prior, those around its prediction too. Returns them, the fix's search
    /// radius and whether a prior was used.
    fn select_keyframes(&self, query: &Query) -> Result<(Vec<Candidate>, f64, bool), ServiceError> {
        let fix = query.fix;
        let fix_sigma = fix.accuracy_m.unwrap_or(self.settings.default_accuracy_m);
        let radius_m = fix_sigma + self.settings.search_margin_m;
        // A fresh prior (a stream's last localised position, carried forward
        // by its velocity) is fused with the fix, each weighted by 1/σ²:
        // keyframes around the prediction are searched too, and all are
        // ranked by their distance to the fused position.
        let prediction = query.prior.and_then(|p| p.predict(query.timestamp_ns));
        let mut areas = vec![(fix.lat, fix.lon, radius_m)];
        let mut rank = Enu { lat0: fix.lat, lon0: fix.lon };
        if let Some(p) = prediction {
            areas.push((p.lat, p.lon, 3.0 * p.sigma_m + self.settings.search_margin_m));
            let (lat0, lon0, _) = p.fused_with(fix.lat, fix.lon, fix_sigma);
            rank = Enu { lat0, lon0 };
        }
        let mut near: Vec<Candidate> = Vec::new();
        for (i, (lat, lon, r)) in areas.into_iter().enumerate() {
            let centre = Enu { lat0: lat, lon0: lon };
            // The fix's area beyond the bound is the caller's error; the
            // prior's (grown with time since its pose) is the server's own
            // guess, left out instead.
            let tiles = match self.search_tiles(lat, lon, r) {
                Ok(tiles) => tiles,
                Err(e) if i == 0 => return Err(e),
                Err(_) => continue,
            };
            for tile in tiles {
                let keyframes = self.cached_tile(tile)?;
                for (index, k) in keyframes.iter().enumerate() {
                    let (e, n) = centre.to_enu(k.stored.lat, k.stored.lon);
                    let seen = near.iter().any(|c| c.tile == tile && c.index == index);
                    if e.hypot(n) <= r && !seen {
                        let (e, n) = rank.to_enu(k.stored.lat, k.stored.lon);
                        near.push(Candidate { distance_m: e.hypot(n), tile, keyframes: Arc::clone(&keyframes), index });
                    }
                }
            }
        }
        near.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
        near.truncate(self.settings.max_keyframes_tried);
        Ok((near, radius_m, prediction.is_some()))
    }

    /// Registers the query against the candidates in order and stops at the
    /// first that localises; otherwise keeps the one with the most inliers.
    /// Returns the registration, its candidate and how many were tried.
    ///
    /// # Errors
    /// The matcher failed ([`ServiceError::Internal`]); the deadline passed
    /// before a candidate's turn ([`ServiceError::DeadlineExceeded`]).
    fn register_best<'a>(
        &self,
        objects: &ObjectSet,
        candidates: &'a [Candidate],
        deadline: Instant,
    ) -> Result<(Registration, &'a Candidate, u32), ServiceError> {
        let query = PreparedSet::with_noise(objects, &self.params.centroid_noise);
        let mut best: Option<(Registration, &Candidate)> = None;
        let mut tried = 0;
        for c in candidates {
            self.check_deadline(deadline)?;
            tried += 1;
            let reg = register(&query, &c.keyframe().prepared, self.matcher.as_ref(), &self.params)
                .map_err(|e| ServiceError::Internal(e.to_string()))?;
            let done = reg.is_localised();
            let better = best.as_ref().is_none_or(|(b, _)| done || (!b.is_localised() && reg.inliers > b.inliers));
            if better {
                best = Some((reg, c));
            }
            if done {
                break;
            }
        }
        let (reg, c) = best.expect("candidates is not empty");
        Ok((reg, c, tried))
    }

    /// Fills `answer` from the chosen registration: the pose in the
    /// reference's and the tile's frames, WGS84, heading and covariance — or
    /// the reason it did not localise (a fix heading it contradicts included).
    pub(super) fn answer(
        &self,
        answer: &mut LocalizeAnswer,
        reg: &Registration,
        reference: &Reference,
        fix_heading: Option<f64>,
    ) {
        answer.inliers = reg.inliers as u32;
        answer.rmse_m = reg.rmse_m;
        answer.log10_nfa = reg.log10_nfa;
        answer.nfa_units = reg.nfa_units as u32;
        answer.nfa_radius_scale = reg.nfa_radius_scale;
        answer.lasting_inliers = reg.lasting_inliers as u32;
        answer.confidence = reg.confidence;
        answer.keyframe = reference.keyframe;
        answer.tile = Some(reference.tile);
        let (Some(t_kf_from_vehicle), None) = (reg.t_map_from_query, &reg.not_localised) else {
            answer.reason = Some(reg.not_localised.as_ref().map_or("no pose".to_string(), |r| r.to_string()));
            answer.reason_code = Some(reg.not_localised.as_ref().map_or(ReasonCode::Other, reason_code));
            return;
        };
        let t_tile_from_vehicle = reference.t_tile_from_reference * t_kf_from_vehicle;
        let heading = heading_deg(&t_tile_from_vehicle);
        if let Some(h) = fix_heading {
            let off = angle_between_deg(h, heading);
            let gate = 3.0 * self.settings.heading_sigma_deg;
            if off > gate {
                answer.reason_code = Some(ReasonCode::HeadingDisagrees);
                answer.reason = Some(format!(
                    "the pose's heading {heading:.1}° is {off:.1}° from the fix's {h:.1}° (more than 3σ = {gate:.0}°)"
                ));
                return;
            }
        }
        let p = t_tile_from_vehicle.translation.vector;
        let (lat, lon) = reference.tile.enu().to_geodetic(p.x, p.y);
        answer.localised = true;
        answer.t_keyframe_from_vehicle = Some(t_kf_from_vehicle);
        answer.t_tile_from_vehicle = Some(t_tile_from_vehicle);
        answer.lat = lat;
        answer.lon = lon;
        answer.heading_deg = heading;
        answer.covariance = reg.covariance.map(|c| rotate_covariance(&c, &reference.t_tile_from_reference.rotation));
    }

    /// Refuses to start more work for a caller whose deadline has passed.
    pub(super) fn check_deadline(&self, deadline: Instant) -> Result<(), ServiceError> {
        if Instant::now() < deadline {
            return Ok(());
        }
        metrics::counter!("objloc_jobs_abandoned_total").increment(1);
        Err(ServiceError::DeadlineExceeded(self.settings.deadline_ms))
    }

    /// A tile's decoded keyframes, from the cache or the store.
    fn cached_tile(&self, tile: TileKey) -> Result<CachedTile, ServiceError> {
        self.cache.get_or_load(tile, || {
            let mut keyframes = Vec::new();
            for stored in self.store.tile(tile)? {
                let set = objloc_core::codec::decode(&stored.objects).map_err(|e| {
                    ServiceError::Store(crate::store::StoreError::Corrupt {
                        key: format!("{tile}/{}", stored.id),
                        detail: e.to_string(),
                    })
                })?;
                let prepared = PreparedSet::with_noise(&set, &self.params.centroid_noise);
                keyframes.push(CachedKeyframe { prepared, stored });
            }
            Ok(keyframes)
        })
    }
}

/// Compass heading (clockwise from north) of a pose's x axis in ENU.
pub fn heading_deg(t_enu_from_x: &Pose) -> f64 {
    let v = t_enu_from_x.rotation * Vector3::x();
    (90.0 - v.y.atan2(v.x).to_degrees()).rem_euclid(360.0)
}

/// The smaller angle between two compass headings, degrees in [0, 180].
fn angle_between_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// Expresses a keyframe-frame covariance (translation, rotation blocks) in the tile frame.
fn rotate_covariance(c: &Matrix6<f64>, r_tile_from_keyframe: &UnitQuaternion<f64>) -> Matrix6<f64> {
    let r: Matrix3<f64> = *r_tile_from_keyframe.to_rotation_matrix().matrix();
    let mut big = Matrix6::zeros();
    big.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    big.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    big * c * big.transpose()
}

#[cfg(test)]
mod tests {
    use nalgebra::Translation3;

    use super::*;

    #[test]
    fn headings_are_compass_degrees() {
        let east = Pose::identity();
        assert!((heading_deg(&east) - 90.0).abs() < 1e-9);
        let north = Pose::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        assert!(heading_deg(&north).abs() < 1e-9 || (heading_deg(&north) - 360.0).abs() < 1e-9);
        assert_eq!(angle_between_deg(350.0, 10.0), 20.0);
        assert_eq!(angle_between_deg(90.0, 270.0), 180.0);
    }

    #[test]
    fn covariance_turns_with_the_keyframe() {
        let mut c = Matrix6::zeros();
        c[(0, 0)] = 4.0; // σx = 2 m in the keyframe frame
        c[(1, 1)] = 1.0;
        let quarter = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        let t = rotate_covariance(&c, &quarter);
        assert!((t[(1, 1)] - 4.0).abs() < 1e-9 && (t[(0, 0)] - 1.0).abs() < 1e-9);
    }
}
