//! Codec properties: round trips within the stated error bound, and typed
//! errors (never panics) on random, truncated and bit-flipped input.

use objloc_core::codec::{decode, decode_current, encode, Codec, CodecError, CompactParams, MAX_ABS_COORD_M};
use objloc_core::io::read_frame_csv;
use objloc_core::{Class, Object, ObjectSet};
use proptest::prelude::*;

mod common;

fn class_strategy() -> impl Strategy<Value = Class> {
    prop::sample::select(Class::all().collect::<Vec<_>>())
}

fn set_strategy() -> impl Strategy<Value = ObjectSet> {
    prop::collection::vec(
        (prop::array::uniform3(-150.0f32..150.0), class_strategy())
            .prop_map(|(p, c)| Object { position_m: p, class: c }),
        0..300,
    )
    .prop_map(ObjectSet::new)
}

fn sorted(set: &ObjectSet) -> Vec<(u16, [i64; 3])> {
    let mut v: Vec<_> = set.objects.iter().map(|o| (o.class.id(), o.position_m.map(|c| (c * 1e3) as i64))).collect();
    v.sort_unstable();
    v
}

/// Every decoded object is within `bound` of an encoded one of its class, and
/// the multisets have the same class counts.
fn assert_close(a: &ObjectSet, b: &ObjectSet, bound: f32) {
    assert_eq!(a.len(), b.len());
    assert_eq!(a.class_counts(), b.class_counts());
    let mut used = vec![false; b.len()];
    for o in &a.objects {
        let hit = b.objects.iter().enumerate().position(|(i, p)| {
            !used[i] && p.class == o.class && (0..3).all(|k| (p.position_m[k] - o.position_m[k]).abs() <= bound)
        });
        let i = hit.unwrap_or_else(|| panic!("no decoded object within {bound} m of {o:?}"));
        used[i] = true;
    }
}

proptest! {
    #[test]
    fn wire13_round_trips_exactly(set in set_strategy()) {
        let back = decode(&encode(&set, Codec::Wire13).unwrap()).unwrap();
        prop_assert_eq!(back, set);
    }

    #[test]
    fn compact_round_trips_within_half_resolution(set in set_strategy(), res in 1u16..200) {
        let params = CompactParams::uniform(res);
        let back = decode(&encode(&set, Codec::Compact(params)).unwrap()).unwrap();
        assert_close(&set, &back, f32::from(res) * 0.5e-3 + 2e-5);
    }

    #[test]
    fn compact_v2_round_trips_within_half_of_each_step(set in set_strategy(), xy in 1u16..200, z in 1u16..400) {
        let params = CompactParams { resolution_mm: xy, z_resolution_mm: z };
        let bytes = encode(&set, Codec::Compact(params)).unwrap();
        prop_assert_eq!(bytes[3], params.version());
        let back = decode(&bytes).unwrap();
        let (bxy, bz) = (f32::from(xy) * 0.5e-3 + 2e-5, f32::from(z) * 0.5e-3 + 2e-5);
        // Pair each object with a decoded one of its class within the per-axis bounds.
        let mut used = vec![false; back.len()];
        for o in &set.objects {
            let hit = back.objects.iter().enumerate().position(|(i, b)| {
                !used[i] && b.class == o.class
                    && (b.position_m[0] - o.position_m[0]).abs() <= bxy
                    && (b.position_m[1] - o.position_m[1]).abs() <= bxy
                    && (b.position_m[2] - o.position_m[2]).abs() <= bz
            });
            prop_assert!(hit.is_some(), "no decoded object within ({bxy}, {bz}) m of {o:?}");
            used[hit.unwrap()] = true;
        }
    }

    #[test]
    fn decoding_random_bytes_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
        let _ = decode(&bytes);
        let mut with_magic = b"OL".to_vec();
        with_magic.extend_from_slice(&bytes);
        let _ = decode(&with_magic);
    }

    #[test]
    fn truncation_and_bit_flips_give_errors_not_panics(set in set_strategy(), cut in any::<prop::sample::Index>(), flip in any::<prop::sample::Index>()) {
        for codec in [Codec::Wire13, Codec::Compact(CompactParams::default()), Codec::Compact(CompactParams::query())] {
            let bytes = encode(&set, codec).unwrap();
            let cut_at = cut.index(bytes.len());
            prop_assert!(decode(&bytes[..cut_at]).is_err(), "a strict prefix must not decode");
            let mut flipped = bytes.clone();
            let bit = flip.index(bytes.len() * 8);
            flipped[bit / 8] ^= 1 << (bit % 8);
            if let Ok(d) = decode(&flipped) {
                // A flip may land in a coordinate and still decode: the result
                // must then be a valid, bounded set.
                prop_assert!(d.len() <= objloc_core::codec::MAX_OBJECTS);
                prop_assert!(d.objects.iter().all(|o| o.position_m.iter().all(|c| c.is_finite() && c.abs() <= MAX_ABS_COORD_M)));
            }
        }
    }
}

