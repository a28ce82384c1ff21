//! The compact answer: a localisation's result in ~28 bytes, for vehicles
//! (HTTP `Accept: application/x-objloc-answer`, gRPC `compact_answer`); the
//! full answer stays the default for people.
//!
//! ```text
//! byte 0      version (3 bits, = 1) · localised (1 bit) · reason code (4 bits, 0 when localised)
//! varint      map version (LEB128)
//! localised only, a bitstream (MSB first, zero-padded to a byte):
//!   tile x, tile y          17 + 17 bits (zoom 17)
//!   x, y, z of t_tile_from_vehicle, mm, two's complement: 20, 20, 24 bits (±524 m, ±524 m, ±8388 m)
//!   yaw                     16 bits, 360°/2¹⁶ steps (ZYX Euler angles)
//!   pitch, roll             13 bits each, 0.005° steps, two's complement (±20.48°)
//!   σx, σy, σz (m), σyaw (°) 8 bits each: σ = 10⁻³·2^(v/16), rounded up
//!   ρxy                     8 bits, two's complement: round(127·ρ)
//!   inliers                 8 bits (saturating at 255)
//!   confidence              7 bits: round(127·c)
//! ```
//! Error bounds: translation ≤ 0.5 mm per axis; rotation ≤ 0.01° (the three
//! Euler angles are each within half a step: ≤ 0.0028°, 0.0025°, 0.0025°);
//! σ's within +0 … +4.4 % (never smaller: an uncertainty is not understated)
//! between 1 mm (1e-3°) and 61 m (61°), clamped outside; ρ within ±0.004.
//! A translation or tilt outside its range is refused by the encoder, never
//! wrapped. The decoder returns a typed error on any input.

use nalgebra::{Translation3, UnitQuaternion};

use super::bits::{get_varint, put_varint, BitReader, BitWriter};
use super::CodecError;
use crate::geo::{TileKey, TILE_ZOOM};
use crate::object::Pose;

/// Layout version.
pub const ANSWER_VERSION: u8 = 1;
/// HTTP content type of the compact answer.
pub const ANSWER_CONTENT_TYPE: &str = "application/x-objloc-answer";

/// Why an answer is not localised, as a number (the full answer has the text).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum ReasonCode {
    /// Localised.
    None = 0,
    /// No map keyframe near the fix.
    NoMapHere = 1,
    /// The matcher found no consistent correspondences.
    NoConsistentMatches = 2,
    /// Too few inliers.
    TooFewInliers = 3,
    /// The support could be chance.
    NotSignificant = 4,
    /// A rival pose has similar support.
    Ambiguous = 5,
    /// Too uncertain for the 2 m / 5° budget.
    Uncertain = 6,
    /// The pose contradicts the fix's heading.
    HeadingDisagrees = 7,
    /// An empty set, or one over the object limit.
    BadSet = 8,
    /// The search area holds more map than the server matches at once.
    SearchTooWide = 9,
    /// Anything else.
    Other = 15,
}

impl ReasonCode {
    /// The code's name, snake_case (as logs and the console show it).
    pub fn as_str(self) -> &'static str {
        match self {
            ReasonCode::None => "none",
            ReasonCode::NoMapHere => "no_map_here",
            ReasonCode::NoConsistentMatches => "no_consistent_matches",
            ReasonCode::TooFewInliers => "too_few_inliers",
            ReasonCode::NotSignificant => "not_significant",
            ReasonCode::Ambiguous => "ambiguous",
            ReasonCode::Uncertain => "uncertain",
            ReasonCode::HeadingDisagrees => "heading_disagrees",
            ReasonCode::BadSet => "bad_set",
            ReasonCode::SearchTooWide => "search_too_wide",
            ReasonCode::Other => "other",
        }
    }

    fn from_bits(v: u8) -> ReasonCode {
        match v {
            0 => ReasonCode::None,
            1 => ReasonCode::NoMapHere,
            2 => ReasonCode::NoConsistentMatches,
            3 => ReasonCode::TooFewInliers,
            4 => ReasonCode::NotSignificant,
            5 => ReasonCode::Ambiguous,
            6 => ReasonCode::Uncertain,
            7 => ReasonCode::HeadingDisagrees,
            8 => ReasonCode::BadSet,
            9 => ReasonCode::SearchTooWide,
            _ => ReasonCode::Other,
        }
    }
}

