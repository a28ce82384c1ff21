//! A tile's landmarks as stored: two records per tile.
//!
//! - **served** (what localisation reads): `version u8` then per landmark
//!   the paper's 13 bytes — x, y, z as f32 LE in the tile's frame and the
//!   SemanticKITTI id as u8. Only the served landmarks (`served_mask`).
//! - **book** (what fusion reads): the same 13 bytes for *every* landmark,
//!   then `observations u16 · passes u8 · misses u8 · spread cm u8 ·
//!   first_seen u16 · last_seen u16` (saturating), 9 more bytes.
//!
//! Decoding never panics: a short or over-long record, an unknown version
//! or class is a [`RecordError`].

use nalgebra::Point3;

use super::Landmark;
use crate::class::Class;

/// Record layout version.
pub const RECORD_VERSION: u8 = 1;
/// Bytes per served landmark.
pub const SERVED_BYTES: usize = 13;
/// Bytes per bookkeeping landmark.
pub const BOOK_BYTES: usize = SERVED_BYTES + 9;

/// A record that does not decode.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("landmark record: {0}")]
pub struct RecordError(String);

/// The served and the bookkeeping record of one tile's landmarks (positions
/// already in the tile's frame); `serve[i]`: whether landmark i is served
/// (see `served_mask`).
pub fn encode_tile(landmarks: &[Landmark], serve: &[bool]) -> (Vec<u8>, Vec<u8>) {
    let mut served = vec![RECORD_VERSION];
    let mut book = vec![RECORD_VERSION];
    for (l, &serve) in landmarks.iter().zip(serve) {
        let head = position_class(l);
        if serve {
            served.extend_from_slice(&head);
        }
        book.extend_from_slice(&head);
        let sat16 = |v: u32| u16::try_from(v).unwrap_or(u16::MAX).to_le_bytes();
        let sat8 = |v: u32| u8::try_from(v).unwrap_or(u8::MAX);
        book.extend_from_slice(&sat16(l.observations));
        book.push(sat8(l.passes));
        book.push(sat8(l.misses));
        book.push((l.spread_m * 100.0).round().clamp(0.0, 255.0) as u8);
        book.extend_from_slice(&sat16(l.first_seen));
        book.extend_from_slice(&sat16(l.last_seen));
    }
    (served, book)
}

fn position_class(l: &Landmark) -> [u8; SERVED_BYTES] {
    let mut b = [0u8; SERVED_BYTES];
    for (i, v) in [l.position.x, l.position.y, l.position.z].into_iter().enumerate() {
        b[4 * i..4 * i + 4].copy_from_slice(&(v as f32).to_le_bytes());
    }
    // Every SemanticKITTI id of the label set is below 256.
    b[12] = u8::try_from(l.class.id()).unwrap_or(u8::MAX);
    b
}

/// Decodes a served (`book = false`) or bookkeeping record. Served records
/// carry no bookkeeping: those fields come back as one observation, one
/// pass, no misses, zero spread.
///
/// # Errors
/// The record is empty, of another version, not a whole number of
/// landmarks, or names a class outside the label set or a non-finite position.
pub fn decode_tile(bytes: &[u8], book: bool) -> Result<Vec<Landmark>, RecordError> {
    let (&version, body) = bytes.split_first().ok_or_else(|| RecordError("empty".into()))?;
    if version != RECORD_VERSION {
        return Err(RecordError(format!("version {version}, this build reads {RECORD_VERSION}")));
    }
    let size = if book { BOOK_BYTES } else { SERVED_BYTES };
    if body.len() % size != 0 {
        return Err(RecordError(format!("{} bytes are not a whole number of {size}-byte landmarks", body.len())));
    }
    body.chunks_exact(size)
        .enumerate()
        .map(|(i, c)| {
            let f = |k: usize| f64::from(f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]));
            let position = Point3::new(f(0), f(4), f(8));
            if !position.coords.iter().all(|v| v.is_finite()) {
                return Err(RecordError(format!("landmark {i}: position is not finite")));
            }
            let class = Class::from_id(u16::from(c[12]))
                .ok_or_else(|| RecordError(format!("landmark {i}: class {}", c[12])))?;
            let u16_at = |k: usize| u32::from(u16::from_le_bytes([c[k], c[k + 1]]));
            Ok(if book {
                Landmark {
                    class,
                    position,
                    observations: u16_at(13),
                    passes: u32::from(c[15]),
                    misses: u32::from(c[16]),
                    spread_m: f64::from(c[17]) / 100.0,
                    first_seen: u16_at(18),
                    last_seen: u16_at(20),
                }
            } else {
                Landmark {
                    class,
                    position,
                    spread_m: 0.0,
                    observations: 1,
                    passes: 1,
                    misses: 0,
                    first_seen: 0,
                    last_seen: 0,
                }
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn landmark(misses: u32) -> Landmark {
        Landmark {
            class: Class::from_id(80).unwrap(),
            position: Point3::new(12.5, -80.25, 1.75),
            spread_m: 0.12,
            observations: 40,
            passes: 2,
            misses,
            first_seen: 1,
            last_seen: 2,
        }
    }

    #[test]
    fn records_round_trip_and_serve_only_served_landmarks() {
        let all = [landmark(0), landmark(2)];
        let (served, book) = encode_tile(&all, &[true, false]);
        assert_eq!(served.len(), 1 + SERVED_BYTES, "only the first is served");
        assert_eq!(book.len(), 1 + 2 * BOOK_BYTES);
        assert_eq!(decode_tile(&book, true).unwrap(), vec![landmark(0), landmark(2)]);
        let s = decode_tile(&served, false).unwrap();
        assert_eq!((s.len(), s[0].position, s[0].class), (1, landmark(0).position, landmark(0).class));
    }

    #[test]
    fn bad_records_are_errors() {
        let (served, _) = encode_tile(&[landmark(0)], &[true]);
        assert!(decode_tile(&[], false).is_err());
        assert!(decode_tile(&served[..5], false).is_err());
        let mut bad_class = served.clone();
        bad_class[13] = 7;
        assert!(decode_tile(&bad_class, false).unwrap_err().to_string().contains("class 7"));
        let mut bad_version = served;
        bad_version[0] = 9;
        assert!(decode_tile(&bad_version, false).is_err());
    }
}
