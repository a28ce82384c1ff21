//! The JSON bodies of the HTTP API (keys fixed in the design notes,
//! `docs/design.md`). The OpenAPI document is generated from these types
//! (`openapi.rs`), so it cannot drift from what the server sends.

use objloc_core::io::pose_to_row_major;
use objloc_core::Pose;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::service::{JsonObject, LocalizeAnswer, QueryWindow, Readiness, Region, TileDetail, Times, UploadOutcome};
use crate::store::{StoredKeyframe, TileStats};

/// Body of `POST /v1/localize` (JSON).
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LocalizeBody {
    /// WGS84 degrees.
    #[schema(schema_with = crate::schema::latitude)]
    pub lat: f64,
    /// WGS84 degrees.
    #[schema(schema_with = crate::schema::longitude)]
    pub lon: f64,
    /// Fix accuracy (1σ), metres; the server's default when absent.
    #[schema(schema_with = crate::schema::accuracy)]
    pub accuracy_m: Option<f64>,
    /// Compass heading of the vehicle, degrees clockwise from north; answers
    /// that contradict it are refused.
    #[schema(schema_with = crate::schema::heading)]
    pub heading_deg: Option<f64>,
    /// Echoed in the answer.
    #[serde(default)]
    pub request_id: String,
    /// The vehicle's timestamp, echoed.
    pub timestamp_ns: Option<i64>,
    /// Extraction-parameter fingerprint (16 hex digits); checked against the
    /// map's when both are known (409 `extraction_mismatch`).
    #[schema(schema_with = crate::schema::fingerprint)]
    pub extraction_fingerprint: Option<String>,
    /// The vehicle's roll, degrees (its LiDAR frame against the local level;
    /// with `pitch_deg`): against a landmark map the query is levelled.
    #[schema(schema_with = crate::schema::attitude_angle)]
    pub roll_deg: Option<f64>,
    /// The vehicle's pitch, degrees (with `roll_deg`).
    #[schema(schema_with = crate::schema::attitude_angle)]
    pub pitch_deg: Option<f64>,
    /// 1σ of roll and pitch, degrees (default 0.5).
    #[schema(schema_with = crate::schema::attitude_sigma)]
    pub attitude_sigma_deg: Option<f64>,
    /// The set is a local map of this window (objloc-client's `LocalMap`);
    /// the answer is the latest scan's pose.
    pub window: Option<WindowBody>,
    /// Answer with the map landmarks the pose matched (`matches`; landmark maps).
    #[serde(default)]
    pub return_matches: bool,
    /// The vehicle's objects, its LiDAR frame.
    pub objects: Vec<JsonObject>,
}

/// How a local-map query was built (objloc-client's `LocalMap`).
#[derive(Debug, Clone, Copy, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct WindowBody {
    /// Travel the scans span, metres, (0, 200].
    #[schema(schema_with = crate::schema::window_m)]
    pub window_m: f64,
    /// Scans fused, ≥ 1.
    #[schema(schema_with = crate::schema::scans)]
    pub scans: u32,
    /// The odometry's error, % of distance, [0, 10] (default 1).
    #[schema(schema_with = crate::schema::odometry_pct)]
    pub odometry_sigma_pct: Option<f64>,
}

impl From<WindowBody> for QueryWindow {
    fn from(w: WindowBody) -> QueryWindow {
        QueryWindow {
            window_m: w.window_m,
            scans: w.scans,
            odometry_sigma_pct: w.odometry_sigma_pct.unwrap_or(crate::service::request::DEFAULT_ODOMETRY_SIGMA_PCT),
        }
    }
}

/// Localised or not.
#[derive(Debug, Clone, Copy, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AnswerStatus {
    /// A pose.
    Localised,
    /// No pose; `reason` says why.
    NotLocalised,
}

/// A map landmark an answer matched, in the answer's tile frame (ENU, metres).
#[derive(Debug, Serialize, ToSchema)]
pub struct MatchedJson {
    /// East, metres.
    pub x: f64,
    /// North, metres.
    pub y: f64,
    /// Up, metres.
    pub z: f64,
    /// SemanticKITTI id.
    pub class: u16,
}

