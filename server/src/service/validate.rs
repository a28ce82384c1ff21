//! The checks every request's content goes through, once, whatever the
//! transport: size, codec, object count, label set, coordinates, the fix.

use objloc_core::codec::{decode, MAX_ABS_COORD_M};
use objloc_core::geo::{valid_lat_lon, MAX_LAT_DEG};
use objloc_core::{Class, Object, ObjectSet, LABEL_SET_VERSION};

use super::request::{
    Attitude, Fix, JsonObject, ObjectsPayload, QueryWindow, DEFAULT_ODOMETRY_SIGMA_PCT, MAX_ATTITUDE_DEG,
    MAX_ATTITUDE_SIGMA_DEG, MIN_ATTITUDE_SIGMA_DEG,
};
use crate::error::ServiceError;
use crate::store::MAX_DRIVE_NAME;

/// The limits a set is checked against.
#[derive(Debug, Clone, Copy)]
pub struct SetLimits {
    /// Largest encoded set, bytes.
    pub max_bytes: usize,
    /// Most objects.
    pub max_objects: usize,
    /// The map's label-set version, once it has one.
    pub map_label_set: Option<u16>,
}

/// Decodes and checks a set as it came from a transport.
///
/// # Errors
/// Size, decoding, coordinate, class, object-count or label-set violations, named.
pub fn object_set(payload: &ObjectsPayload, limits: &SetLimits) -> Result<ObjectSet, ServiceError> {
    let set = match payload {
        ObjectsPayload::Encoded(bytes) => {
            if bytes.len() > limits.max_bytes {
                return Err(ServiceError::TooLarge { size: bytes.len(), limit: limits.max_bytes });
            }
            decode(bytes).map_err(|e| ServiceError::InvalidArgument(format!("object set: {e}")))?
        }
        ObjectsPayload::Json(objects) => {
            if objects.len() > limits.max_objects {
                return Err(too_many(objects.len(), limits.max_objects));
            }
            from_json(objects)?
        }
    };
    if set.len() > limits.max_objects {
        return Err(too_many(set.len(), limits.max_objects));
    }
    if set.label_set_version != LABEL_SET_VERSION {
        return Err(ServiceError::LabelSetMismatch(format!(
            "the set uses label set {}, this server {LABEL_SET_VERSION}",
            set.label_set_version
        )));
    }
    if let Some(map) = limits.map_label_set.filter(|m| *m != set.label_set_version) {
        return Err(ServiceError::LabelSetMismatch(format!(
            "the set uses label set {}, the map {map}",
            set.label_set_version
        )));
    }
    Ok(set)
}

/// Checks a drive name: empty (the unnamed drive), or 1 to
/// [`MAX_DRIVE_NAME`] bytes of letters, digits and `. _ - :` (it is a
/// store key, a log field and a file-name part).
///
/// # Errors
/// A longer name or another character, named.
pub fn drive_name(name: &str) -> Result<(), ServiceError> {
    if name.len() > MAX_DRIVE_NAME {
        return Err(ServiceError::InvalidArgument(format!(
            "drive name of {} bytes is longer than {MAX_DRIVE_NAME}",
            name.len()
        )));
    }
    if let Some(c) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-' | ':'))) {
        return Err(ServiceError::InvalidArgument(format!(
            "drive name {name:?} has {c:?}: use letters, digits and . _ - :"
        )));
    }
    Ok(())
}

fn too_many(n: usize, limit: usize) -> ServiceError {
    ServiceError::InvalidArgument(format!("{n} objects exceed the limit of {limit}"))
}

/// A set from JSON objects (SemanticKITTI ids).
fn from_json(objects: &[JsonObject]) -> Result<ObjectSet, ServiceError> {
    let mut out = Vec::with_capacity(objects.len());
    for (index, o) in objects.iter().enumerate() {
        let class = Class::from_raw_label(o.class).ok_or_else(|| {
            ServiceError::InvalidArgument(format!(
                "objects[{index}]: class {} is not a SemanticKITTI id of label set {LABEL_SET_VERSION}",
                o.class
            ))
        })?;
        for (v, axis) in [(o.x, "x"), (o.y, "y"), (o.z, "z")] {
            if !v.is_finite() || v.abs() > f64::from(MAX_ABS_COORD_M) {
                return Err(ServiceError::InvalidArgument(format!(
                    "objects[{index}].{axis} = {v} is not a finite coordinate within ±{MAX_ABS_COORD_M} m"
                )));
            }
        }
        out.push(Object { position_m: [o.x as f32, o.y as f32, o.z as f32], class });
    }
    Ok(ObjectSet::new(out))
}

