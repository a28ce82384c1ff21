//! Localisation in a landmark map: `region → register_gated → answer`.
//!
//! The fix (fused with a stream's fresh prior, each weighted by 1/σ²) names
//! a region: the served landmarks within the gate (`fix_gate_sigmas` × σ)
//! plus the query's extent, read from every tile the circle touches and
//! moved into the ENU frame at the fix. The query registers against that
//! region once, with the fix as a prior (`FixGate`): a correspondence must
//! agree with the fix, and so must the pose.

use std::time::Instant;

use nalgebra::{Point3, Translation3, UnitQuaternion};
use objloc_core::codec::answer::ReasonCode;
use objloc_core::geo::{Enu, TileKey};
use objloc_core::landmark::{decode_tile, query_in_range, region_radius_m, Landmark};
use objloc_core::registration::{register_gated, FixGate, PreparedSet};
use objloc_core::{Object, ObjectSet, Pose};

use super::answer::{LocalizeAnswer, Region, Times};
use super::localize::{Query, Reference};
use super::{ms, Service};
use crate::error::ServiceError;
use crate::store::StoreError;

impl Service {
    /// Localises `query` against the landmarks around its fix.
    ///
    /// # Errors
    /// Store failure, a corrupt record, a matcher failure.
    pub(super) fn localize_in_landmarks(&self, query: &Query) -> Result<LocalizeAnswer, ServiceError> {
        let t_lookup = Instant::now();
        let (lat, lon, sigma_m, used_prior) = self.position_estimate(query);
        let gate_m = self.settings.fix_gate_sigmas * sigma_m;
        let (vehicle_set, extent_m) =
            query_in_range(&query.objects, self.settings.landmark_range_m, &self.settings.fusion.viewpoint);
        let radius_m = region_radius_m(gate_m, extent_m, self.settings.fusion.max_radius_m);
        let here = Enu { lat0: lat, lon0: lon };
        let mut region = Vec::new();
        let mut tiles = 0;
        for tile in self.search_tiles(lat, lon, radius_m)? {
            let before = region.len();
            for l in self.served_landmarks(tile)?.iter() {
                let p = tile.enu().moved(&l.position, &here);
                if p.x.hypot(p.y) <= radius_m {
                    region.push(Object { position_m: [p.x as f32, p.y as f32, p.z as f32], class: l.class });
                }
            }
            tiles += u32::from(region.len() > before);
        }
        let mut answer = LocalizeAnswer {
            times: Times { lookup_ms: ms(t_lookup), ..Times::default() },
            used_prior,
            region: Some(Region { landmarks: region.len() as u32, tiles, radius_m }),
            ..LocalizeAnswer::default()
        };
        if region.is_empty() {
            answer.reason = Some(format!("no map landmark within {radius_m:.0} m of the fix"));
            answer.reason_code = Some(ReasonCode::NoMapHere);
            return Ok(answer);
        }
        self.check_deadline(query.deadline)?;
        let t_register = Instant::now();
        let noise = &self.params.centroid_noise;
        let map = PreparedSet::with_noise(&ObjectSet::new(region), noise);
        let vehicle = PreparedSet::with_noise(&vehicle_set, noise);
        // Preparing the sets is a third of the work: a caller gone meanwhile gets no
        // matching (a job overruns its deadline by one registration at most).
        self.check_deadline(query.deadline)?;
        let gate = FixGate { x: 0.0, y: 0.0, radius_m: gate_m };
        let reg = register_gated(&vehicle, &map, self.region_matcher.as_ref(), &self.params, Some(&gate))
            .map_err(|e| ServiceError::Internal(e.to_string()))?;
        answer.times.register_ms = ms(t_register);
        answer.keyframes_tried = 1;
        // The answer's tile: the one under the pose (else under the fix).
        let at = reg.t_map_from_query.map_or((lat, lon), |p| {
            let t = p.translation.vector;
            here.to_geodetic(t.x, t.y)
        });
        let tile = TileKey::of(at.0, at.1);
        let origin = here.moved(&Point3::origin(), &tile.enu());
        let reference = Reference {
            tile,
            keyframe: None,
            t_tile_from_reference: Pose::from_parts(Translation3::from(origin.coords), UnitQuaternion::identity()),
        };
        self.answer(&mut answer, &reg, &reference, query.fix.heading_deg);
        Ok(answer)
    }

    /// The best guess of the vehicle's position and its σ: the fix, fused
    /// with a stream's fresh prior when there is one. Returns (lat, lon, σ
    /// m, whether a prior was used).
    fn position_estimate(&self, query: &Query) -> (f64, f64, f64, bool) {
        let fix = query.fix;
        let s_fix = fix.accuracy_m.unwrap_or(self.settings.default_accuracy_m);
        match query.prior.and_then(|p| p.predict(query.timestamp_ns)) {
            None => (fix.lat, fix.lon, s_fix, false),
            Some(p) => {
                let (lat, lon, sigma) = p.fused_with(fix.lat, fix.lon, s_fix);
                (lat, lon, sigma, true)
            }
        }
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
