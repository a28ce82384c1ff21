//! JSON Schemas of the values the server checks, built from the constants
//! the checks use (`objloc_core` and `service::validate`), so the OpenAPI
//! document states exactly what is accepted — no second copy to drift.

use objloc_core::codec::MAX_ABS_COORD_M;
use objloc_core::geo::{MAX_LAT_DEG, TILE_KEY_PATTERN};
use utoipa::openapi::schema::{Object, ObjectBuilder, SchemaType, Type};

use crate::service::validate::MAX_ACCURACY_M;

fn number(nullable: bool) -> ObjectBuilder {
    let t = if nullable { SchemaType::from_iter([Type::Number, Type::Null]) } else { SchemaType::Type(Type::Number) };
    ObjectBuilder::new().schema_type(t)
}

/// An object coordinate, metres: finite, within ±`MAX_ABS_COORD_M`.
pub fn coordinate() -> Object {
    let m = f64::from(MAX_ABS_COORD_M);
    number(false).minimum(Some(-m)).maximum(Some(m)).build()
}

/// WGS84 latitude within Web Mercator's range.
pub fn latitude() -> Object {
    number(false).minimum(Some(-MAX_LAT_DEG)).maximum(Some(MAX_LAT_DEG)).build()
}

/// A keyframe's height, metres: within ±`MAX_ABS_HEIGHT_M`.
pub fn height() -> Object {
    let m = objloc_core::geo::MAX_ABS_HEIGHT_M;
    number(false).minimum(Some(-m)).maximum(Some(m)).build()
}

/// A keyframe's objects: at least one (an empty keyframe cannot be matched).
pub fn keyframe_objects() -> utoipa::openapi::schema::Array {
    utoipa::openapi::schema::ArrayBuilder::new()
        .items(utoipa::openapi::RefOr::Ref(utoipa::openapi::Ref::from_schema_name("JsonObject")))
        .min_items(Some(1))
        .build()
}

/// WGS84 longitude.
pub fn longitude() -> Object {
    number(false).minimum(Some(-180.0)).maximum(Some(180.0)).build()
}

/// A fix's accuracy, metres, in (0, `MAX_ACCURACY_M`], or null.
pub fn accuracy() -> Object {
    number(true).exclusive_minimum(Some(0.0)).maximum(Some(MAX_ACCURACY_M)).build()
}

/// A compass heading in [0, 360), or null.
pub fn heading() -> Object {
    number(true).minimum(Some(0.0)).exclusive_maximum(Some(360.0)).build()
}

/// A keyframe id: 0 to 2⁶³ − 1.
pub fn keyframe_id() -> Object {
    ObjectBuilder::new()
        .schema_type(SchemaType::Type(Type::Integer))
        .format(Some(utoipa::openapi::SchemaFormat::KnownFormat(utoipa::openapi::KnownFormat::Int64)))
        .minimum(Some(0))
        .maximum(Some(i64::MAX))
        .description(Some("0 to 2^63 - 1; JSON numbers beyond 2^53 lose precision in JavaScript"))
        .build()
}

/// A roll or pitch, degrees, or null.
pub fn attitude_angle() -> Object {
    let max = crate::service::request::MAX_ATTITUDE_DEG;
    number(true).minimum(Some(-max)).maximum(Some(max)).build()
}

fn window_length(nullable: bool) -> Object {
    number(nullable).exclusive_minimum(Some(0.0)).maximum(Some(crate::service::request::MAX_WINDOW_M)).build()
}

fn window_scans(nullable: bool) -> Object {
    let t = if nullable { SchemaType::from_iter([Type::Integer, Type::Null]) } else { SchemaType::Type(Type::Integer) };
    ObjectBuilder::new().schema_type(t).minimum(Some(1.0)).maximum(Some(f64::from(u32::MAX))).build()
}

/// A local map's length, metres: (0, `MAX_WINDOW_M`].
pub fn window_m() -> Object {
    window_length(false)
}

/// A local map's length in a query string, or absent.
pub fn window_m_param() -> Object {
    window_length(true)
}

/// A local map's scans: ≥ 1.
pub fn scans() -> Object {
    window_scans(false)
}

/// A local map's scans in a query string, or absent.
pub fn scans_param() -> Object {
    window_scans(true)
}

/// A window's odometry error, % of distance: [0, `MAX_ODOMETRY_SIGMA_PCT`], or null.
pub fn odometry_pct() -> Object {
    number(true).minimum(Some(0.0)).maximum(Some(crate::service::request::MAX_ODOMETRY_SIGMA_PCT)).build()
}

