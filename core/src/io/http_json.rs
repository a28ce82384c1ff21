//! The HTTP API's JSON shapes (DESIGN.md) of what core knows: an object set,
//! a localisation body, an upload keyframe, the pose of an answer. One place
//! for the tools and tests that speak JSON to a server.

use serde_json::{json, Value};

use crate::codec::{decode, CodecError};
use crate::keyframe::KeyframeUpload;
use crate::{ObjectSet, Pose};

/// `[{"x", "y", "z", "class"}, …]`: a set's objects (class = SemanticKITTI id).
pub fn objects(set: &ObjectSet) -> Value {
    Value::Array(
        set.objects
            .iter()
            .map(|o| json!({"x": o.position_m[0], "y": o.position_m[1], "z": o.position_m[2], "class": o.class.id()}))
            .collect(),
    )
}

/// A `POST /v1/localize` JSON body: `set` seen at fix (`lat`, `lon`), σ `accuracy_m`.
pub fn localize_body(set: &ObjectSet, lat: f64, lon: f64, accuracy_m: f64) -> Value {
    json!({"lat": lat, "lon": lon, "accuracy_m": accuracy_m, "objects": objects(set)})
}

/// One keyframe of a `POST /v1/keyframes` body (`drive` only when named).
///
/// # Errors
/// Its encoded objects do not decode.
pub fn keyframe(k: &KeyframeUpload) -> Result<Value, CodecError> {
    let set = decode(&k.objects)?;
    let mut v = json!({"id": k.id, "lat": k.lat, "lon": k.lon, "height_m": k.height_m, "q_wxyz": k.q_wxyz,
                       "objects": objects(&set)});
    if !k.drive.is_empty() {
        v["drive"] = json!(k.drive);
    }
    Ok(v)
}

/// An answer's `t_tile_from_vehicle` (absent: not localised).
pub fn answer_pose(answer: &Value) -> Option<Pose> {
    let values: Vec<f64> =
        answer.get("t_tile_from_vehicle")?.as_array()?.iter().map(Value::as_f64).collect::<Option<_>>()?;
    crate::io::pose_from_row_major(&values).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{encode, Codec};
    use crate::{Class, Object};

    #[test]
    fn a_keyframe_and_an_answer_round_trip_through_their_json() {
        let set = ObjectSet::new(vec![Object { position_m: [1.5, -2.0, 0.25], class: Class::from_id(80).unwrap() }]);
        let k = KeyframeUpload {
            drive: "d1".into(),
            id: 4,
            objects: encode(&set, Codec::Wire13).unwrap(),
            lat: 49.0,
            lon: 8.4,
            height_m: 1.0,
            q_wxyz: [1.0, 0.0, 0.0, 0.0],
            extraction_fingerprint: None,
        };
        let v = keyframe(&k).unwrap();
        assert_eq!((v["drive"].as_str(), v["objects"][0]["class"].as_u64()), (Some("d1"), Some(80)));
        assert!(keyframe(&KeyframeUpload { drive: String::new(), ..k }).unwrap().get("drive").is_none());
        let identity: Vec<f64> = Pose::identity().to_homogeneous().transpose().iter().copied().collect();
        assert_eq!(answer_pose(&json!({"t_tile_from_vehicle": identity})), Some(Pose::identity()));
        assert_eq!(answer_pose(&json!({"status": "not_localised"})), None);
    }
}
