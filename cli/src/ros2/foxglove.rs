//! Foxglove's own schemas, JSON-encoded (`jsonschema` schema records): a
//! drive's objects as spheres (`foxglove.SceneUpdate`) and fixes on a map
//! (`foxglove.LocationFix`), which Foxglove draws by schema name; and
//! objloc's answer per scan (`objloc.Answer`), the refusals with their reason.
//! The schemas state the fields objloc writes, as Foxglove's definitions
//! name them.

use serde_json::{json, Value};

/// `{"sec", "nsec"}` of a stamp in nanoseconds.
pub fn time(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn time_schema() -> Value {
    json!({"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}})
}

fn vector3_schema() -> Value {
    json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}})
}

fn color_schema() -> Value {
    json!({"type": "object", "properties": {"r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}}})
}

fn pose_schema() -> Value {
    json!({"type": "object", "properties": {
        "position": vector3_schema(),
        "orientation": {"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}}
    }})
}

/// `foxglove.LocationFix`.
pub fn location_fix_schema() -> Value {
    json!({
        "title": "foxglove.LocationFix",
        "description": "A navigation satellite fix for any Global Navigation Satellite System",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "frame_id": {"type": "string"},
            "latitude": {"type": "number"},
            "longitude": {"type": "number"},
            "altitude": {"type": "number"},
            "position_covariance": {"type": "array", "items": {"type": "number"}, "minItems": 9, "maxItems": 9},
            "position_covariance_type": {"type": "integer", "oneOf": [
                {"title": "UNKNOWN", "const": 0}, {"title": "APPROXIMATED", "const": 1},
                {"title": "DIAGONAL_KNOWN", "const": 2}, {"title": "KNOWN", "const": 3}]},
            "color": color_schema()
        }
    })
}

/// A `foxglove.LocationFix` message: a fix with a horizontal σ (diagonal
/// covariance; height unknown, so its variance is left large).
pub fn location_fix(ns: u64, lat: f64, lon: f64, sigma_m: Option<f64>, rgba: [f64; 4]) -> Value {
    let (cov, kind) = match sigma_m {
        Some(s) => (vec![s * s, 0.0, 0.0, 0.0, s * s, 0.0, 0.0, 0.0, 1e6], 2),
        None => (vec![0.0; 9], 0),
    };
    json!({
        "timestamp": time(ns), "frame_id": "gps", "latitude": lat, "longitude": lon, "altitude": 0.0,
        "position_covariance": cov, "position_covariance_type": kind,
        "color": {"r": rgba[0], "g": rgba[1], "b": rgba[2], "a": rgba[3]}
    })
}

/// `foxglove.SceneUpdate` (the sphere primitives objloc draws).
pub fn scene_update_schema() -> Value {
    let sphere = json!({"type": "object", "properties": {"pose": pose_schema(), "size": vector3_schema(), "color": color_schema()}});
    let entity = json!({"type": "object", "properties": {
        "timestamp": time_schema(), "frame_id": {"type": "string"}, "id": {"type": "string"},
        "lifetime": time_schema(), "frame_locked": {"type": "boolean"},
        "metadata": {"type": "array", "items": {"type": "object", "properties": {"key": {"type": "string"}, "value": {"type": "string"}}}},
        "arrows": {"type": "array"}, "cubes": {"type": "array"}, "spheres": {"type": "array", "items": sphere},
        "cylinders": {"type": "array"}, "lines": {"type": "array"}, "triangles": {"type": "array"},
        "texts": {"type": "array"}, "models": {"type": "array"}
    }});
    json!({
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object"}},
            "entities": {"type": "array", "items": entity}
        }
    })
}

/// One entity of spheres (centre, RGBA) in `frame_id`, replacing the
/// previous entity of the same id.
pub fn spheres(ns: u64, frame_id: &str, id: &str, centres: &[([f64; 3], [f64; 4])], diameter_m: f64) -> Value {
    let spheres: Vec<Value> = centres
        .iter()
        .map(|(p, c)| {
            json!({
                "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                "size": {"x": diameter_m, "y": diameter_m, "z": diameter_m},
                "color": {"r": c[0], "g": c[1], "b": c[2], "a": c[3]}
            })
        })
        .collect();
    json!({
        "deletions": [],
        "entities": [{
            "timestamp": time(ns), "frame_id": frame_id, "id": id, "lifetime": time(0), "frame_locked": false,
            "metadata": [], "arrows": [], "cubes": [], "spheres": spheres, "cylinders": [], "lines": [],
            "triangles": [], "texts": [], "models": []
        }]
    })
}

/// `objloc.Answer`: the server's answer to one scan of a replay.
pub fn answer_schema() -> Value {
    json!({
        "title": "objloc.Answer",
        "description": "objloc's answer to one scan: localised with a pose, or refused with the server's reason",
        "type": "object",
        "properties": {
            "timestamp": time_schema(),
            "scan": {"type": "integer"},
            "status": {"type": "string", "enum": ["localised", "not_localised", "error"]},
            "reason": {"type": "string"},
            "lat": {"type": "number"}, "lon": {"type": "number"}, "heading_deg": {"type": "number"},
            "tile": {"type": "string"},
            "inliers": {"type": "integer"},
            "log10_nfa": {"type": ["number", "null"]},
            "fix_error_m": {"type": ["number", "null"]},
            "objects": {"type": "integer"},
            "matched_landmarks": {"type": "integer"},
            "request_bytes": {"type": "integer"},
            "latency_ms": {"type": "number"},
            "error_planar_m": {"type": ["number", "null"]},
            "error_yaw_deg": {"type": ["number", "null"]}
        }
    })
}