/// Largest accepted fix accuracy, metres: beyond it the search area would
/// span dozens of tiles.
pub const MAX_ACCURACY_M: f64 = 1000.0;

/// Checks a fix.
///
/// # Errors
/// A missing fix, a position off the WGS84 range, an accuracy outside
/// (0, [`MAX_ACCURACY_M`]] or a heading outside [0, 360).
pub fn fix(fix: Option<Fix>) -> Result<Fix, ServiceError> {
    let fix = fix.ok_or_else(|| ServiceError::InvalidArgument("missing fix".into()))?;
    if !valid_lat_lon(fix.lat, fix.lon) {
        return Err(ServiceError::InvalidArgument(format!(
            "fix lat {} lon {} is not a valid WGS84 position",
            fix.lat, fix.lon
        )));
    }
    fix_parts(None, None, fix.accuracy_m, fix.heading_deg)?;
    Ok(fix)
}

/// The vehicle's attitude from its parts: none, or roll and pitch together
/// (each within ±45°) with an optional σ in [0.005, 10]°.
///
/// # Errors
/// One of roll and pitch without the other, a σ without them, a value out
/// of range, named.
pub fn attitude_parts(
    roll_deg: Option<f64>,
    pitch_deg: Option<f64>,
    sigma_deg: Option<f64>,
) -> Result<Option<Attitude>, ServiceError> {
    let bad = |m: &str| Err(ServiceError::InvalidArgument(m.to_string()));
    let (roll_deg, pitch_deg) = match (roll_deg, pitch_deg) {
        (None, None) if sigma_deg.is_none() => return Ok(None),
        (Some(r), Some(p)) => (r, p),
        _ => return bad("an attitude needs both roll_deg and pitch_deg"),
    };
    if ![roll_deg, pitch_deg].iter().all(|a| a.is_finite() && a.abs() <= MAX_ATTITUDE_DEG) {
        return bad(&format!("roll_deg and pitch_deg must be within ±{MAX_ATTITUDE_DEG}°"));
    }
    if sigma_deg.is_some_and(|s| !(MIN_ATTITUDE_SIGMA_DEG..=MAX_ATTITUDE_SIGMA_DEG).contains(&s)) {
        return bad(&format!(
            "attitude_sigma_deg must be within [{MIN_ATTITUDE_SIGMA_DEG}, {MAX_ATTITUDE_SIGMA_DEG}]° (the best IMU's roll and pitch to a consumer one's)"
        ));
    }
    Ok(Some(Attitude { roll_deg, pitch_deg, sigma_deg }))
}

/// A local-map window from its parts (an HTTP query string): none, or a
/// length and a scan count together, with an optional odometry error (1 %
/// when absent).
///
/// # Errors
/// A length without a count or the other way round, a value out of range.
pub fn window_parts(
    window_m: Option<f64>,
    scans: Option<f64>,
    odometry_sigma_pct: Option<f64>,
) -> Result<Option<QueryWindow>, ServiceError> {
    match (window_m, scans) {
        (None, None) if odometry_sigma_pct.is_none() => Ok(None),
        (Some(window_m), Some(scans)) => {
            if !(scans.fract() == 0.0 && (1.0..=f64::from(u32::MAX)).contains(&scans)) {
                return Err(ServiceError::InvalidArgument(format!("window_scans = {scans} is not a count ≥ 1")));
            }
            let odometry_sigma_pct = odometry_sigma_pct.unwrap_or(DEFAULT_ODOMETRY_SIGMA_PCT);
            window(QueryWindow { window_m, scans: scans as u32, odometry_sigma_pct }).map(Some)
        }
        _ => Err(ServiceError::InvalidArgument("a window needs both window_m and window_scans".into())),
    }
}

/// A local-map window, checked.
///
/// # Errors
/// A length outside (0, 200] m, no scans, an odometry error outside [0, 10] %.
pub fn window(w: QueryWindow) -> Result<QueryWindow, ServiceError> {
    w.check().map_err(ServiceError::InvalidArgument)?;
    Ok(w)
}

