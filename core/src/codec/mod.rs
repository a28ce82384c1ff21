//! Encoded object sets: the one place that defines objloc's bytes on the wire.
//!
//! ```text
//! header  magic "OL" (2 B) · codec id u8 (1 wire13, 2 compact) · codec version u8
//!         · label-set version u16 LE · object count (LEB128 varint)
//! body    the codec's (see wire13.rs, compact.rs)
//! ```
//! Encoders refuse non-finite or out-of-range coordinates and classes the
//! label set does not know; decoders return a typed [`CodecError`] for any
//! input — never a panic — and allocate only what the input's length justifies.

pub mod answer;
mod bits;
mod compact;
mod wire13;

pub use compact::{CompactParams, COMPACT_VERSION};
pub use wire13::WIRE13_VERSION;

use crate::class::LABEL_SET_VERSION;
use crate::object::ObjectSet;

/// The two magic bytes every encoded set starts with.
pub const MAGIC: [u8; 2] = *b"OL";

/// Largest |coordinate| an encoded object may have, metres. A LiDAR sees
/// ~120 m; a kilometre leaves room for tile-frame sets without letting a
/// corrupt value through.
pub const MAX_ABS_COORD_M: f32 = 1000.0;

/// Most objects one set may hold (a scan has ~100; 238 at most in the paper).
pub const MAX_OBJECTS: usize = 65_536;

/// Which codec a set is encoded with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Codec {
    /// The paper's 13 bytes per object: 3 × f32 LE + u8 SemanticKITTI id.
    Wire13,
    /// objloc's quantised, class-grouped, Exp-Golomb-coded format.
    Compact(CompactParams),
}

impl Codec {
    /// The codec id byte of the header.
    pub fn id(self) -> u8 {
        match self {
            Codec::Wire13 => 1,
            Codec::Compact(_) => 2,
        }
    }

    /// Short name, as on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Codec::Wire13 => "wire13",
            Codec::Compact(_) => "compact",
        }
    }
}

/// Why a set could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// Input ended inside a field.
    #[error("truncated at byte {offset}: input ends inside {what}")]
    Truncated {
        /// Byte offset where more input was needed.
        offset: usize,
        /// The field being read.
        what: &'static str,
    },
    /// The first two bytes are not "OL".
    #[error("not an objloc object set: magic {found:02x?} is not \"OL\"")]
    BadMagic {
        /// The bytes found.
        found: [u8; 2],
    },
    /// A codec id this build does not know.
    #[error("unknown codec id {0} (1 = wire13, 2 = compact)")]
    UnknownCodec(u8),
    /// A codec version this build does not read.
    #[error("{codec} version {found} is not supported (this build reads version {supported})")]
    UnsupportedVersion {
        /// Codec name.
        codec: &'static str,
        /// Version in the header.
        found: u8,
        /// Version this build reads.
        supported: u8,
    },
    /// The label set differs from this build's.
    #[error("label set version {found} differs from this build's version {expected}")]
    LabelSetMismatch {
        /// Version in the header.
        found: u16,
        /// Version this build uses.
        expected: u16,
    },
    /// More objects than [`MAX_OBJECTS`] or than the input can hold.
    #[error("object count {count} exceeds {limit} ({why})")]
    TooManyObjects {
        /// Count claimed or given.
        count: u64,
        /// The bound.
        limit: u64,
        /// Which bound.
        why: &'static str,
    },
    /// A structurally invalid field.
    #[error("malformed at byte {offset}: {detail}")]
    Malformed {
        /// Byte offset of the field.
        offset: usize,
        /// What was wrong.
        detail: String,
    },
    /// Bytes left after the last object.
    #[error("{0} trailing bytes after the last object")]
    TrailingBytes(usize),
    /// A class id the label set does not know.
    #[error("object {index}: class id {id} is not in label set {LABEL_SET_VERSION}")]
    UnknownClass {
        /// Object index.
        index: usize,
        /// The id.
        id: u16,
    },
    /// A coordinate that is NaN, infinite or beyond [`MAX_ABS_COORD_M`].
    #[error("object {index}: {axis} = {value} is not a finite coordinate within ±{MAX_ABS_COORD_M} m")]
    BadCoordinate {
        /// Object index.
        index: usize,
        /// "x", "y" or "z".
        axis: &'static str,
        /// The value.
        value: f32,
    },
    /// Codec parameters out of their documented range.
    #[error("invalid codec parameters: {0}")]
    BadParams(String),
}

/// The fixed header of an encoded set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Codec id byte.
    pub codec_id: u8,
    /// Codec version byte.
    pub codec_version: u8,
    /// Label-set version.
    pub label_set_version: u16,
    /// Number of objects.
    pub count: u64,
}

const AXES: [&str; 3] = ["x", "y", "z"];

