//! What the service answers, before a transport converts it.

use nalgebra::Matrix6;
use objloc_core::codec::answer::{CompactAnswer, CompactPose, ReasonCode};
use objloc_core::geo::TileKey;
use objloc_core::registration::NotLocalised;
use objloc_core::Pose;

use super::prior::Prior;

/// The landmark region a query registered against.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct Region {
    /// Landmarks in it.
    pub landmarks: u32,
    /// Tiles they came from.
    pub tiles: u32,
    /// Its radius around the fix, metres (the widest stage searched).
    pub radius_m: f64,
    /// Stages of the search made: 1 when the fix's area answered, more when
    /// the search widened (settings `fix_widening_m`) or a stream's prior
    /// and the fix disagreed.
    pub stages: u32,
}

/// Server time per stage, ms.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, utoipa::ToSchema)]
pub struct Times {
    /// Decoding and checking the set.
    pub decode_ms: f64,
    /// Finding the keyframes near the fix.
    pub lookup_ms: f64,
    /// Registration against them.
    pub register_ms: f64,
    /// Whole request, from the service's first step to its answer.
    pub total_ms: f64,
}

/// The answer to a localisation.
#[derive(Debug, Clone, Default)]
pub struct LocalizeAnswer {
    /// Localised or not.
    pub localised: bool,
    /// Why not.
    pub reason: Option<String>,
    /// Vehicle pose in the matched keyframe's LiDAR frame.
    pub t_keyframe_from_vehicle: Option<Pose>,
    /// Vehicle pose in the tile's ENU frame.
    pub t_tile_from_vehicle: Option<Pose>,
    /// WGS84 of the vehicle.
    pub lat: f64,
    /// WGS84 of the vehicle.
    pub lon: f64,
    /// Compass heading of the vehicle's x axis, degrees clockwise from north.
    pub heading_deg: f64,
    /// 6×6 over (x, y, z, roll, pitch, yaw) in the tile frame.
    pub covariance: Option<Matrix6<f64>>,
    /// 0–1.
    pub confidence: f64,
    /// Inliers.
    pub inliers: u32,
    /// ICP residual, m.
    pub rmse_m: f64,
    /// Matched keyframe.
    pub keyframe: Option<u64>,
    /// Its tile.
    pub tile: Option<TileKey>,
    /// Keyframes registered against.
    pub keyframes_tried: u32,
    /// A landmark map: the region registered against (landmarks, and the
    /// tiles they came from).
    pub region: Option<Region>,
    /// Stage times.
    pub times: Times,
    /// Echoed.
    pub request_id: String,
    /// Echoed.
    pub timestamp_ns: Option<i64>,
    /// Whether keyframes were searched around a stream's prior.
    pub used_prior: bool,
    /// Why not localised, as a code (`None` when localised).
    pub reason_code: Option<ReasonCode>,
    /// log₁₀ of the number of false alarms of the answer's support (∞ without a pose).
    pub log10_nfa: f64,
    /// Units of evidence within the radius that decided the NFA.
    pub nfa_units: u32,
    /// That radius, as a fraction of each object's inlier radius.
    pub nfa_radius_scale: f64,
    /// Lasting objects the pose explains.
    pub lasting_inliers: u32,
    /// Planar distance from the request's fix to the answer, metres (a
    /// landmark map's localised answer).
    pub fix_error_m: Option<f64>,
    /// The answer lies beyond the fix's gate (`fix_gate_sigmas` × its stated
    /// σ): the vehicle's GNSS is off by more than it says.
    pub fix_inconsistent: bool,
    /// A stream's prior disagreed with the fix and the answer did not confirm
    /// it: the stream forgets it.
    pub prior_dropped: bool,
    /// The map version that answered.
    pub map_version: u64,
    /// In a cluster: the stream sequence this node's copy had applied.
    pub map_sequence: Option<u64>,
    /// Asked for (`return_matches`) and localised in a landmark map: the
    /// landmarks the inliers matched, in the tile frame.
    pub matches: Vec<(nalgebra::Point3<f64>, objloc_core::Class)>,
}