/// Checks whichever parts of a fix are given (each on its own: an HTTP
/// query string may carry some of them).
///
/// # Errors
/// The first part out of range, named.
pub fn fix_parts(
    lat: Option<f64>,
    lon: Option<f64>,
    accuracy_m: Option<f64>,
    heading_deg: Option<f64>,
) -> Result<(), ServiceError> {
    if lat.is_some_and(|v| !valid_lat_lon(v, 0.0)) {
        return Err(ServiceError::InvalidArgument(format!("lat must be within ±{MAX_LAT_DEG}°")));
    }
    if lon.is_some_and(|v| !valid_lat_lon(0.0, v)) {
        return Err(ServiceError::InvalidArgument("lon must be within ±180°".into()));
    }
    if accuracy_m.is_some_and(|a| !(a.is_finite() && a > 0.0 && a <= MAX_ACCURACY_M)) {
        return Err(ServiceError::InvalidArgument(format!("accuracy_m must be in (0, {MAX_ACCURACY_M}]")));
    }
    if heading_deg.is_some_and(|h| !(h.is_finite() && (0.0..360.0).contains(&h))) {
        return Err(ServiceError::InvalidArgument("heading_deg must be in [0, 360)".into()));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use objloc_core::codec::{encode, Codec};

    use super::*;

    const LIMITS: SetLimits = SetLimits { max_bytes: 1000, max_objects: 3, map_label_set: None };

    fn pole(x: f64) -> JsonObject {
        JsonObject { x, y: 0.0, z: 0.0, class: 80 }
    }

    #[test]
    fn both_payloads_give_the_same_set_and_the_same_limits() {
        let json = ObjectsPayload::Json(vec![pole(1.0), pole(2.0)]);
        let set = object_set(&json, &LIMITS).unwrap();
        let encoded = ObjectsPayload::Encoded(encode(&set, Codec::Wire13).unwrap().into());
        assert_eq!(object_set(&encoded, &LIMITS).unwrap(), set);
        let four = ObjectSet::new(vec![set.objects[0]; 4]);
        for p in [
            ObjectsPayload::Json(vec![pole(1.0); 4]),
            ObjectsPayload::Encoded(encode(&four, Codec::Wire13).unwrap().into()),
        ] {
            assert!(object_set(&p, &LIMITS).unwrap_err().to_string().contains("4 objects exceed the limit of 3"));
        }
        let big = ObjectsPayload::Encoded(vec![0u8; 1001].into());
        assert!(matches!(object_set(&big, &LIMITS), Err(ServiceError::TooLarge { size: 1001, limit: 1000 })));
    }

    #[test]
    fn bad_objects_are_named() {
        let e = object_set(&ObjectsPayload::Json(vec![pole(1.0), JsonObject { class: 7, ..pole(1.0) }]), &LIMITS);
        assert!(e.unwrap_err().to_string().contains("objects[1]: class 7"));
        let e = object_set(&ObjectsPayload::Json(vec![pole(f64::NAN)]), &LIMITS);
        assert!(e.unwrap_err().to_string().contains("objects[0].x"));
        let e = object_set(&ObjectsPayload::Encoded(b"OLxx".to_vec().into()), &LIMITS);
        assert!(matches!(e, Err(ServiceError::InvalidArgument(m)) if m.starts_with("object set:")));
        let other_map = SetLimits { map_label_set: Some(LABEL_SET_VERSION + 1), ..LIMITS };
        assert!(matches!(
            object_set(&ObjectsPayload::Json(vec![pole(1.0)]), &other_map),
            Err(ServiceError::LabelSetMismatch(_))
        ));
    }

    #[test]
    fn fixes_are_checked() {
        let ok = Fix { lat: 49.0, lon: 8.4, accuracy_m: Some(5.0), heading_deg: Some(90.0) };
        assert_eq!(fix(Some(ok)).unwrap(), ok);
        assert!(fix(None).unwrap_err().to_string().contains("missing fix"));
        for bad in [
            Fix { lat: 91.0, ..ok },
            Fix { lon: f64::NAN, ..ok },
            Fix { accuracy_m: Some(0.0), ..ok },
            Fix { accuracy_m: Some(1e6), ..ok },
            Fix { heading_deg: Some(360.0), ..ok },
            Fix { heading_deg: Some(f64::INFINITY), ..ok },
        ] {
            assert!(matches!(fix(Some(bad)), Err(ServiceError::InvalidArgument(_))), "{bad:?}");
        }
    }
}
