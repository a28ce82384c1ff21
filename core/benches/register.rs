//! Registration speed on real fixture pairs (one core): query prepare +
#![allow(missing_docs)]
//! match + estimate + ICP, the map side prepared once as the server does.
//! Also the codecs on a real frame.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::Vector3;
use objloc_core::codec::{decode, encode, Codec, CompactParams};
use objloc_core::io::Dataset;
use objloc_core::registration::{register, Estimator, GeometricMatcher, PreparedSet, RegistrationParams};
use objloc_core::Pose;

fn bench_register(c: &mut Criterion) {
    let root = objloc_core::fixtures::fixtures_dir().join("objects");
    let matcher = GeometricMatcher::default();
    for (set, pairs) in [("kitti07", "pairs.csv"), ("kitti00", "pairs_far.csv"), ("kitti00", "pairs_near.csv")] {
        let ds = Dataset::open(&root.join(set), std::path::Path::new(pairs)).expect("fixture dataset");
        // Every 20th pair, each query turned by a fixed yaw of 100°.
        let turn = Pose::new(Vector3::zeros(), Vector3::z() * 100f64.to_radians());
        let cases: Vec<(PreparedSet, ObjectsKey)> = ds
            .pairs
            .iter()
            .step_by(20)
            .map(|p| {
                (PreparedSet::new(&ds.frames[&p.src_frame]), ObjectsKey(ds.frames[&p.que_frame].transformed(&turn)))
            })
            .collect();
        for estimator in [Estimator::Svd, Estimator::Ransac] {
            let params = RegistrationParams { estimator, ..RegistrationParams::default() };
            c.bench_with_input(
                BenchmarkId::new(format!("register/{set}_{pairs}"), estimator.as_str()),
                &cases,
                |b, cases| {
                    let mut i = 0;
                    b.iter(|| {
                        let (map, ObjectsKey(q)) = &cases[i % cases.len()];
                        i += 1;
                        register(&PreparedSet::new(q), map, &matcher, &params).expect("geometric")
                    })
                },
            );
        }
    }
}

struct ObjectsKey(objloc_core::ObjectSet);

/// The worst a client can send: a set of the server's `max_objects` (512)
/// against a map region as large, both prepared per call (the server's
/// deadline can only stop a job between these calls).
fn bench_max_size(c: &mut Criterion) {
    use objloc_core::{Class, Object, ObjectSet};
    let classes = ["car", "trunk", "pole"].map(|n| Class::from_name(n).expect("a SemanticKITTI class"));
    // A deterministic scatter over 120 m × 120 m (a low-discrepancy walk).
    let set = ObjectSet::new(
        (0..512u32)
            .map(|i| Object {
                position_m: [
                    ((i * 7919) % 12_000) as f32 / 100.0 - 60.0,
                    ((i * 104_729) % 12_000) as f32 / 100.0 - 60.0,
                    0.5,
                ],
                class: classes[i as usize % 3],
            })
            .collect(),
    );
    let turn = Pose::new(Vector3::new(1.0, 2.0, 0.0), Vector3::z() * 30f64.to_radians());
    let query = set.transformed(&turn);
    let matcher = GeometricMatcher::default();
    let params = RegistrationParams::default();
    c.bench_function("register/max_objects_512", |b| {
        b.iter(|| register(&PreparedSet::new(&query), &PreparedSet::new(&set), &matcher, &params).expect("geometric"))
    });
    // The largest job the server runs on an async worker (its
    // `inline_max_objects`, 64) against a map set of the bound: what one
    // keyframe tried can hold a worker for.
    let inline = ObjectSet::new(query.objects[..64].to_vec());
    let map = PreparedSet::new(&set);
    c.bench_function("register/inline_64_against_512", |b| {
        b.iter(|| register(&PreparedSet::new(&inline), &map, &matcher, &params).expect("geometric"))
    });
}

fn bench_codecs(c: &mut Criterion) {
    let path = objloc_core::fixtures::fixtures_dir().join("objects/kitti07/frames/000700.csv");
    let set = objloc_core::io::read_frame_csv(&path).expect("fixture frame");
    for codec in [Codec::Wire13, Codec::Compact(CompactParams::default())] {
        let bytes = encode(&set, codec).expect("encodes");
        c.bench_function(&format!("codec/{}/encode", codec.name()), |b| b.iter(|| encode(&set, codec)));
        c.bench_function(&format!("codec/{}/decode", codec.name()), |b| b.iter(|| decode(&bytes)));
    }
}

criterion_group!(benches, bench_register, bench_codecs, bench_max_size);
criterion_main!(benches);
