//! What the transports hand the service: requests in a transport-neutral
//! form. Objects arrive as they were sent — encoded bytes or JSON objects —
//! and the service decodes and checks them, once, for every transport.

use objloc_core::keyframe::KeyframeUpload;
use serde::Deserialize;

use super::prior::Prior;

/// A rough GNSS fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    /// WGS84 degrees.
    pub lat: f64,
    /// WGS84 degrees.
    pub lon: f64,
    /// Horizontal accuracy (1σ), metres; the settings' default when absent.
    pub accuracy_m: Option<f64>,
    /// Compass heading of the vehicle's x axis, degrees clockwise from
    /// north, when the vehicle knows it: answers that disagree with it by more
    /// than `3 · heading_sigma_deg` (settings) are refused.
    pub heading_deg: Option<f64>,
}

/// The vehicle's roll and pitch (an IMU's): its LiDAR frame against the
/// local level, R_enu_from_lidar = Rz(yaw)·Ry(pitch)·Rx(roll).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    /// Degrees, within ±45.
    pub roll_deg: f64,
    /// Degrees, within ±45.
    pub pitch_deg: f64,
    /// 1σ of each, degrees ([`MIN_ATTITUDE_SIGMA_DEG`]–10; [`DEFAULT_ATTITUDE_SIGMA_DEG`] when absent).
    pub sigma_deg: Option<f64>,
}

/// An attitude's σ when the vehicle states none, degrees (a consumer IMU's
/// roll and pitch).
pub const DEFAULT_ATTITUDE_SIGMA_DEG: f64 = 0.5;
/// Largest roll or pitch accepted, degrees (a vehicle on a road).
pub const MAX_ATTITUDE_DEG: f64 = 45.0;
/// Smallest attitude σ accepted, degrees: a navigation-grade INS's roll and
/// pitch (~0.005–0.01°); below it a σ is a claim no IMU makes, and σ = 0
/// would make the pose covariance singular.
pub const MIN_ATTITUDE_SIGMA_DEG: f64 = 0.005;
/// Largest attitude σ accepted, degrees.
pub const MAX_ATTITUDE_SIGMA_DEG: f64 = 10.0;

impl Attitude {
    /// The rotation that levels the vehicle's frame (keeps its yaw).
    pub fn t_level_from_vehicle(&self) -> objloc_core::Pose {
        objloc_core::registration::t_level_from_tilted(self.roll_deg.to_radians(), self.pitch_deg.to_radians())
    }
}

/// One object of a JSON request.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JsonObject {
    /// Metres, the scan's LiDAR frame (x forward).
    #[schema(schema_with = crate::schema::coordinate)]
    pub x: f64,
    /// Metres.
    #[schema(schema_with = crate::schema::coordinate)]
    pub y: f64,
    /// Metres (z up).
    #[schema(schema_with = crate::schema::coordinate)]
    pub z: f64,
    /// SemanticKITTI id (e.g. 80 pole, 10 car).
    #[schema(schema_with = crate::schema::class_id)]
    pub class: u16,
}

/// An object set as a transport received it.
#[derive(Debug, Clone)]
pub enum ObjectsPayload {
    /// An encoded set (`core`'s codec header + body).
    Encoded(bytes::Bytes),
    /// Objects given one by one (HTTP JSON).
    Json(Vec<JsonObject>),
}

/// A localisation request.
#[derive(Debug, Clone)]
pub struct LocalizeRequest {
    /// The vehicle's objects in its LiDAR frame.
    pub objects: ObjectsPayload,
    /// The fix (`None`: the request had none, refused).
    pub fix: Option<Fix>,
    /// The client's id for this request, echoed.
    pub request_id: String,
    /// The vehicle's timestamp, echoed; a stream's prior ages by it.
    pub timestamp_ns: Option<i64>,
    /// Fingerprint of the extraction parameters, when the vehicle says.
    pub extraction_fingerprint: Option<u64>,
    /// A stream's previous localised position, if any.
    pub prior: Option<Prior>,
    /// The vehicle's roll and pitch, when it knows them.
    pub attitude: Option<Attitude>,
    /// The set is a local map of this window (objloc-client's `LocalMap`).
    pub window: Option<QueryWindow>,
    /// A stream's item: this scan's odometry pose (the stream keeps the window).
    pub odometry: Option<StreamOdometry>,
    /// Answer with the landmarks the pose matched (landmark maps).
    pub return_matches: bool,
}

/// A stream item's odometry: the scan's pose in the vehicle's odometry
/// frame, and the window the stream keeps.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamOdometry {
    /// Row-major 4×4 (as sent; checked when used).
    pub t_odom_from_vehicle: Vec<f64>,
    /// Travel the window keeps, metres (default [`objloc_core::landmark::local_map::DEFAULT_WINDOW_M`]).
    pub window_m: Option<f64>,
    /// The odometry's error, % of distance (default [`DEFAULT_ODOMETRY_SIGMA_PCT`]).
    pub odometry_sigma_pct: Option<f64>,
}

pub use objloc_core::landmark::local_map::{DEFAULT_ODOMETRY_SIGMA_PCT, MAX_ODOMETRY_SIGMA_PCT, MAX_WINDOW_M};
/// How a local-map query was built (the core's [`objloc_core::landmark::Window`]).
pub use objloc_core::landmark::Window as QueryWindow;

/// Largest keyframe id (2⁶³ − 1): the OpenAPI document's `int64`, and
/// what every transport accepts (gRPC's `uint64` included). JSON numbers
/// beyond 2⁵³ lose precision in JavaScript clients.
pub const MAX_KEYFRAME_ID: u64 = i64::MAX as u64;

/// One keyframe of an upload.
#[derive(Debug, Clone)]
pub struct KeyframeRequest {
    /// The drive that recorded it (empty: unnamed, fused with its upload).
    pub drive: String,
    /// Unique in its drive.
    pub id: u64,
    /// Its object set.
    pub objects: ObjectsPayload,
    /// WGS84 of the LiDAR origin.
    pub lat: f64,
    /// WGS84 of the LiDAR origin.
    pub lon: f64,
    /// Height, m.
    pub height_m: f64,
    /// Rotation ENU-from-LiDAR (w, x, y, z).
    pub q_wxyz: [f64; 4],
    /// Fingerprint of the extraction parameters, when the uploader says.
    pub extraction_fingerprint: Option<u64>,
}

impl From<KeyframeUpload> for KeyframeRequest {
    fn from(k: KeyframeUpload) -> Self {
        KeyframeRequest {
            drive: k.drive,
            id: k.id,
            objects: ObjectsPayload::Encoded(k.objects.into()),
            lat: k.lat,
            lon: k.lon,
            height_m: k.height_m,
            q_wxyz: k.q_wxyz,
            extraction_fingerprint: k.extraction_fingerprint,
        }
    }
}
