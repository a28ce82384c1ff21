//! `compact` (codec id 2): objloc's own layout, ~4–5 bytes an object.
//!
//! ```text
//! version 1 (one step for all axes; what maps store):
//! body      resolution_mm (varint, 1–1000) · group count G (varint) · bitstream
//! version 2 (a vertical step of its own; what vehicles send):
//! body      resolution_mm (varint, 1–1000) · z_resolution_mm (varint, 1–1000) ·
//!           group count G (varint) · min order K (varint, 0–24) · bitstream
//! bitstream per group (classes ascending):
//!             class: v1 its id (8 bits); v2 the id's gap to the previous
//!               group's (the first: id + 1), Exp-Golomb k=2
//!             n−1 (Exp-Golomb k=0)
//!             x_min, y_min, z_min (zigzag, Exp-Golomb k=10; v2: k=K, the
//!               order that makes the set's minima shortest)
//!             (v2: a group of one object ends here — its fields would be empty)
//!             x field: the n−1 gaps x_i − x_{i−1} of the x-sorted group
//!             y field, z field: the n values v_i − v_min, in the same order
//!           a field is a mode bit and a 5-bit parameter p, then its values:
//!             mode 0: p-bit fixed width; mode 1: Exp-Golomb of order p
//!           zero-padded to a byte.
//! ```
//! x and y are quantised to `resolution_mm`, z to `z_resolution_mm` (both
//! 1 cm by default): every decoded coordinate is within half its step of the
//! encoded one (plus f32 rounding, < 1e-5 m at a kilometre). The encoder
//! writes version 1 when both steps are equal (byte for byte the layout maps
//! have always stored), version 2 otherwise. A vehicle's query needs less:
//! centroids move 0.1–0.5 m between views, and z matters least for a level
//! sensor — [`CompactParams::query`] (3 cm, z 5 cm) changes no `objloc eval`
//! recall figure on the 1833 kitti07 pairs (3.95 B an object there, against
//! 4.74 at 1 cm; z at 10 cm would cost 0.27 point at 0.3 m/1° in 3-D). Objects come back grouped by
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

/// Newest version byte of this layout (1 and 2 are decoded).
pub const COMPACT_VERSION: u8 = 2;

const MIN_K: u32 = 10;

/// Parameters of the compact codec.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CompactParams {
    /// Horizontal (x, y) quantisation step, millimetres (1–1000). The error bound is half of it.
    pub resolution_mm: u16,
    /// Vertical (z) quantisation step, millimetres (1–1000).
    pub z_resolution_mm: u16,
}

impl Default for CompactParams {
    /// 1 cm on every axis: what maps store.
    fn default() -> Self {
        CompactParams { resolution_mm: 10, z_resolution_mm: 10 }
    }
}

impl CompactParams {
    /// Checks the documented range.
    ///
    /// # Errors
    /// [`CodecError::BadParams`] outside 1–1000 mm.
    pub fn validate(self) -> Result<(), CodecError> {
        for (name, v) in [("resolution_mm", self.resolution_mm), ("z_resolution_mm", self.z_resolution_mm)] {
            if !(1..=1000).contains(&v) {
                return Err(CodecError::BadParams(format!("{name} {v} outside 1–1000")));
            }
        }
        Ok(())
    }

    /// One step on every axis.
    pub fn uniform(resolution_mm: u16) -> CompactParams {
        CompactParams { resolution_mm, z_resolution_mm: resolution_mm }
    }

    /// What a vehicle's query needs (see the module doc): 3 cm, z 5 cm.
    pub fn query() -> CompactParams {
        CompactParams { resolution_mm: 30, z_resolution_mm: 50 }
    }