/// The answer of `POST /v1/localize`.
#[derive(Debug, Serialize, ToSchema)]
pub struct LocalizeJson {
    /// Localised or not.
    pub status: AnswerStatus,
    /// Why not localised.
    pub reason: Option<String>,
    /// Why not localised, machine-readable (no_map_here, not_significant, …; the compact answer's code).
    pub reason_code: Option<&'static str>,
    /// With `return_matches`: the map landmarks the pose matched, in the tile's ENU frame.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub matches: Vec<MatchedJson>,
    /// Vehicle pose in the matched keyframe's LiDAR frame, 4×4 row-major.
    pub t_keyframe_from_vehicle: Option<Vec<f64>>,
    /// Vehicle pose in the tile's ENU frame, 4×4 row-major.
    pub t_tile_from_vehicle: Option<Vec<f64>>,
    /// WGS84 of the vehicle.
    pub lat: Option<f64>,
    /// WGS84 of the vehicle.
    pub lon: Option<f64>,
    /// Compass heading of the vehicle's x axis, degrees clockwise from north.
    pub heading_deg: Option<f64>,
    /// 6×6 row-major over x, y, z, roll, pitch, yaw (tile frame), m² and rad².
    pub covariance: Option<Vec<f64>>,
    /// 0–1.
    pub confidence: f64,
    /// Query objects explained by the pose.
    pub inliers: u32,
    /// ICP residual, metres.
    pub rmse_m: Option<f64>,
    /// Matched keyframe.
    pub keyframe: Option<u64>,
    /// Its tile (`z-x-y`).
    pub tile: Option<String>,
    /// Keyframes registered against.
    pub keyframes_tried: u32,
    /// A landmark map: the region registered against.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub region: Option<Region>,
    /// Planar distance from the request's fix to the answer, metres.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fix_error_m: Option<f64>,
    /// The answer lies beyond the fix's gate (`fix_gate_sigmas` × its
    /// stated σ): the vehicle's GNSS is off by more than it says.
    pub fix_inconsistent: bool,
    /// What decided the significance test.
    pub significance: SignificanceJson,
    /// Server time, ms.
    pub server_ms: f64,
    /// Server time per stage.
    pub times: Times,
    /// The client's request id, echoed.
    pub request_id: String,
    /// The client's timestamp, echoed.
    pub timestamp_ns: Option<i64>,
    /// The map version that answered (a counter of the map's writes).
    pub map_version: u64,
    /// In a cluster: the map stream's sequence this node had applied (how
    /// fresh the answer is).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub map_sequence: Option<u64>,
}

/// What decided an answer's significance test (docs/design.md).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SignificanceJson {
    /// log₁₀ of the number of false alarms (null without three units).
    pub log10_nfa: Option<f64>,
    /// Units of evidence within the radius that minimised it (objects; a
    /// row of vehicles as one).
    pub units: u32,
    /// That radius as a fraction of each object's inlier radius.
    pub radius_scale: f64,
    /// Lasting objects (poles, trunks, buildings…) the pose explains.
    pub lasting_inliers: u32,
}

fn pose16(p: Option<&Pose>) -> Option<Vec<f64>> {
    p.map(|p| pose_to_row_major(p).to_vec())
}

impl From<&LocalizeAnswer> for LocalizeJson {
    fn from(a: &LocalizeAnswer) -> Self {
        LocalizeJson {
            status: if a.localised { AnswerStatus::Localised } else { AnswerStatus::NotLocalised },
            reason: a.reason.clone(),
            reason_code: a.reason_code_text(),
            matches: a.matches.iter().map(|(p, c)| MatchedJson { x: p.x, y: p.y, z: p.z, class: c.id() }).collect(),
            t_keyframe_from_vehicle: pose16(a.t_keyframe_from_vehicle.as_ref()),
            t_tile_from_vehicle: pose16(a.t_tile_from_vehicle.as_ref()),
            lat: a.localised.then_some(a.lat),
            lon: a.localised.then_some(a.lon),
            heading_deg: a.localised.then_some(a.heading_deg),
            covariance: a.covariance.map(|c| c.transpose().iter().copied().collect()),
            confidence: a.confidence,
            inliers: a.inliers,
            rmse_m: a.rmse_m.is_finite().then_some(a.rmse_m),
            keyframe: a.keyframe,
            tile: a.tile.map(|t| t.to_string()),
            keyframes_tried: a.keyframes_tried,
            region: a.region,
            fix_error_m: a.fix_error_m,
            fix_inconsistent: a.fix_inconsistent,
            significance: SignificanceJson {
                log10_nfa: a.log10_nfa.is_finite().then_some(a.log10_nfa),
                units: a.nfa_units,
                radius_scale: a.nfa_radius_scale,
                lasting_inliers: a.lasting_inliers,
            },
            server_ms: a.times.total_ms,
            times: a.times,
            request_id: a.request_id.clone(),
            timestamp_ns: a.timestamp_ns,
            map_version: a.map_version,
            map_sequence: a.map_sequence,
        }
    }
}