fn check_objects(set: &ObjectSet) -> Result<(), CodecError> {
    if set.len() > MAX_OBJECTS {
        return Err(CodecError::TooManyObjects {
            count: set.len() as u64,
            limit: MAX_OBJECTS as u64,
            why: "MAX_OBJECTS",
        });
    }
    for (index, o) in set.objects.iter().enumerate() {
        for (k, &value) in o.position_m.iter().enumerate() {
            if !value.is_finite() || value.abs() > MAX_ABS_COORD_M {
                return Err(CodecError::BadCoordinate { index, axis: AXES[k], value });
            }
        }
        if o.class.id() > 255 {
            return Err(CodecError::UnknownClass { index, id: o.class.id() });
        }
    }
    Ok(())
}

fn put_header(out: &mut Vec<u8>, codec_id: u8, version: u8, set: &ObjectSet) {
    out.extend_from_slice(&MAGIC);
    out.push(codec_id);
    out.push(version);
    out.extend_from_slice(&set.label_set_version.to_le_bytes());
    bits::put_varint(out, set.len() as u64);
}

/// Encodes `set`.
///
/// # Errors
/// A non-finite or out-of-range coordinate, too many objects, or bad codec
/// parameters — named by object index and axis.
pub fn encode(set: &ObjectSet, codec: Codec) -> Result<Vec<u8>, CodecError> {
    check_objects(set)?;
    let mut out = Vec::with_capacity(8 + 13 * set.len());
    match codec {
        Codec::Wire13 => {
            put_header(&mut out, 1, WIRE13_VERSION, set);
            wire13::encode_body(set, &mut out);
        }
        Codec::Compact(params) => {
            params.validate()?;
            put_header(&mut out, 2, params.version(), set);
            compact::encode_body(set, params, &mut out)?;
        }
    }
    Ok(out)
}

/// Reads the header, returning it and the body's offset.
///
/// # Errors
/// Truncated input, bad magic or an over-long count varint.
pub fn decode_header(bytes: &[u8]) -> Result<(Header, usize), CodecError> {
    if bytes.len() < 6 {
        return Err(CodecError::Truncated { offset: bytes.len(), what: "the 6-byte header" });
    }
    if bytes[..2] != MAGIC {
        return Err(CodecError::BadMagic { found: [bytes[0], bytes[1]] });
    }
    let mut pos = 6;
    let count = bits::get_varint(bytes, &mut pos, "the object count")?;
    if count > MAX_OBJECTS as u64 {
        return Err(CodecError::TooManyObjects { count, limit: MAX_OBJECTS as u64, why: "MAX_OBJECTS" });
    }
    let header = Header {
        codec_id: bytes[2],
        codec_version: bytes[3],
        label_set_version: u16::from_le_bytes([bytes[4], bytes[5]]),
        count,
    };
    Ok((header, pos))
}

/// Decodes a set of either codec. The label-set version is returned as found;
/// callers that need this build's label set check it (see [`decode_current`]).
///
/// # Errors
/// Any malformed input, as a typed error with the byte offset.
pub fn decode(bytes: &[u8]) -> Result<ObjectSet, CodecError> {
    let (header, body) = decode_header(bytes)?;
    let objects = match header.codec_id {
        1 => {
            check_version("wire13", header.codec_version, WIRE13_VERSION)?;
            wire13::decode_body(bytes, body, header.count)?
        }
        2 => {
            if !(1..=COMPACT_VERSION).contains(&header.codec_version) {
                return Err(CodecError::UnsupportedVersion {
                    codec: "compact",
                    found: header.codec_version,
                    supported: COMPACT_VERSION,
                });
            }
            compact::decode_body(bytes, body, header.count, header.codec_version)?
        }
        other => return Err(CodecError::UnknownCodec(other)),
    };
    Ok(ObjectSet { label_set_version: header.label_set_version, objects })
}

/// [`decode`], refusing sets of another label-set version.
///
/// # Errors
/// As [`decode`], plus [`CodecError::LabelSetMismatch`].
pub fn decode_current(bytes: &[u8]) -> Result<ObjectSet, CodecError> {
    let set = decode(bytes)?;
    if set.label_set_version != LABEL_SET_VERSION {
        return Err(CodecError::LabelSetMismatch { found: set.label_set_version, expected: LABEL_SET_VERSION });
    }
    Ok(set)
}

fn check_version(codec: &'static str, found: u8, supported: u8) -> Result<(), CodecError> {
    if found == supported {
        Ok(())
    } else {
        Err(CodecError::UnsupportedVersion { codec, found, supported })
    }
}

fn class_from_byte(id: u8, index: usize) -> Result<crate::class::Class, CodecError> {
    crate::class::Class::from_id(u16::from(id)).ok_or(CodecError::UnknownClass { index, id: u16::from(id) })
}