    /// The version byte this encoder writes for these parameters.
    pub fn version(self) -> u8 {
        if self.resolution_mm == self.z_resolution_mm {
            1
        } else {
            2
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

/// Exp-Golomb order of v2's class-id gaps.
const CLASS_GAP_K: u32 = 2;

pub(super) fn encode_body(set: &ObjectSet, params: CompactParams, out: &mut Vec<u8>) -> Result<(), CodecError> {
    let steps = [params.resolution_m(), params.resolution_m(), f64::from(params.z_resolution_mm) * 1e-3];
    let mut groups: BTreeMap<Class, Vec<[i64; 3]>> = BTreeMap::new();
    for o in &set.objects {
        let q: [i64; 3] = std::array::from_fn(|k| (f64::from(o.position_m[k]) / steps[k]).round() as i64);
        groups.entry(o.class).or_default().push(q);
    }
    let version = params.version();
    bits::put_varint(out, u64::from(params.resolution_mm));
    if version == 2 {
        bits::put_varint(out, u64::from(params.z_resolution_mm));
    }
    bits::put_varint(out, groups.len() as u64);
    let group_mins = |q: &Vec<[i64; 3]>| -> [i64; 3] {
        std::array::from_fn(|k| q.iter().map(|p| p[k]).min().expect("group is not empty"))
    };
    let min_k = if version == 1 {
        MIN_K
    } else {
        let all: Vec<u64> = groups.values().flat_map(|q| group_mins(q).map(zigzag)).collect();
        (0..=24).min_by_key(|&k| all.iter().map(|&v| exp_golomb_len(v, k)).sum::<u64>()).unwrap_or(MIN_K)
    };
    if version == 2 {
        bits::put_varint(out, u64::from(min_k));
    }
    let mut w = BitWriter::default();
    let mut prev: i64 = -1;
    for (class, mut q) in groups {
        q.sort_unstable();
        if version == 1 {
            w.put(u64::from(class.id()), 8);
        } else {
            w.put_exp_golomb((i64::from(class.id()) - prev) as u64, CLASS_GAP_K);
            prev = i64::from(class.id());
        }
        w.put_exp_golomb(q.len() as u64 - 1, 0);
        let mins = group_mins(&q);
        for m in mins {
            w.put_exp_golomb(zigzag(m), min_k);
        }
        if version == 2 && q.len() == 1 {
            continue;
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

pub(super) fn decode_body(bytes: &[u8], body: usize, count: u64, version: u8) -> Result<Vec<Object>, CodecError> {
    let mut pos = body;
    let mut step = |what: &'static str| -> Result<f64, CodecError> {
        let at = pos;
        let mm = bits::get_varint(bytes, &mut pos, what)?;
        if !(1..=1000).contains(&mm) {
            return Err(CodecError::Malformed { offset: at, detail: format!("{what} {mm} mm outside 1–1000") });
        }
        Ok(mm as f64 * 1e-3)
    };
    let res = step("the resolution")?;
    let z_res = if version == 2 { step("the vertical resolution")? } else { res };
    let steps = [res, res, z_res];
    let ngroups_at = pos;
    let ngroups = bits::get_varint(bytes, &mut pos, "the class-group count")?;
    let min_k = if version == 2 {
        let at = pos;
        let k = bits::get_varint(bytes, &mut pos, "the minima's order")?;
        if k > 24 {
            return Err(CodecError::Malformed { offset: at, detail: format!("minima order {k} above 24") });
        }
        k as u32
    } else {
        MIN_K
    };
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
    let max_q = steps.map(|s| (f64::from(MAX_ABS_COORD_M) / s).ceil() as i64);
    for _ in 0..ngroups {
        let group_at = r.offset();
        let class_id = if version == 1 {
            r.get(8, "a class id")? as u8
        } else {
            let gap = r.get_exp_golomb(CLASS_GAP_K, "a class-id gap")?;
            let id = prev_class.map_or(-1, i64::from).saturating_add(gap.min(1 << 20) as i64);
            if gap == 0 || id > 255 {
                return Err(CodecError::Malformed { offset: group_at, detail: format!("class-id gap {gap}") });
            }
            id as u8
        };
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
            *m = unzigzag(r.get_exp_golomb(min_k, "a group minimum")?);
        }
        let (gaps, ys, zs) = if version == 2 && n == 1 {
            (Vec::new(), vec![0], vec![0])
        } else {
            (get_field(&mut r, n - 1, "x gaps")?, get_field(&mut r, n, "y values")?, get_field(&mut r, n, "z values")?)
        };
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
                if q[k].abs() > max_q[k] {
                    return Err(CodecError::BadCoordinate {
                        index,
                        axis: AXES[k],
                        value: (q[k] as f64 * steps[k]) as f32,
                    });
                }
                position_m[k] = (q[k] as f64 * steps[k]) as f32;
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
