//! The fuzzers' committed corpus (`fuzz/corpus/<target>/`: inputs they
//! found interesting, kept small), replayed through the same properties
//! (`objloc_e2e::run`) on every `cargo test`: a decoder change that breaks
//! one fails here without a fuzzer.

#[test]
fn every_corpus_input_keeps_its_property() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
    let mut replayed = 0;
    for target in objloc_e2e::TARGETS {
        let dir = root.join(target);
        let entries = std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        let mut n = 0;
        for entry in entries {
            let path = entry.unwrap().path();
            let data = std::fs::read(&path).unwrap();
            let outcome = std::panic::catch_unwind(|| objloc_e2e::run(target, &data));
            assert!(outcome.is_ok(), "{target}: {} breaks its property", path.display());
            n += 1;
        }
        assert!(n > 0, "{target} has no corpus");
        replayed += n;
    }
    eprintln!("{replayed} corpus inputs replayed");
}

mod common;

/// Writes the seed corpus from real data (the demo's KITTI 00 queries and
/// keyframes, a real server's answer and export, the deployed settings, the
/// fixture's dataset files): `cargo test --release -p objloc-e2e --test
/// fuzz_corpus -- --ignored`. The fuzzers grow it; scripts/fuzz.sh keeps
/// the minimised result.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "writes fuzz/corpus; run by hand"]
async fn write_the_seed_corpus() {
    use objloc_core::codec::{encode, Codec, CompactParams};
    use objloc_proto::v1 as pb;
    use prost::Message as _;
    let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let root = here.join("../fuzz/corpus");
    let put = |target: &str, name: &str, bytes: &[u8]| {
        let dir = root.join(target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(name), bytes).unwrap();
    };
    let demo = objloc_demo::Demo::load();
    let q = &demo.queries[0];
    put("codec", "demo-query-wire13", &encode(&q.objects, Codec::Wire13).unwrap());
    put("codec", "demo-query-compact", &encode(&q.objects, Codec::Compact(CompactParams::default())).unwrap());
    let fix = pb::GpsFix { lat: q.lat, lon: q.lon, accuracy_m: Some(10.0), heading_deg: None };
    let request = pb::LocalizeRequest {
        objects: Some(pb::ObjectSet { payload: encode(&q.objects, Codec::Wire13).unwrap().into() }),
        fix: Some(fix),
        request_id: "seed".into(),
        timestamp_ns: Some(1),
        extraction_fingerprint: None,
        compact_answer: true,
        attitude: None,
        window: None,
        odometry: None,
        return_matches: false,
    };
    put("localize_request", "demo-query", &request.encode_to_vec());
    let upload = pb::UploadRequest {
        keyframes: demo.keyframes().iter().take(3).map(objloc_client::keyframe_message).collect(),
        ..Default::default()
    };
    put("upload_request", "demo-keyframes", &upload.encode_to_vec());
    let objects = objloc_core::io::http_json::objects(&q.objects);
    let body = objloc_core::io::http_json::localize_body(&q.objects, q.lat, q.lon, 10.0);
    put("json_bodies", "localize", body.to_string().as_bytes());
    let k = serde_json::json!({"id": 1, "lat": q.lat, "lon": q.lon, "height_m": 110.0, "q_wxyz": [1.0, 0.0, 0.0, 0.0], "objects": objects});
    put("json_bodies", "upload", serde_json::json!({"keyframes": [k]}).to_string().as_bytes());
    put("settings_toml", "deployed", &std::fs::read(here.join("../deploy/objloc.toml")).unwrap());
    let fx = here.join("fixtures/objects/kitti00");
    put("dataset_readers", "frame", &std::fs::read(fx.join("frames/000628.csv")).unwrap());
    let head = |p: std::path::PathBuf| {
        let text = std::fs::read_to_string(p).unwrap();
        text.lines().take(4).collect::<Vec<_>>().join("\n") + "\n"
    };
    put("dataset_readers", "pairs", head(fx.join("pairs.csv")).as_bytes());
    put("dataset_readers", "poses", head(fx.join("poses.csv")).as_bytes());

    // Real servers: a localised compact answer on the demo map, and the
    // export of a two-keyframe map.
    let dir = tempfile::tempdir().unwrap();
    let s = common::Server::start(dir.path(), |_| {}).await;
    common::upload_demo(&s, &demo).await;
    let r = s.localizer().await.localize(request).await.unwrap().into_inner();
    assert!(r.compact.len() > 2, "the seed answer is localised");
    put("answer", "demo-answer", &r.compact);
    s.stop().await;
    let dir = tempfile::tempdir().unwrap();
    let s = common::Server::start(dir.path(), |_| {}).await;
    let small = pb::UploadRequest {
        keyframes: demo.keyframes().iter().take(2).map(objloc_client::keyframe_message).collect(),
        ..Default::default()
    };
    let req = common::with_token(futures::stream::iter([small]), common::TOKEN);
    s.admin().await.upload_keyframes(req).await.unwrap();
    s.stop().await;
    let export = dir.path().join("map.olmap");
    let store = objloc_server::store::SledStore::open(dir.path()).unwrap();
    store.export(&export).unwrap();
    let bytes = std::fs::read(&export).unwrap();
    put("olmap_import", "two-keyframes", &bytes[7..bytes.len() - 8]);
}
