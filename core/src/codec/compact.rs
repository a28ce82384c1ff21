//! `compact` (codec id 2, version 1): objloc's own layout, ~4–5 bytes an object.
//!
//! ```text
//! body      resolution_mm (varint, 1–1000) · group count G (varint) · bitstream
//! bitstream per group (classes ascending):
//!             class id (8 bits) · n−1 (Exp-Golomb k=0)
//!             x_min, y_min, z_min (zigzag, Exp-Golomb k=10)
//!             x field: the n−1 gaps x_i − x_{i−1} of the x-sorted group
//!             y field, z field: the n values v_i − v_min, in the same order
//!           a field is a mode bit and a 5-bit parameter p, then its values:
//!             mode 0: p-bit fixed width; mode 1: Exp-Golomb of order p
//!           zero-padded to a byte.
//! ```
//! Coordinates are quantised to `resolution_mm` (1 cm by default): every
//! decoded coordinate is within half a resolution step of the encoded one
//! (plus f32 rounding, < 1e-5 m at a kilometre). Objects come back grouped by
//! class and sorted by x — the set is a set, its order carries nothing.
//!
//! Why this shape: grouping by class codes the class at its entropy for free;
//! sorting makes x a sum of small gaps (saving log₂ n! bits a group); y and z
//! are narrow once their minimum is removed. Each field picks the cheaper of
//! fixed width and Exp-Golomb, so an outlier never costs more than ~2 log₂ of
//! its value. The encoder never writes a 0-bit x field, so every object costs
//! at least one bit and the decoder can bound its allocation by the input length.

use std::collections::BTreeMap;

use super::bits::{exp_golomb_len, unzigzag, zigzag, BitReader, BitWriter};
use super::{bits, class_from_byte, CodecError, AXES, MAX_ABS_COORD_M};
use crate::class::Class;
use crate::object::{Object, ObjectSet};

/// Version byte of this layout.
pub const COMPACT_VERSION: u8 = 1;

const MIN_K: u32 = 10;

/// Parameters of the compact codec.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CompactParams {
    /// Quantisation step, millimetres (1–1000). The error bound is half of it.
    pub resolution_mm: u16,
}

impl Default for CompactParams {
    fn default() -> Self {
        CompactParams { resolution_mm: 10 }
    }
}

impl CompactParams {
    /// Checks the documented range.
    ///
    /// # Errors
    /// [`CodecError::BadParams`] outside 1–1000 mm.
    pub fn validate(self) -> Result<(), CodecError> {
        if (1..=1000).contains(&self.resolution_mm) {
            Ok(())
        } else {
            Err(CodecError::BadParams(format!("resolution_mm {} outside 1–1000", self.resolution_mm)))
        }
    }

    /// The quantisation step in metres.
    pub fn resolution_m(self) -> f64 {
        f64::from(self.resolution_mm) * 1e-3
    }
}

/// Chooses (mode, parameter) minimising the field's bits.
fn best_field_coding(values: &[u64], allow_zero_width: bool) -> (u32, u32, u64) {
    let max = values.iter().copied().max().unwrap_or(0);
    let width = (64 - max.leading_zeros()).max(u32::from(!allow_zero_width));
    let mut best = (0, width, u64::from(width) * values.len() as u64);
    for k in 0..=24 {
        let bits: u64 = values.iter().map(|&v| exp_golomb_len(v, k)).sum();
        if bits < best.2 {
            best = (1, k, bits);
        }
    }
    best
}

fn put_field(w: &mut BitWriter, values: &[u64], allow_zero_width: bool) {
    let (mode, p, _) = best_field_coding(values, allow_zero_width);
    w.put(u64::from(mode), 1);
    w.put(u64::from(p), 5);
    for &v in values {
        if mode == 0 {
            w.put(v, p);
        } else {
            w.put_exp_golomb(v, p);
        }
    }
}

pub(super) fn encode_body(set: &ObjectSet, params: CompactParams, out: &mut Vec<u8>) -> Result<(), CodecError> {
    let res = params.resolution_m();
    let mut groups: BTreeMap<Class, Vec<[i64; 3]>> = BTreeMap::new();
    for o in &set.objects {
        let q = o.position_m.map(|c| (f64::from(c) / res).round() as i64);
        groups.entry(o.class).or_default().push(q);
    }
    bits::put_varint(out, u64::from(params.resolution_mm));
    bits::put_varint(out, groups.len() as u64);
    let mut w = BitWriter::default();
    for (class, mut q) in groups {
        q.sort_unstable();
        w.put(u64::from(class.id()), 8);
        w.put_exp_golomb(q.len() as u64 - 1, 0);
        let mins: [i64; 3] = std::array::from_fn(|k| q.iter().map(|p| p[k]).min().expect("group is not empty"));
        for m in mins {
            w.put_exp_golomb(zigzag(m), MIN_K);
        }
        let gaps: Vec<u64> = q.windows(2).map(|p| (p[1][0] - p[0][0]) as u64).collect();
        put_field(&mut w, &gaps, false);
        for k in 1..3 {
            let v: Vec<u64> = q.iter().map(|p| (p[k] - mins[k]) as u64).collect();
            put_field(&mut w, &v, true);
        }
    }
    out.extend_from_slice(&w.finish());
    Ok(())
}

