//! `wire13` (codec id 1, version 1): the paper's layout, 13 bytes per object —
//! x, y, z as f32 little-endian (metres, LiDAR frame), then the SemanticKITTI
//! id as u8. Objects in the order given.

use super::{class_from_byte, CodecError, AXES, MAX_ABS_COORD_M};
use crate::object::{Object, ObjectSet};

/// Version byte of this layout.
pub const WIRE13_VERSION: u8 = 1;

pub(super) fn encode_body(set: &ObjectSet, out: &mut Vec<u8>) {
    for o in &set.objects {
        for c in o.position_m {
            out.extend_from_slice(&c.to_le_bytes());
        }
        out.push(o.class.id() as u8); // ≤ 255, checked by check_objects
    }
}

pub(super) fn decode_body(bytes: &[u8], body: usize, count: u64) -> Result<Vec<Object>, CodecError> {
    let rest = &bytes[body..];
    let need = count as usize * 13; // count ≤ MAX_OBJECTS: no overflow
    if rest.len() < need {
        return Err(CodecError::Truncated { offset: bytes.len(), what: "wire13 objects (13 bytes each)" });
    }
    if rest.len() > need {
        return Err(CodecError::TrailingBytes(rest.len() - need));
    }
    rest.chunks_exact(13)
        .enumerate()
        .map(|(index, c)| {
            let mut position_m = [0f32; 3];
            for k in 0..3 {
                let value = f32::from_le_bytes(c[4 * k..4 * k + 4].try_into().expect("4 bytes"));
                if !value.is_finite() || value.abs() > MAX_ABS_COORD_M {
                    return Err(CodecError::BadCoordinate { index, axis: AXES[k], value });
                }
                position_m[k] = value;
            }
            Ok(Object { position_m, class: class_from_byte(c[12], index)? })
        })
        .collect()
}