/// A localised answer's pose and uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompactPose {
    /// The tile whose ENU frame the pose is in.
    pub tile: TileKey,
    /// The vehicle's pose in the tile frame.
    pub t_tile_from_vehicle: Pose,
    /// σ of x, y, z (tile frame), metres.
    pub sigma_xyz_m: [f64; 3],
    /// Correlation of x and y.
    pub rho_xy: f64,
    /// σ of the heading, degrees.
    pub sigma_yaw_deg: f64,
    /// Inliers (saturating at 255).
    pub inliers: u32,
    /// 0–1.
    pub confidence: f64,
}

/// The compact answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CompactAnswer {
    /// The map version that answered.
    pub map_version: u64,
    /// `NoneReason` exactly when localised.
    pub reason: ReasonCode,
    /// The pose, when localised.
    pub pose: Option<CompactPose>,
}

const XY_BITS: u32 = 20;
const Z_BITS: u32 = 24;
const TILT_BITS: u32 = 13;
const TILT_STEP_DEG: f64 = 0.005;

fn signed(v: i64, bits: u32, what: &str) -> Result<u64, CodecError> {
    let lim = 1i64 << (bits - 1);
    if v < -lim || v >= lim {
        return Err(CodecError::BadParams(format!("{what} {v} outside the {bits}-bit range")));
    }
    Ok((v as u64) & ((1u64 << bits) - 1))
}

fn unsigned_to_signed(v: u64, bits: u32) -> i64 {
    let shift = 64 - bits;
    ((v << shift) as i64) >> shift
}

/// σ → 8-bit log code, rounded up.
fn sigma_code(s: f64) -> u64 {
    // NaN and anything at or below 1 mm take the smallest code.
    if s.is_nan() || s <= 1e-3 {
        return 0;
    }
    // Rounded up (a σ is never understated), less a hair: a decoded σ is
    // 2^(code/16) mm, whose log lands a rounding error above `code` for some
    // codes — without the slack it would re-encode one step (4.4 %) larger,
    // and an answer relayed through re-encoding would drift (found by the
    // `answer` fuzz target: fuzz/corpus/answer/sigma-code-drift).
    ((16.0 * (s / 1e-3).log2() - 1e-9).ceil()).clamp(0.0, 255.0) as u64
}

fn sigma_of(code: u64) -> f64 {
    1e-3 * 2f64.powf(code as f64 / 16.0)
}

/// Encodes an answer.
///
/// # Errors
/// [`CodecError::BadParams`] for a translation or tilt beyond the layout's
/// range, or a pose given with a reason.
pub fn encode_answer(a: &CompactAnswer) -> Result<Vec<u8>, CodecError> {
    if a.pose.is_some() != (a.reason == ReasonCode::None) {
        return Err(CodecError::BadParams("a compact answer has a pose exactly when its reason is None".into()));
    }
    let mut out = vec![(ANSWER_VERSION << 5) | (u8::from(a.pose.is_some()) << 4) | (a.reason as u8 & 0x0f)];
    put_varint(&mut out, a.map_version);
    let Some(p) = &a.pose else { return Ok(out) };
    let mut w = BitWriter::default();
    w.put(u64::from(p.tile.x), 17);
    w.put(u64::from(p.tile.y), 17);
    let t = p.t_tile_from_vehicle.translation.vector;
    for (v, bits, axis) in [(t.x, XY_BITS, "x"), (t.y, XY_BITS, "y"), (t.z, Z_BITS, "z")] {
        if !v.is_finite() {
            return Err(CodecError::BadParams(format!("{axis} is not finite")));
        }
        w.put(signed((v * 1e3).round() as i64, bits, axis)?, bits);
    }
    let (roll, pitch, yaw) = p.t_tile_from_vehicle.rotation.euler_angles();
    let yaw_code = ((yaw.to_degrees().rem_euclid(360.0) / 360.0 * 65536.0).round() as u64) % 65536;
    w.put(yaw_code, 16);
    for (angle, what) in [(pitch, "pitch"), (roll, "roll")] {
        w.put(signed((angle.to_degrees() / TILT_STEP_DEG).round() as i64, TILT_BITS, what)?, TILT_BITS);
    }
    for s in [p.sigma_xyz_m[0], p.sigma_xyz_m[1], p.sigma_xyz_m[2], p.sigma_yaw_deg] {
        w.put(sigma_code(s), 8);
    }
    let rho = if p.rho_xy.is_finite() { p.rho_xy.clamp(-1.0, 1.0) } else { 0.0 };
    w.put(signed((rho * 127.0).round() as i64, 8, "rho")?, 8);
    w.put(u64::from(p.inliers.min(255)), 8);
    w.put((p.confidence.clamp(0.0, 1.0) * 127.0).round() as u64, 7);
    out.extend_from_slice(&w.finish());
    Ok(out)
}