fn get_field(r: &mut BitReader, n: usize, what: &'static str) -> Result<Vec<u64>, CodecError> {
    let mode = r.get(1, what)?;
    let p = r.get(5, what)? as u32;
    (0..n).map(|_| if mode == 0 { r.get(p, what) } else { r.get_exp_golomb(p, what) }).collect()
}

pub(super) fn decode_body(bytes: &[u8], body: usize, count: u64) -> Result<Vec<Object>, CodecError> {
    let mut pos = body;
    let resolution_mm = bits::get_varint(bytes, &mut pos, "the resolution")?;
    if !(1..=1000).contains(&resolution_mm) {
        return Err(CodecError::Malformed {
            offset: body,
            detail: format!("resolution {resolution_mm} mm outside 1–1000"),
        });
    }
    let res = resolution_mm as f64 * 1e-3;
    let ngroups_at = pos;
    let ngroups = bits::get_varint(bytes, &mut pos, "the class-group count")?;
    if ngroups > 256 || (ngroups == 0) != (count == 0) {
        return Err(CodecError::Malformed {
            offset: ngroups_at,
            detail: format!("{ngroups} class groups for {count} objects"),
        });
    }
    // Every object costs at least one bit (see the module docs).
    let body_bits = (bytes.len() - pos) as u64 * 8;
    if count > body_bits {
        return Err(CodecError::TooManyObjects { count, limit: body_bits, why: "bits in the body" });
    }
    let mut r = BitReader::new(&bytes[pos..], pos);
    let mut objects = Vec::with_capacity(count as usize);
    let mut prev_class: Option<u8> = None;
    let max_q = (f64::from(MAX_ABS_COORD_M) / res).ceil() as i64;
    for _ in 0..ngroups {
        let group_at = r.offset();
        let class_id = r.get(8, "a class id")? as u8;
        if prev_class.is_some_and(|p| p >= class_id) {
            return Err(CodecError::Malformed {
                offset: group_at,
                detail: "class groups not in ascending order".into(),
            });
        }
        prev_class = Some(class_id);
        let class = class_from_byte(class_id, objects.len())?;
        let n = r.get_exp_golomb(0, "a group size")? + 1;
        if objects.len() as u64 + n > count {
            return Err(CodecError::Malformed {
                offset: group_at,
                detail: format!("groups hold more than the {count} objects of the header"),
            });
        }
        let n = n as usize;
        let mut mins = [0i64; 3];
        for m in &mut mins {
            *m = unzigzag(r.get_exp_golomb(MIN_K, "a group minimum")?);
        }
        let gaps = get_field(&mut r, n - 1, "x gaps")?;
        let ys = get_field(&mut r, n, "y values")?;
        let zs = get_field(&mut r, n, "z values")?;
        let mut x = mins[0];
        for i in 0..n {
            if i > 0 {
                x = x.saturating_add(gaps[i - 1].min(i64::MAX as u64) as i64);
            }
            let q = [
                x,
                mins[1].saturating_add(ys[i].min(i64::MAX as u64) as i64),
                mins[2].saturating_add(zs[i].min(i64::MAX as u64) as i64),
            ];
            let index = objects.len();
            let mut position_m = [0f32; 3];
            for k in 0..3 {
                if q[k].abs() > max_q {
                    return Err(CodecError::BadCoordinate { index, axis: AXES[k], value: (q[k] as f64 * res) as f32 });
                }
                position_m[k] = (q[k] as f64 * res) as f32;
            }
            objects.push(Object { position_m, class });
        }
    }
    if objects.len() as u64 != count {
        return Err(CodecError::Malformed {
            offset: r.offset(),
            detail: format!("groups hold {} objects, header says {count}", objects.len()),
        });
    }
    // Only zero padding may follow, within the last byte.
    if r.remaining_bits() >= 8 {
        return Err(CodecError::TrailingBytes(r.remaining_bits() / 8));
    }
    let pad = r.remaining_bits() as u32;
    if r.get(pad, "padding")? != 0 {
        return Err(CodecError::Malformed { offset: r.offset(), detail: "non-zero padding bits".into() });
    }
    Ok(objects)
}
