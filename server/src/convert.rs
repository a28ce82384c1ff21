//! Conversions between the service's types and the protobuf messages, at
//! the gRPC edge (the JSON ones are in json.rs).

use objloc_core::extract::ExtractParams;
use objloc_core::io::pose_to_row_major;
use objloc_proto::v1 as pb;

use crate::json::object_count;
use crate::service::{
    Attitude, Fix, KeyframeRequest, LocalizeAnswer, LocalizeRequest, ObjectsPayload, Prior, QueryWindow, Stats,
    StreamOdometry,
};
use crate::store::{StoredKeyframe, TileStats};

/// Row-major 4×4 of a pose, or empty.
pub fn pose16(p: Option<&objloc_core::Pose>) -> Vec<f64> {
    p.map(|p| pose_to_row_major(p).to_vec()).unwrap_or_default()
}

/// A localisation request (a stream's `prior` with it).
pub fn localize_request(req: pb::LocalizeRequest, prior: Option<Prior>) -> LocalizeRequest {
    LocalizeRequest {
        objects: ObjectsPayload::Encoded(req.objects.map(|o| o.payload).unwrap_or_default()),
        fix: req.fix.map(|f| Fix { lat: f.lat, lon: f.lon, accuracy_m: f.accuracy_m, heading_deg: f.heading_deg }),
        request_id: req.request_id,
        timestamp_ns: req.timestamp_ns,
        extraction_fingerprint: req.extraction_fingerprint,
        prior,
        attitude: req.attitude.map(|a| Attitude {
            roll_deg: a.roll_deg,
            pitch_deg: a.pitch_deg,
            sigma_deg: a.sigma_deg,
        }),
        window: req.window.map(|w| QueryWindow {
            window_m: w.window_m,
            scans: w.scans,
            odometry_sigma_pct: w.odometry_sigma_pct,
        }),
        odometry: req.odometry.map(|o| StreamOdometry {
            t_odom_from_vehicle: o.t_odom_from_vehicle,
            window_m: o.window_m,
            odometry_sigma_pct: o.odometry_sigma_pct,
        }),
        return_matches: req.return_matches,
    }
}

/// The gRPC response of an answer.
pub fn localize_response(a: &LocalizeAnswer) -> pb::LocalizeResponse {
    pb::LocalizeResponse {
        status: if a.localised {
            pb::localize_response::Status::Localised
        } else {
            pb::localize_response::Status::NotLocalised
        } as i32,
        reason: a.reason.clone().unwrap_or_default(),
        reason_code: a.reason_code_text().unwrap_or_default().to_string(),
        matches: a
            .matches
            .iter()
            .map(|(p, class)| pb::MatchedLandmark { x: p.x, y: p.y, z: p.z, class: u32::from(class.id()) })
            .collect(),
        t_keyframe_from_vehicle: pose16(a.t_keyframe_from_vehicle.as_ref()),
        t_tile_from_vehicle: pose16(a.t_tile_from_vehicle.as_ref()),
        lat: a.lat,
        lon: a.lon,
        heading_deg: a.heading_deg,
        covariance: a.covariance.map(|c| c.transpose().iter().copied().collect()).unwrap_or_default(),
        confidence: a.confidence,
        inliers: a.inliers,
        rmse_m: if a.rmse_m.is_finite() { a.rmse_m } else { 0.0 },
        keyframe: a.keyframe.unwrap_or(0),
        tile: a.tile.map(|t| t.to_string()).unwrap_or_default(),
        server_ms: a.times.total_ms,
        times: Some(pb::StageTimes {
            decode_ms: a.times.decode_ms,
            lookup_ms: a.times.lookup_ms,
            register_ms: a.times.register_ms,
            total_ms: a.times.total_ms,
        }),
        request_id: a.request_id.clone(),
        timestamp_ns: a.timestamp_ns,
        keyframes_tried: a.keyframes_tried,
        used_prior: a.used_prior,
        compact: Default::default(),
        map_version: a.map_version,
        map_sequence: a.map_sequence.unwrap_or(0),
        error: None,
        fix_error_m: a.fix_error_m,
        fix_inconsistent: a.fix_inconsistent,
        log10_nfa: a.log10_nfa.is_finite().then_some(a.log10_nfa),
        nfa_units: a.nfa_units,
        nfa_radius_scale: a.nfa_radius_scale,
        lasting_inliers: a.lasting_inliers,
    }
}

/// The gRPC response of an answer in its compact form only.
///
/// # Errors
/// A pose beyond the compact layout's range (see core/src/codec/answer.rs).
pub fn compact_response(a: &LocalizeAnswer) -> Result<pb::LocalizeResponse, crate::error::ServiceError> {
    let bytes = objloc_core::codec::answer::encode_answer(&a.compact())
        .map_err(|e| crate::error::ServiceError::Internal(format!("compact answer: {e}")))?;
    Ok(pb::LocalizeResponse { compact: bytes, ..Default::default() })
}

/// A stream's answer to an item it refused.
pub fn item_error(e: &crate::error::ServiceError) -> pb::LocalizeResponse {
    pb::LocalizeResponse {
        status: pb::localize_response::Status::NotLocalised as i32,
        reason: e.to_string(),
        error: Some(pb::ItemError { code: e.grpc_code() as i32, kind: e.kind().to_string(), message: e.to_string() }),
        ..Default::default()
    }
}

/// A keyframe of an upload.
pub fn keyframe_request(k: pb::Keyframe) -> KeyframeRequest {
    KeyframeRequest {
        drive: k.drive,
        id: k.id,
        objects: ObjectsPayload::Encoded(k.objects.map(|o| o.payload).unwrap_or_default()),
        lat: k.lat,
        lon: k.lon,
        height_m: k.height_m,
        q_wxyz: [k.qw, k.qx, k.qy, k.qz],
        extraction_fingerprint: k.extraction_fingerprint,
    }
}

/// A tile summary on the wire.
pub fn tile_summary(t: &TileStats) -> pb::TileSummary {
    let (lat, lon) = t.key.centre();
    pb::TileSummary { key: t.key.to_string(), keyframes: t.keyframes, bytes: t.bytes, lat, lon, landmarks: t.landmarks }
}

/// A keyframe summary on the wire.
pub fn keyframe_summary(k: &StoredKeyframe) -> pb::KeyframeSummary {
    pb::KeyframeSummary {
        id: k.id,
        lat: k.lat,
        lon: k.lon,
        objects: object_count(k),
        t_tile_from_keyframe: pose16(Some(&k.t_tile_from_keyframe)),
    }
}

/// Stats on the wire.
pub fn stats(s: &Stats) -> pb::StatsResponse {
    pb::StatsResponse {
        tiles: s.tiles,
        keyframes: s.keyframes,
        bytes: s.bytes,
        label_set_version: u32::from(s.label_set_version),
        extraction_fingerprint: s.extraction_fingerprint.map(ExtractParams::fingerprint_text).unwrap_or_default(),
        map_kind: s.map_kind.to_string(),
        landmarks: s.landmarks,
        mapped_km: s.mapped_km,
        map_bytes: s.map_bytes,
        bookkeeping_bytes: s.bookkeeping_bytes,
        map_bytes_per_km: s.map_bytes_per_km,
        map_id: s.map_id.clone(),
        map_digest: s.map_digest.clone(),
        open_drives: s.drives.open,
        staged_keyframes: s.drives.staged,
        drives: s.drives.known,
    }
}