#[test]
fn encode_rejects_bad_coordinates_by_index_and_axis() {
    let pole = Class::from_name("pole").unwrap();
    for (bad, axis) in [([0.0, f32::NAN, 0.0], "y"), ([f32::INFINITY, 0.0, 0.0], "x"), ([0.0, 0.0, 5000.0], "z")] {
        let set =
            ObjectSet::new(vec![Object { position_m: [1.0; 3], class: pole }, Object { position_m: bad, class: pole }]);
        for codec in [Codec::Wire13, Codec::Compact(CompactParams::default())] {
            match encode(&set, codec) {
                Err(CodecError::BadCoordinate { index: 1, axis: a, .. }) => assert_eq!(a, axis),
                other => panic!("expected BadCoordinate for object 1, got {other:?}"),
            }
        }
    }
    assert!(matches!(
        encode(&ObjectSet::default(), Codec::Compact(CompactParams::uniform(0))),
        Err(CodecError::BadParams(_))
    ));
}

#[test]
fn decoder_errors_are_typed_and_located() {
    assert!(matches!(decode(b"XX\x01\x01\x01\x00\x00"), Err(CodecError::BadMagic { .. })));
    assert!(matches!(decode(b"OL\x09\x01\x01\x00\x00"), Err(CodecError::UnknownCodec(9))));
    assert!(matches!(decode(b"OL\x01\x07\x01\x00\x00"), Err(CodecError::UnsupportedVersion { found: 7, .. })));
    assert!(matches!(decode(b"OL\x01"), Err(CodecError::Truncated { .. })));
    // A header claiming 60 000 objects with no body must not allocate for them.
    let mut huge = b"OL\x02\x01\x01\x00".to_vec();
    huge.extend_from_slice(&[0xe0, 0xd4, 0x03]); // 60 000
    huge.extend_from_slice(&[0x0a, 0x01, 0x00]);
    assert!(matches!(decode(&huge), Err(CodecError::TooManyObjects { .. })));
    // Unknown class id in wire13.
    let mut w = b"OL\x01\x01\x01\x00\x01".to_vec();
    w.extend_from_slice(&[0; 12]);
    w.push(99);
    assert!(matches!(decode(&w), Err(CodecError::UnknownClass { id: 99, .. })));
    // Trailing bytes.
    let mut t = encode(&ObjectSet::default(), Codec::Wire13).unwrap();
    t.push(0);
    assert!(matches!(decode(&t), Err(CodecError::TrailingBytes(1))));
    // Another label-set version is refused by decode_current.
    let mut v = encode(&ObjectSet::default(), Codec::Wire13).unwrap();
    v[4] = 2;
    assert!(matches!(decode_current(&v), Err(CodecError::LabelSetMismatch { found: 2, .. })));
}

#[test]
fn compact_beats_five_bytes_per_object_on_kitti07() {
    let frames = common::fixtures().join("objects/kitti07/frames");
    let (mut bytes, mut objects, mut wire) = (0usize, 0usize, 0usize);
    for entry in std::fs::read_dir(frames).unwrap() {
        let set = read_frame_csv(&entry.unwrap().path()).unwrap();
        let enc = encode(&set, Codec::Compact(CompactParams::default())).unwrap();
        assert_close(&set, &decode(&enc).unwrap(), 0.005 + 2e-5);
        bytes += enc.len();
        wire += encode(&set, Codec::Wire13).unwrap().len();
        objects += set.len();
    }
    let per_object = bytes as f64 / objects as f64;
    eprintln!("kitti07: compact {per_object:.2} B/object, wire13 {:.2}", wire as f64 / objects as f64);
    assert!(per_object <= 5.0, "compact {per_object:.2} B/object");
    assert!(sorted(&ObjectSet::default()).is_empty());
}