/// An attitude's σ, degrees, or null.
pub fn attitude_sigma() -> Object {
    use crate::service::request::{MAX_ATTITUDE_SIGMA_DEG, MIN_ATTITUDE_SIGMA_DEG};
    number(true).minimum(Some(MIN_ATTITUDE_SIGMA_DEG)).maximum(Some(MAX_ATTITUDE_SIGMA_DEG)).build()
}

/// A SemanticKITTI id of this server's label set.
pub fn class_id() -> Object {
    let ids: Vec<u16> = (0..=u16::MAX).filter(|id| objloc_core::Class::from_raw_label(*id).is_some()).collect();
    ObjectBuilder::new()
        .schema_type(SchemaType::Type(Type::Integer))
        .enum_values(Some(ids))
        .description(Some(format!("SemanticKITTI id of label set {}", objloc_core::LABEL_SET_VERSION)))
        .build()
}

/// An extraction fingerprint: 16 lower-case hex digits, or null.
pub fn fingerprint() -> Object {
    ObjectBuilder::new()
        .schema_type(SchemaType::from_iter([Type::String, Type::Null]))
        .pattern(Some(objloc_core::extract::FINGERPRINT_PATTERN))
        .build()
}

/// A drive name: letters, digits and `. _ - :`, at most 64 bytes (empty:
/// the unnamed drive). Kept equal to `service::validate::drive_name`.
pub fn drive_name() -> Object {
    ObjectBuilder::new()
        .schema_type(SchemaType::new(Type::String))
        .pattern(Some(DRIVE_NAME_PATTERN))
        .max_length(Some(crate::store::MAX_DRIVE_NAME))
        .build()
}

/// What a drive name may hold (empty included).
pub const DRIVE_NAME_PATTERN: &str = "^[A-Za-z0-9._:-]*$";

/// The drives an upload ends.
pub fn close_drives() -> utoipa::openapi::schema::Array {
    utoipa::openapi::schema::ArrayBuilder::new()
        .items(
            ObjectBuilder::new()
                .schema_type(SchemaType::new(Type::String))
                .pattern(Some("^[A-Za-z0-9._:-]+$"))
                .min_length(Some(1))
                .max_length(Some(crate::store::MAX_DRIVE_NAME)),
        )
        .build()
}

/// A rotation quaternion (w, x, y, z): four numbers in [−1, 1] (of unit norm,
/// which JSON Schema cannot state: a norm off 1 by more than 10⁻³ is refused).
pub fn quaternion() -> utoipa::openapi::schema::Array {
    utoipa::openapi::schema::ArrayBuilder::new()
        .items(number(false).minimum(Some(-1.0)).maximum(Some(1.0)))
        .min_items(Some(4))
        .max_items(Some(4))
        .build()
}

/// A tile key in its text form.
pub fn tile_key() -> Object {
    ObjectBuilder::new().schema_type(SchemaType::Type(Type::String)).pattern(Some(TILE_KEY_PATTERN)).build()
}

#[cfg(test)]
mod tests {
    use objloc_core::geo::{TileKey, TILE_KEY_PATTERN};

    #[test]
    fn the_fingerprint_pattern_accepts_exactly_what_parse_accepts() {
        use objloc_core::extract::{ExtractParams, FINGERPRINT_PATTERN};
        let re = regex::Regex::new(FINGERPRINT_PATTERN).unwrap();
        for c in [
            "0123456789abcdef",
            "0",
            "0123456789ABCDEF",
            "+123456789abcdef",
            "0123456789abcdef0",
            "",
            "g123456789abcdef",
        ] {
            assert_eq!(re.is_match(c), ExtractParams::parse_fingerprint(c).is_ok(), "{c:?}");
        }
        let text = ExtractParams::fingerprint_text(ExtractParams::default().fingerprint());
        assert!(re.is_match(&text));
    }

    #[test]
    fn the_tile_key_pattern_accepts_exactly_what_parse_accepts() {
        let re = regex::Regex::new(TILE_KEY_PATTERN).unwrap();
        let mut cases: Vec<String> = [
            "17-0-0",
            "17/131071/5",
            "17-68645-45215",
            "17-1/2",
            "17-007-1",
            "17-+5-1",
            "16-1-1",
            "17-1-",
            "017-1-1",
            " 17-1-1",
            "17-1-1-1",
            "17--1-1",
            "17-1-1\n",
            "",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        for n in [
            0u64,
            9,
            10,
            99999,
            100000,
            129999,
            130000,
            130999,
            131000,
            131069,
            131070,
            131071,
            131072,
            140000,
            999999,
            1 << 40,
        ] {
            cases.push(format!("17-{n}-{n}"));
            cases.push(format!("17/{n}/0"));
        }
        for c in &cases {
            assert_eq!(re.is_match(c), TileKey::parse(c).is_ok(), "{c:?}");
        }
    }
}