/// One keyframe of `POST /v1/keyframes`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct KeyframeJson {
    /// The drive that recorded it: a keyframe is (drive, id). Keyframes of a
    /// named drive are fused when the drive ends (`close_drives`, or
    /// `drive_quiet_s` without an upload of it); without one, with their
    /// upload.
    #[serde(default)]
    #[schema(schema_with = crate::schema::drive_name)]
    pub drive: String,
    /// Id, unique in its drive: 0 to 2⁶³ − 1 (JavaScript clients: ids beyond 2⁵³ lose
    /// precision as JSON numbers).
    #[schema(schema_with = crate::schema::keyframe_id)]
    pub id: u64,
    /// WGS84 of the LiDAR origin.
    #[schema(schema_with = crate::schema::latitude)]
    pub lat: f64,
    /// WGS84 of the LiDAR origin.
    #[schema(schema_with = crate::schema::longitude)]
    pub lon: f64,
    /// Height, metres.
    #[schema(schema_with = crate::schema::height)]
    pub height_m: f64,
    /// Rotation ENU-from-LiDAR, (w, x, y, z), unit norm.
    #[schema(schema_with = crate::schema::quaternion)]
    pub q_wxyz: [f64; 4],
    /// Extraction-parameter fingerprint (16 hex digits).
    #[schema(schema_with = crate::schema::fingerprint)]
    pub extraction_fingerprint: Option<String>,
    /// The keyframe's objects, its LiDAR frame (at least one).
    #[schema(schema_with = crate::schema::keyframe_objects)]
    pub objects: Vec<JsonObject>,
}

/// Body of `POST /v1/keyframes`.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct UploadBody {
    /// The keyframes, stored atomically.
    pub keyframes: Vec<KeyframeJson>,
    /// Drives this upload ends: fused once its keyframes are written.
    #[serde(default)]
    #[schema(schema_with = crate::schema::close_drives)]
    pub close_drives: Vec<String>,
}

/// The answer of an upload.
pub type UploadJson = UploadOutcome;

/// One tile in `GET /v1/tiles`.
#[derive(Debug, Serialize, ToSchema)]
pub struct TileJson {
    /// `z-x-y`.
    pub key: String,
    /// Keyframes in it.
    pub keyframes: u32,
    /// Landmarks served in it (a landmark map).
    pub landmarks: u32,
    /// Bytes of their records.
    pub bytes: u64,
    /// WGS84 of its centre.
    pub lat: f64,
    /// WGS84 of its centre.
    pub lon: f64,
}

impl From<&TileStats> for TileJson {
    fn from(t: &TileStats) -> Self {
        let (lat, lon) = t.key.centre();
        TileJson { key: t.key.to_string(), keyframes: t.keyframes, landmarks: t.landmarks, bytes: t.bytes, lat, lon }
    }
}

/// `GET /v1/tiles`.
#[derive(Debug, Serialize, ToSchema)]
pub struct TileListJson {
    /// Every tile, in key order.
    pub tiles: Vec<TileJson>,
}

/// One keyframe in `GET /v1/tiles/{key}`.
#[derive(Debug, Serialize, ToSchema)]
pub struct KeyframeSummaryJson {
    /// Id.
    pub id: u64,
    /// WGS84 of the LiDAR origin.
    pub lat: f64,
    /// WGS84 of the LiDAR origin.
    pub lon: f64,
    /// Objects in its set.
    pub objects: u32,
    /// Pose of its LiDAR frame in the tile's ENU frame, 4×4 row-major.
    pub t_tile_from_keyframe: Vec<f64>,
}

/// Objects in an encoded set (0 if its header does not parse).
pub fn object_count(k: &StoredKeyframe) -> u32 {
    objloc_core::codec::decode_header(&k.objects).map(|(h, _)| h.count as u32).unwrap_or(0)
}

/// `GET /v1/tiles/{key}`.
#[derive(Debug, Serialize, ToSchema)]
pub struct TileDetailJson {
    /// `z-x-y`.
    pub key: String,
    /// Keyframes in it.
    pub keyframes: u32,
    /// Bytes of their records.
    pub bytes: u64,
    /// WGS84 of its centre.
    pub lat: f64,
    /// WGS84 of its centre.
    pub lon: f64,
    /// Its keyframes.
    pub keyframe_list: Vec<KeyframeSummaryJson>,
}

impl From<&TileDetail> for TileDetailJson {
    fn from(d: &TileDetail) -> Self {
        let t = TileJson::from(&d.stats);
        TileDetailJson {
            key: t.key,
            keyframes: t.keyframes,
            bytes: t.bytes,
            lat: t.lat,
            lon: t.lon,
            keyframe_list: d
                .keyframes
                .iter()
                .map(|k| KeyframeSummaryJson {
                    id: k.id,
                    lat: k.lat,
                    lon: k.lon,
                    objects: object_count(k),
                    t_tile_from_keyframe: pose_to_row_major(&k.t_tile_from_keyframe).to_vec(),
                })
                .collect(),
        }
    }
}

/// `DELETE /v1/tiles/{key}`.
#[derive(Debug, Serialize, ToSchema)]
pub struct DeletedJson {
    /// Keyframes removed.
    pub deleted: u32,
}

/// `DELETE /v1/drives/{name}`.
#[derive(Debug, Serialize, ToSchema)]
pub struct AbortedJson {
    /// Staged keyframes dropped (not fused).
    pub dropped: u32,
}

/// `GET /readyz`.
pub type ReadyJson = Readiness;
