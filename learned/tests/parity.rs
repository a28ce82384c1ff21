//! The Rust/ONNX Runtime side gives the scores PyTorch gave at export time
//! (`model/parity.json`, written by train/objloc_train/export.py) on the
//! project's own fixture frames; and the learned matcher localises real pairs.

use std::path::Path;
use std::sync::Arc;

use objloc_core::fixtures::fixtures_dir;
use objloc_core::io::{frame_path, read_frame_csv, Dataset};
use objloc_core::metrics::pose_error;
use objloc_core::registration::{register, Estimator, GeometricMatcher, PreparedSet, RegistrationParams};
use objloc_core::ObjectSet;
use objloc_learned::{LearnedMatcher, LearnedModel, LearnedParams, Mode, NetInput};

fn input(set: &ObjectSet, rows: Option<usize>) -> NetInput {
    let objects = &set.objects[..rows.unwrap_or(set.len()).min(set.len())];
    NetInput {
        xyz: objects.iter().flat_map(|o| o.position_m).collect(),
        classes: objects.iter().map(|o| i64::from(o.class.info().train_id)).collect(),
    }
}

fn frame(dataset: &str, f: u64) -> ObjectSet {
    read_frame_csv(&frame_path(&fixtures_dir().join("objects").join(dataset), f as u32)).expect("fixture frame")
}

#[test]
fn onnx_runtime_matches_pytorch() {
    let model = LearnedModel::bundled().expect("the bundled model loads (run ./scripts/setup-ort.sh)");
    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("model/parity.json")).unwrap();
    let parity: serde_json::Value = serde_json::from_str(&text).unwrap();
    let tolerance = parity["tolerance"].as_f64().unwrap();
    let mut worst = 0f64;
    let cases = parity["cases"].as_array().unwrap();
    assert!(cases.len() >= 3);
    for case in cases {
        let rows = case["rows"].as_array().map(|r| (r[0].as_u64().unwrap() as usize, r[1].as_u64().unwrap() as usize));
        let ds = case["dataset"].as_str().unwrap();
        let a = input(&frame(ds, case["query_frame"].as_u64().unwrap()), rows.map(|r| r.0));
        let b = input(&frame(ds, case["map_frame"].as_u64().unwrap()), rows.map(|r| r.1));
        let scores = model.scores(&a, &b).unwrap();
        let expected: Vec<f64> = case["scores"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(expected.len(), scores.values.len(), "{}", case["name"]);
        let diff = scores.values.iter().zip(&expected).map(|(a, b)| (f64::from(*a) - b).abs()).fold(0.0, f64::max);
        println!("{}: {}x{} max |Rust - PyTorch| = {diff:.3e}", case["name"], a.len(), b.len());
        worst = worst.max(diff);
    }
    println!("parity: max abs difference {worst:.3e} (tolerance {tolerance})");
    assert!(worst <= tolerance, "max abs difference {worst} > {tolerance}");
}

#[test]
fn bad_inputs_are_refused_with_a_message() {
    let model = LearnedModel::bundled().unwrap();
    let one = NetInput { xyz: vec![0.0; 3], classes: vec![15] };
    let two = NetInput { xyz: vec![0.0; 6], classes: vec![15, 17] };
    let err = model.scores(&one, &two).unwrap_err().to_string();
    assert!(err.contains("≥ 2 objects"), "{err}");
    let bad = NetInput { xyz: vec![0.0; 5], classes: vec![15, 17] };
    assert!(model.scores(&bad, &two).is_err());
    let missing = LearnedModel::from_file(Path::new("/nonexistent/matcher.onnx")).err().unwrap().to_string();
    assert!(missing.contains("/nonexistent/matcher.onnx"), "{missing}");
}

#[test]
fn learned_and_hybrid_localise_real_revisits() {
    let model = Arc::new(LearnedModel::bundled().unwrap());
    let root = fixtures_dir().join("objects/kitti07");
    // Test-split pairs (the revisit 0–31 ↔ 1052–1079, a place the network never saw).
    let ds = Dataset::open(&root, Path::new("pairs_test.csv")).unwrap();
    for (mode, estimator) in [(Mode::Learned, Estimator::Ransac), (Mode::Hybrid, Estimator::Svd)] {
        let matcher = LearnedMatcher::new(model.clone(), mode, LearnedParams::default(), GeometricMatcher::default());
        let pairs: Vec<_> = ds.pairs.iter().step_by(16).collect();
        let mut good = 0;
        for p in &pairs {
            let q = PreparedSet::new(&ds.frames[&p.que_frame]);
            let m = PreparedSet::new(&ds.frames[&p.src_frame]);
            // An inference failure is an error here, never a silent miss.
            let reg = register(&q, &m, &matcher, &RegistrationParams { estimator, ..RegistrationParams::default() })
                .expect("inference runs");
            if let Some(t) = reg.t_map_from_query.filter(|_| reg.is_localised()) {
                good += usize::from(pose_error(&t, &p.t_src_from_que).within_3d(0.5, 5.0));
            }
        }
        println!("{mode:?}: {good}/{} kitti07 revisits within 0.5 m / 5°", pairs.len());
        assert!(good * 10 >= pairs.len() * 9, "{mode:?}: only {good}/{}", pairs.len());
    }
}
