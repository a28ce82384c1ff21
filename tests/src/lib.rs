//! End-to-end tests live in `tests/`; this library holds the properties
//! the fuzzers check (`fuzz/`, cargo-fuzz), one function per byte decoder
//! or request parser, so that `cargo test` replays the committed corpus
//! (`fuzz/corpus/<target>/`, `tests/tests/fuzz_corpus.rs`) through the same
//! code the fuzzers run. Each function panics when its property fails:
//! refused input is an `Err`, never a panic, and what is accepted keeps its
//! invariants (a decoded set re-encodes; a refused import leaves the store
//! as it was).

use std::io::Write as _;

use objloc_core::codec::{decode, encode, Codec};
use objloc_proto::v1 as pb;
use objloc_server::service::{validate, KeyframeRequest};
use prost::Message as _;

/// The fuzz targets, by name (the `fuzz_targets/*.rs` files and corpus folders).
pub const TARGETS: &[&str] = &[
    "codec",
    "answer",
    "localize_request",
    "upload_request",
    "json_bodies",
    "olmap_import",
    "settings_toml",
    "dataset_readers",
];

/// Runs target `name` on `data`.
///
/// # Panics
/// An unknown target, or a property that failed.
pub fn run(name: &str, data: &[u8]) {
    match name {
        "codec" => codec(data),
        "answer" => answer(data),
        "localize_request" => localize_request(data),
        "upload_request" => upload_request(data),
        "json_bodies" => json_bodies(data),
        "olmap_import" => olmap_import(data),
        "settings_toml" => settings_toml(data),
        "dataset_readers" => dataset_readers(data),
        other => panic!("no fuzz target {other}"),
    }
}

const LIMITS: validate::SetLimits = validate::SetLimits { max_bytes: 1 << 20, max_objects: 512, map_label_set: None };

/// Both object-set codecs: whatever decodes re-encodes (wire13), and a
/// second round trip changes nothing (quantisation is idempotent).
pub fn codec(data: &[u8]) {
    let Ok(set) = decode(data) else { return };
    let Ok(once) = encode(&set, Codec::Wire13) else { return }; // e.g. a coordinate beyond wire13's range
    let a = decode(&once).expect("our own encoding decodes");
    let b = decode(&encode(&a, Codec::Wire13).expect("a decoded set re-encodes")).expect("and decodes");
    assert_eq!(a, b, "wire13 round trip is not idempotent");
    assert_eq!(a.len(), set.len());
}

/// The compact answer: whatever decodes re-encodes to an answer that decodes the same.
pub fn answer(data: &[u8]) {
    use objloc_core::codec::answer::{decode_answer, encode_answer};
    let Ok(a) = decode_answer(data) else { return };
    let bytes = encode_answer(&a).expect("a decoded answer re-encodes");
    assert_eq!(decode_answer(&bytes).expect("and decodes"), a);
}

/// A gRPC localisation request through our conversion and validation: an
/// accepted set is within the limits, every coordinate finite.
pub fn localize_request(data: &[u8]) {
    let Ok(msg) = pb::LocalizeRequest::decode(data) else { return };
    let req = objloc_server::convert::localize_request(msg, None);
    if validate::fix(req.fix).is_err() {
        return;
    }
    if let Ok(set) = validate::object_set(&req.objects, &LIMITS) {
        assert!(set.len() <= LIMITS.max_objects);
        assert!(set.objects.iter().all(|o| o.position_m.iter().all(|v| v.is_finite())));
    }
}

/// A gRPC upload message through our checks (no store is written: the
/// check holds the records until the upload is complete).
pub fn upload_request(data: &[u8]) {
    let Ok(msg) = pb::UploadRequest::decode(data) else { return };
    let service = fuzz_service();
    let Ok(mut check) = service.upload_check() else { return };
    for k in msg.keyframes {
        let k: KeyframeRequest = objloc_server::convert::keyframe_request(k);
        if check.push(service, k).is_err() {
            break;
        }
    }
    assert!(check.len() <= service.settings().max_keyframes_per_upload);
}

/// The HTTP JSON bodies: localisation and upload, with our validation.
pub fn json_bodies(data: &[u8]) {
    if let Ok(body) = serde_json::from_slice::<objloc_server::json::LocalizeBody>(data) {
        let _ = validate::fix_parts(Some(body.lat), Some(body.lon), body.accuracy_m, body.heading_deg);
        let _ = validate::object_set(&objloc_server::service::ObjectsPayload::Json(body.objects), &LIMITS);
    }
    if let Ok(body) = serde_json::from_slice::<objloc_server::json::UploadBody>(data) {
        for k in body.keyframes {
            let _ = validate::object_set(&objloc_server::service::ObjectsPayload::Json(k.objects), &LIMITS);
        }
    }
}

/// A `.olmap` export: its body is framed with the right header and
/// checksum (so the fuzzer reaches the record parser); an import either
/// succeeds or leaves the (empty) store empty.
pub fn olmap_import(data: &[u8]) {
    use objloc_server::store::{MapStore as _, SledStore};
    let dir = tempfile::tempdir().expect("temp dir");
    let mut file = b"OLMAP1\n".to_vec();
    file.extend_from_slice(data);
    let checksum = objloc_core::hash::fnv1a64(&file);
    file.extend_from_slice(&checksum.to_le_bytes());
    let path = dir.path().join("map.olmap");
    std::fs::write(&path, &file).expect("write");
    let store = SledStore::open(&dir.path().join("store")).expect("open");
    if store.import(&path).is_err() {
        assert!(store.tiles().expect("tiles").is_empty(), "a refused import left records behind");
        assert!(store.mapped_positions().expect("positions").is_empty(), "a refused import left positions behind");
    }
}

/// Server settings from TOML: parsed or refused, then validated, never a panic.
pub fn settings_toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(s) = toml::from_str::<objloc_server::settings::Settings>(text) {
        let _ = s.validate();
    }
}

/// The dataset readers (frame, pairs and poses CSVs) and the KITTI scan and
/// label parsers.
pub fn dataset_readers(data: &[u8]) {
    use objloc_core::io::{parse_labels, parse_scan, read_frame_csv, read_pairs_csv, read_poses_csv, LabelFormat};
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("input.csv");
    std::fs::File::create(&path).and_then(|mut f| f.write_all(data)).expect("write");
    let _ = read_frame_csv(&path);
    let _ = read_pairs_csv(&path);
    let _ = read_poses_csv(&path);
    if let Ok(scan) = parse_scan(std::path::Path::new("input.bin"), data) {
        let _ = parse_labels(std::path::Path::new("input.label"), data, scan.points_m.len(), LabelFormat::Auto);
    }
}

/// One service for the whole fuzzing process (over a temp sled store that
/// nothing writes: uploads are only checked).
fn fuzz_service() -> &'static objloc_server::service::Service {
    use std::sync::{Arc, OnceLock};
    static SERVICE: OnceLock<(tempfile::TempDir, objloc_server::service::Service)> = OnceLock::new();
    &SERVICE
        .get_or_init(|| {
            let dir = tempfile::tempdir().expect("temp dir");
            let store = objloc_server::store::SledStore::open(dir.path()).expect("open");
            let settings = objloc_server::settings::Settings { data_dir: dir.path().to_owned(), ..Default::default() };
            let service = objloc_server::service::Service::new(Arc::new(store), settings).expect("service");
            (dir, service)
        })
        .1
}
