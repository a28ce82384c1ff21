//! Learned-matcher speed on one core: the network alone on real kitti07
//! frames (79–91 objects) and on a 100-object set, and whole registrations
//! (network + top-k + estimator + ICP) with the learned and hybrid matchers.
#![allow(missing_docs)]

use std::path::Path;
use std::sync::Arc;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use objloc_core::fixtures::fixtures_dir;
use objloc_core::io::Dataset;
use objloc_core::registration::{register, GeometricMatcher, PreparedSet, RegistrationParams};
use objloc_learned::{net_input, LearnedMatcher, LearnedModel, LearnedParams, Mode};

fn bench(c: &mut Criterion) {
    let model = Arc::new(LearnedModel::bundled().expect("bundled model (run ./scripts/setup-ort.sh)"));
    let ds = Dataset::open(&fixtures_dir().join("objects/kitti07"), Path::new("pairs.csv")).expect("fixtures");
    let q = PreparedSet::new(&ds.frames[&24]);
    let m = PreparedSet::new(&ds.frames[&1069]);
    c.bench_function(&format!("network/kitti07_{}x{}", q.len(), m.len()), |b| {
        let (a, bb) = (net_input(&q), net_input(&m));
        b.iter(|| model.scores(&a, &bb).unwrap())
    });
    // 100 objects a set: frame 700 padded with shifted copies of its first objects.
    let mut big = ds.frames[&700].clone();
    let extra: Vec<_> = big
        .objects
        .iter()
        .take(100 - big.len().min(100))
        .map(|o| {
            let mut o = *o;
            o.position_m[0] += 3.0;
            o
        })
        .collect();
    big.objects.extend(extra);
    let big = PreparedSet::new(&big);
    c.bench_function(&format!("network/{}x{}", big.len(), big.len()), |b| {
        let a = net_input(&big);
        b.iter(|| model.scores(&a, &a).unwrap())
    });
    let pairs: Vec<_> = ds.pairs.iter().step_by(20).collect();
    let cases: Vec<(PreparedSet, PreparedSet)> = pairs
        .iter()
        .map(|p| (PreparedSet::new(&ds.frames[&p.que_frame]), PreparedSet::new(&ds.frames[&p.src_frame])))
        .collect();
    for mode in [Mode::Learned, Mode::Hybrid] {
        let matcher = LearnedMatcher::new(model.clone(), mode, LearnedParams::default(), GeometricMatcher::default());
        let params = RegistrationParams::default();
        c.bench_with_input(
            BenchmarkId::new("register/kitti07", format!("{mode:?}").to_lowercase()),
            &cases,
            |b, cases| {
                let mut i = 0;
                b.iter(|| {
                    let (q, m) = &cases[i % cases.len()];
                    i += 1;
                    register(q, m, &matcher, &params).expect("inference")
                })
            },
        );
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