/// Decodes an answer.
///
/// # Errors
/// A typed error on any malformed input (never a panic).
pub fn decode_answer(bytes: &[u8]) -> Result<CompactAnswer, CodecError> {
    let &first = bytes.first().ok_or(CodecError::Truncated { offset: 0, what: "the answer's first byte" })?;
    if first >> 5 != ANSWER_VERSION {
        return Err(CodecError::UnsupportedVersion { codec: "answer", found: first >> 5, supported: ANSWER_VERSION });
    }
    let localised = (first >> 4) & 1 == 1;
    let reason = ReasonCode::from_bits(first & 0x0f);
    if localised != (reason == ReasonCode::None) {
        return Err(CodecError::Malformed { offset: 0, detail: "localised flag and reason disagree".into() });
    }
    let mut pos = 1;
    let map_version = get_varint(bytes, &mut pos, "the map version")?;
    if !localised {
        if pos != bytes.len() {
            return Err(CodecError::TrailingBytes(bytes.len() - pos));
        }
        return Ok(CompactAnswer { map_version, reason, pose: None });
    }
    let mut r = BitReader::new(&bytes[pos..], pos);
    let tile = TileKey { zoom: TILE_ZOOM, x: r.get(17, "tile x")? as u32, y: r.get(17, "tile y")? as u32 };
    let mut t = [0.0; 3];
    for (k, bits) in [XY_BITS, XY_BITS, Z_BITS].into_iter().enumerate() {
        t[k] = unsigned_to_signed(r.get(bits, "a translation")?, bits) as f64 * 1e-3;
    }
    let yaw = (r.get(16, "yaw")? as f64 * 360.0 / 65536.0).to_radians();
    let pitch = (unsigned_to_signed(r.get(TILT_BITS, "pitch")?, TILT_BITS) as f64 * TILT_STEP_DEG).to_radians();
    let roll = (unsigned_to_signed(r.get(TILT_BITS, "roll")?, TILT_BITS) as f64 * TILT_STEP_DEG).to_radians();
    let mut sig = [0.0; 4];
    for s in &mut sig {
        *s = sigma_of(r.get(8, "a sigma")?);
    }
    let rho_xy = unsigned_to_signed(r.get(8, "rho")?, 8) as f64 / 127.0;
    let inliers = r.get(8, "inliers")? as u32;
    let confidence = r.get(7, "confidence")? as f64 / 127.0;
    if rho_xy.abs() > 1.0 || confidence > 1.0 {
        return Err(CodecError::Malformed { offset: pos, detail: "correlation or confidence out of range".into() });
    }
    if r.remaining_bits() >= 8 {
        return Err(CodecError::TrailingBytes(r.remaining_bits() / 8));
    }
    let pad = r.remaining_bits() as u32;
    if r.get(pad, "padding")? != 0 {
        return Err(CodecError::Malformed { offset: r.offset(), detail: "non-zero padding bits".into() });
    }
    let pose =
        Pose::from_parts(Translation3::new(t[0], t[1], t[2]), UnitQuaternion::from_euler_angles(roll, pitch, yaw));
    Ok(CompactAnswer {
        map_version,
        reason,
        pose: Some(CompactPose {
            tile,
            t_tile_from_vehicle: pose,
            sigma_xyz_m: [sig[0], sig[1], sig[2]],
            rho_xy,
            sigma_yaw_deg: sig[3],
            inliers,
            confidence,
        }),
    })
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_sigma_code_re_encodes_to_itself() {
        for code in 0..=255 {
            assert_eq!(sigma_code(sigma_of(code)), code, "code {code}");
        }
    }

    use rand::{Rng, SeedableRng};

    use super::*;

    fn random_answer(rng: &mut impl Rng) -> CompactAnswer {
        let pose = Pose::from_parts(
            Translation3::new(
                rng.random_range(-400.0..400.0),
                rng.random_range(-400.0..400.0),
                rng.random_range(-900.0..4000.0),
            ),
            UnitQuaternion::from_euler_angles(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
                rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
            ),
        );
        CompactAnswer {
            map_version: rng.random_range(0..1_000_000),
            reason: ReasonCode::None,
            pose: Some(CompactPose {
                tile: TileKey { zoom: TILE_ZOOM, x: rng.random_range(0..1 << 17), y: rng.random_range(0..1 << 17) },
                t_tile_from_vehicle: pose,
                sigma_xyz_m: [rng.random_range(0.002..5.0), rng.random_range(0.002..5.0), rng.random_range(0.002..5.0)],
                rho_xy: rng.random_range(-1.0..1.0),
                sigma_yaw_deg: rng.random_range(0.002..10.0),
                inliers: rng.random_range(0..400),
                confidence: rng.random_range(0.0..1.0),
            }),
        }
    }

    #[test]
    fn round_trips_within_the_documented_bounds() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..2000 {
            let a = random_answer(&mut rng);
            let bytes = encode_answer(&a).unwrap();
            assert!(bytes.len() <= 29, "{} bytes", bytes.len());
            let b = decode_answer(&bytes).unwrap();
            let (p, q) = (a.pose.unwrap(), b.pose.unwrap());
            assert_eq!((b.map_version, b.reason, q.tile), (a.map_version, a.reason, p.tile));
            let d = p.t_tile_from_vehicle.inverse() * q.t_tile_from_vehicle;
            let dt = p.t_tile_from_vehicle.translation.vector - q.t_tile_from_vehicle.translation.vector;
            assert!(dt.iter().all(|v| v.abs() <= 0.5e-3 + 1e-9), "{dt:?}");
            assert!(d.rotation.angle().to_degrees() <= 0.01, "{}°", d.rotation.angle().to_degrees());
            for (s, t) in
                p.sigma_xyz_m.iter().chain([&p.sigma_yaw_deg]).zip(q.sigma_xyz_m.iter().chain([&q.sigma_yaw_deg]))
            {
                assert!(*t >= *s * (1.0 - 1e-9) && *t <= *s * 1.045, "σ {s} → {t}");
            }
            assert!((p.rho_xy - q.rho_xy).abs() <= 0.004 + 1e-9);
            assert_eq!(q.inliers, p.inliers.min(255));
            assert!((p.confidence - q.confidence).abs() <= 0.004 + 1e-9);
        }
    }

    #[test]
    fn a_refusal_is_two_bytes_and_ranges_are_refused_not_wrapped() {
        let no = CompactAnswer { map_version: 7, reason: ReasonCode::NotSignificant, pose: None };
        let bytes = encode_answer(&no).unwrap();
        assert_eq!(bytes.len(), 2);
        assert_eq!(decode_answer(&bytes).unwrap(), no);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let mut far = random_answer(&mut rng);
        if let Some(p) = far.pose.as_mut() {
            p.t_tile_from_vehicle.translation.vector.x = 600.0;
        }
        assert!(encode_answer(&far).is_err());
        assert!(encode_answer(&CompactAnswer { reason: ReasonCode::Ambiguous, ..random_answer(&mut rng) }).is_err());
    }

    #[test]
    fn random_bytes_are_refused_cleanly() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let good = encode_answer(&random_answer(&mut rng)).unwrap();
        for n in 0..good.len() {
            assert!(decode_answer(&good[..n]).is_err(), "a prefix of {n} bytes decoded");
        }
        let mut decoded = 0;
        for _ in 0..20_000 {
            let len = rng.random_range(0..40);
            let bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            decoded += usize::from(decode_answer(&bytes).is_ok());
        }
        // Valid-looking noise may decode (every field is range-checked, none is a checksum); it never panics.
        assert!(decoded < 20_000);
    }
}