/// The reason code of a registration's refusal.
pub fn reason_code(r: &NotLocalised) -> ReasonCode {
    match r {
        NotLocalised::EmptyInput | NotLocalised::TooManyObjects { .. } => ReasonCode::BadSet,
        NotLocalised::NoConsistentMatches => ReasonCode::NoConsistentMatches,
        NotLocalised::TooFewInliers { .. } => ReasonCode::TooFewInliers,
        NotLocalised::NotSignificant { .. } => ReasonCode::NotSignificant,
        NotLocalised::Uncertain { .. } => ReasonCode::Uncertain,
        NotLocalised::Ambiguous { .. } | NotLocalised::LastingDisagree { .. } => ReasonCode::Ambiguous,
    }
}

impl LocalizeAnswer {
    /// Why not localised, as the compact answer's code names it (None when localised).
    pub fn reason_code_text(&self) -> Option<&'static str> {
        (!self.localised).then(|| self.compact().reason.as_str())
    }

    /// The compact form (core/src/codec/answer.rs).
    pub fn compact(&self) -> CompactAnswer {
        let pose = match (self.localised, self.tile, self.t_tile_from_vehicle) {
            (true, Some(tile), Some(t)) => {
                let c = self.covariance.unwrap_or_else(|| Matrix6::from_diagonal_element(f64::INFINITY));
                let s = |i: usize| c[(i, i)].max(0.0).sqrt();
                let rho = c[(0, 1)] / (s(0) * s(1));
                Some(CompactPose {
                    tile,
                    t_tile_from_vehicle: t,
                    sigma_xyz_m: [s(0), s(1), s(2)],
                    rho_xy: if rho.is_finite() { rho } else { 0.0 },
                    sigma_yaw_deg: s(5).to_degrees(),
                    inliers: self.inliers,
                    confidence: self.confidence,
                })
            }
            _ => None,
        };
        let reason = if pose.is_some() { ReasonCode::None } else { self.reason_code.unwrap_or(ReasonCode::Other) };
        CompactAnswer { map_version: self.map_version, reason, pose }
    }

    /// The prior of a stream after this answer (`previous`: its prior
    /// before it): from the answer when it localised; none when the answer
    /// dropped the previous one; else the previous one (it ages out).
    pub fn prior(&self, previous: Option<Prior>) -> Option<Prior> {
        if self.localised {
            let previous = previous.filter(|_| !self.prior_dropped);
            Some(Prior::next(previous, self.lat, self.lon, self.timestamp_ns))
        } else if self.prior_dropped {
            None
        } else {
            previous
        }
    }
}

/// What an upload did.
#[derive(Debug, Clone, Default, serde::Serialize, utoipa::ToSchema)]
pub struct UploadOutcome {
    /// Keyframes written (new or changed).
    pub stored: u32,
    /// Identical re-uploads.
    pub unchanged: u32,
    /// Every id of the request (durable).
    pub acknowledged: Vec<u64>,
    /// In a cluster: the stream sequence this node had applied when it
    /// answered (the upload included); a node whose `/readyz`
    /// `cluster.applied_sequence` is at least this has it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map_sequence: Option<u64>,
    /// Keyframes fused into the landmarks by this request (the unnamed
    /// drive's, and the drives it ended).
    pub fused: u32,
    /// Keyframes still staged in the named drives of the request: fused
    /// when their drive ends (`close_drives`, or `drive_quiet_s` without an
    /// upload), not served until then.
    pub staged: u32,
    /// The map's identity: an uploader keeps its acknowledgements against
    /// it (a wiped or other server has another).
    pub map_id: String,
}

/// Map totals.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Stats {
    /// Tiles.
    pub tiles: u64,
    /// Keyframes.
    pub keyframes: u64,
    /// Record bytes.
    pub bytes: u64,
    /// The map's label-set version (0: empty map).
    pub label_set_version: u16,
    /// The map's extraction-parameter fingerprint, once recorded.
    pub extraction_fingerprint: Option<u64>,
    /// `keyframes` or `landmarks`.
    pub map_kind: &'static str,
    /// Landmarks served (a landmark map).
    pub landmarks: u64,
    /// Km of road the map covers (each stretch once).
    pub mapped_km: f64,
    /// Keys + values of the records localisation reads.
    pub map_bytes: u64,
    /// Keys + values of fusion's bookkeeping (a landmark map).
    pub bookkeeping_bytes: u64,
    /// `map_bytes` per km of mapped road (0 before any).
    pub map_bytes_per_km: f64,
    /// The map's identity (empty before its first write).
    pub map_id: String,
    /// `store::served_digest` in hex: equal maps, equal digests.
    pub map_digest: String,
    /// Named drives open, keyframes staged in them, drives known.
    pub drives: super::DriveTotals,
}
