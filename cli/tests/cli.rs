//! The `objloc` binary on the bundled real fixtures: documented JSON keys,
//! reproducibility across --threads/--limit, clear errors.

use std::path::{Path, PathBuf};
use std::process::Command;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn objloc(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_objloc")).args(args).output().expect("objloc runs")
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn eval_writes_the_documented_json_and_plot() {
    let dir = tempfile::tempdir().unwrap();
    let (j, png) = (dir.path().join("eval.json"), dir.path().join("cdf.png"));
    let ds = fixtures().join("objects/kitti07");
    let out = objloc(&[
        "eval",
        "--dataset",
        ds.to_str().unwrap(),
        "--limit",
        "120",
        "--estimator",
        "ransac",
        "--json",
        j.to_str().unwrap(),
        "--plot",
        png.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = json(&j);
    for key in [
        "dataset",
        "pairs_file",
        "matcher",
        "estimator",
        "classes",
        "degrade",
        "pairs",
        "localised",
        "not_localised",
        "wrong_confident",
        "rr",
        "rte_m_median",
        "rre_deg_median",
        "ms_per_pair_median",
        "ms_per_pair_p99",
        "ms_per_pair_max",
        "calibration",
    ] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    let cal = &v["calibration"];
    for key in ["xy_within_2sigma_pct", "yaw_within_2sigma_pct"] {
        let pct = cal[key].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&pct), "{key} = {pct}");
    }
    assert_eq!(v["dataset"], "kitti07");
    assert_eq!(v["pairs"], 120);
    assert_eq!(v["estimator"], "ransac");
    assert_eq!(v["wrong_confident"], 0);
    for frame in ["3d", "planar"] {
        for t in ["0.3m_1deg", "0.5m_5deg", "2m_5deg"] {
            assert!(v["rr"][frame][t].is_number(), "rr.{frame}.{t}");
        }
    }
    assert_eq!(v["rr"]["3d"]["0.5m_5deg"], 100.0);
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000, "plot written");
}

#[test]
fn a_pair_result_does_not_depend_on_threads_or_limit() {
    let dir = tempfile::tempdir().unwrap();
    let ds = fixtures().join("objects/kitti00");
    let run = |extra: &[&str], name: &str| {
        let p = dir.path().join(name);
        let mut args = vec![
            "eval",
            "--dataset",
            ds.to_str().unwrap(),
            "--pairs",
            "pairs_far.csv",
            "--degrade",
            "dropout=0.2,jitter_m=0.05",
            "--pairs-out",
            p.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let out = objloc(&args);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        // Everything but the timing column.
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect::<Vec<_>>()
    };
    let one = run(&["--limit", "60"], "a.csv");
    let two = run(&["--limit", "90", "--threads", "2"], "b.csv");
    assert_eq!(one[..], two[..61]);
}

#[test]
fn bench_bandwidth_reports_every_codec() {
    let dir = tempfile::tempdir().unwrap();
    let j = dir.path().join("bw.json");
    let ds = fixtures().join("objects/kitti07");
    let out = objloc(&["bench-bandwidth", "--dataset", ds.to_str().unwrap(), "--json", j.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = json(&j);
    assert_eq!(v["scans"], 165);
    for codec in ["wire13", "compact", "wire13+zstd"] {
        assert!(v["codecs"][codec]["bytes_per_object"].is_number(), "{codec}");
    }
    assert!(v["codecs"]["compact"]["bytes_per_object"].as_f64().unwrap() <= 5.0);
    assert!(v["codecs"]["wire13"]["bytes_per_object"].as_f64().unwrap() >= 13.0);
    assert!(v["raw_scan_bytes_mean"].as_f64().unwrap() > 1e6);
    // The query step: under 4 B an object on kitti07 (issue 15's target).
    assert!(v["compact_steps"]["30mm_z50mm"]["bytes_per_object"].as_f64().unwrap() <= 4.0);
    // The round trip on a real loopback server, every transport.
    let rt = &v["round_trip"];
    for t in ["grpc_compact", "grpc_wire13", "http_octet", "http_json"] {
        for k in ["request_bytes", "response_bytes", "wire_bytes_per_request"] {
            assert!(rt[t][k].as_f64().unwrap() > 0.0, "{t}.{k}");
        }
        assert!(rt[t]["localised_pct"].as_f64().unwrap() > 90.0, "{t}: the demo queries localise");
    }
    assert!(rt["grpc_compact"]["response_bytes"].as_f64().unwrap() <= 64.0, "compact answer ≤ 64 B with its frame");
    assert!(v["grpc_compact_30_objects"]["messages_bytes"].as_f64().unwrap() <= 250.0);
    assert!(
        rt["grpc_compact"]["wire_bytes_per_request"].as_f64().unwrap()
            < rt["grpc_wire13"]["wire_bytes_per_request"].as_f64().unwrap()
    );
}

#[test]
fn extract_writes_each_format_and_refuses_bad_files() {
    let dir = tempfile::tempdir().unwrap();
    let base = fixtures().join("scans/kitti08/000720");
    let unz = |ext: &str| {
        let data = zstd::decode_all(std::fs::File::open(base.with_extension(format!("{ext}.zst"))).unwrap()).unwrap();
        let p = dir.path().join(format!("000720.{ext}"));
        std::fs::write(&p, data).unwrap();
        p
    };
    let (bin, label) = (unz("bin"), unz("label"));
    for ext in ["csv", "ol13", "olc"] {
        let o = dir.path().join(format!("out.{ext}"));
        let out = objloc(&[
            "extract",
            "--scan",
            bin.to_str().unwrap(),
            "--labels",
            label.to_str().unwrap(),
            "-o",
            o.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stdout).contains("objects from"));
        assert!(std::fs::metadata(&o).unwrap().len() > 0);
    }
    // Truncated scan: clear error, non-zero exit.
    let bytes = std::fs::read(&bin).unwrap();
    let cut = dir.path().join("cut.bin");
    std::fs::write(&cut, &bytes[..bytes.len() - 7]).unwrap();
    let out = objloc(&["extract", "--scan", cut.to_str().unwrap(), "--labels", label.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("cut.bin") && err.contains("not a multiple of 16"), "{err}");
    // Labels of another scan.
    let other = dir.path().join("short.label");
    std::fs::write(&other, &std::fs::read(&label).unwrap()[..400]).unwrap();
    let out = objloc(&["extract", "--scan", bin.to_str().unwrap(), "--labels", other.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("do not belong together"));
}

#[test]
fn the_learned_matchers_run_and_their_missing_parts_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let ds = fixtures().join("objects/kitti07");
    let ds = ds.to_str().unwrap();
    // The real ONNX Runtime (scripts/test.sh sets ORT_DYLIB_PATH) on test-split pairs.
    for matcher in ["learned", "hybrid"] {
        let j = dir.path().join(format!("{matcher}.json"));
        let out = objloc(&[
            "eval",
            "--dataset",
            ds,
            "--pairs",
            "pairs_test.csv",
            "--matcher",
            matcher,
            "--estimator",
            "ransac",
            "--limit",
            "24",
            "--json",
            j.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v = json(&j);
        assert_eq!(v["matcher"], matcher);
        assert!(v["rr"]["3d"]["0.5m_5deg"].as_f64().unwrap() >= 90.0, "{matcher}: {v}");
    }
    // No runtime library: the message says what to install.
    let out = Command::new(env!("CARGO_BIN_EXE_objloc"))
        .args(["eval", "--dataset", ds, "--matcher", "learned", "--limit", "2"])
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/libonnxruntime.so") && err.contains("setup-ort.sh"), "{err}");
    // No model file: named.
    let out =
        objloc(&["eval", "--dataset", ds, "--matcher", "hybrid", "--model", "/nonexistent/m.onnx", "--limit", "2"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/m.onnx"));
    let out = objloc(&["eval", "--dataset", ds, "--degrade", "dropout=0.3,noise=1"]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown degrade key 'noise'"));
}

#[test]
fn demo_runs_the_whole_system_on_real_data() {
    let dir = tempfile::tempdir().unwrap();
    let (j, png) = (dir.path().join("demo.json"), dir.path().join("demo.png"));
    let out = objloc(&["demo", "--json", j.to_str().unwrap(), "--plot", png.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v = json(&j);
    for key in
        ["queries", "localised", "rr_planar_0.5m_5deg", "bytes_per_query_mean", "latency_ms_p50", "latency_ms_p99"]
    {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    let n = v["queries"].as_u64().unwrap();
    assert!(n >= 50);
    // Single scans against the landmark map: 82 % since what lasts decides
    // (a row of parked cars is one piece of evidence; 97.4 % when cars
    // decided, issue 30 — a vehicle's 30 m window gets it back).
    assert!(v["rr_planar_0.5m_5deg"].as_f64().unwrap() >= 78.0, "{v}");
    assert_eq!(v["wrong_confident"], 0);
    assert!(v["bytes_per_query_mean"].as_f64().unwrap() < 400.0);
    assert!(std::fs::metadata(&png).unwrap().len() > 10_000);
}

#[test]
fn a_reader_that_stops_early_is_not_a_crash() {
    let ds = fixtures().join("objects/kitti07");
    let mut child = Command::new(env!("CARGO_BIN_EXE_objloc"))
        .args(["bench-bandwidth", "--dataset", ds.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Close the read end before the child has printed anything (it first
    // reads 165 frames): every println! of the child then meets a broken pipe.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{:?}", out.status);
}

#[test]
fn bench_load_sends_the_frames_of_a_dataset_with_fixes_from_its_poses() {
    // A real server on loopback (port 0) with the demo map, in this process.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (grpc_url, stop) = serve(&rt, dir.path(), objloc_server::settings::MapKind::Keyframes, true);
    let out_dir = tempfile::tempdir().unwrap();
    let j = out_dir.path().join("load.json");
    let ds = fixtures().join("objects/kitti00");
    let out = objloc(&[
        "bench-load",
        "--server",
        &grpc_url,
        "--dataset",
        ds.to_str().unwrap(),
        "--concurrency",
        "4",
        "--requests",
        "300",
        "--json",
        j.to_str().unwrap(),
    ]);
    let _ = stop.send(());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}{}", stdout, String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("817 queries") && stdout.contains("from poses.csv"), "{stdout}");
    let v = json(&j);
    assert_eq!(v["requests"], 300);
    assert_eq!(v["errors"], 0, "{v}");
    assert!(v["rps"].as_f64().unwrap() > 0.0);
}

/// A server of `kind` on loopback in this process, on a store in `dir`
/// (with the demo map when `demo`): its gRPC URL and its stop signal.
fn serve(
    rt: &tokio::runtime::Runtime,
    dir: &Path,
    kind: objloc_server::settings::MapKind,
    demo: bool,
) -> (String, tokio::sync::oneshot::Sender<()>) {
    rt.block_on(async {
        let settings = objloc_server::settings::Settings {
            data_dir: dir.to_path_buf(),
            tokens: vec![UPLOAD_TOKEN.into()],
            map_kind: Some(kind),
            ..Default::default()
        };
        let store = objloc_server::store::SledStore::open(dir).unwrap();
        let service =
            std::sync::Arc::new(objloc_server::service::Service::new(std::sync::Arc::new(store), settings).unwrap());
        if demo {
            let keyframes: Vec<objloc_server::service::KeyframeRequest> =
                objloc_demo::Demo::load().keyframes().into_iter().map(Into::into).collect();
            let drives = objloc_server::service::drives_of(&keyframes);
            service.upload_as(&objloc_server::service::Actor::system("test"), keyframes, drives).await.unwrap();
        }
        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", grpc.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        tokio::spawn(objloc_server::run(grpc, http, service, async move {
            let _ = rx.await;
        }));
        (url, tx)
    })
}

const UPLOAD_TOKEN: &str = "cli-test-upload-token";

#[test]
fn map_build_names_a_drive_and_upload_resumes_per_server_and_refuses_conflicts() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let (dir_a, dir_b, work) =
        (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let landmarks = objloc_server::settings::MapKind::Landmarks;
    let (a, stop_a) = serve(&rt, dir_a.path(), landmarks, false);
    let (b, stop_b) = serve(&rt, dir_b.path(), landmarks, false);
    let map = work.path().join("map.jsonl");
    let ds = fixtures().join("objects/kitti00");
    let built = objloc(&[
        "map",
        "build",
        "--dataset",
        ds.to_str().unwrap(),
        "--origin",
        "49.011,8.4237",
        "--min-spacing-m",
        "0",
        "-o",
        map.to_str().unwrap(),
    ]);
    assert!(built.status.success(), "{}", String::from_utf8_lossy(&built.stderr));
    let text = std::fs::read_to_string(&map).unwrap();
    let first: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    let drive = first["drive"].as_str().unwrap().to_string();
    assert!(drive.starts_with("kitti00-"), "{drive}");
    let n = text.lines().count();
    let upload = |server: &str| objloc(&["upload", "--server", server, "--token", UPLOAD_TOKEN, map.to_str().unwrap()]);

    let out = upload(&a);
    let said = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "{said}{}", String::from_utf8_lossy(&out.stderr));
    assert!(said.contains(&format!("uploaded {n} keyframes")) && said.contains("drives ended"), "{said}");
    assert!(said.contains(&format!("{n} fused")), "{said}");
    // The same server again: nothing is sent. Another server: everything is.
    let again = String::from_utf8_lossy(&upload(&a).stdout).into_owned();
    assert!(again.contains("uploaded 0 keyframes") && again.contains(&format!("({n} acknowledged")), "{again}");
    let other = String::from_utf8_lossy(&upload(&b).stdout).into_owned();
    assert!(other.contains(&format!("uploaded {n} keyframes")) && other.contains("(0 acknowledged"), "{other}");

    // One keyframe changed under its (drive, id), its acknowledgement lost:
    // a conflict, printed, and a failing exit.
    let mut lines: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    lines[5]["height_m"] = serde_json::json!(lines[5]["height_m"].as_f64().unwrap() + 2.0);
    let body: String = lines.iter().map(|l| l.to_string() + "\n").collect();
    std::fs::write(&map, body).unwrap();
    std::fs::remove_file(work.path().join("map.jsonl.acked")).unwrap();
    let out = upload(&a);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "a conflict fails the upload");
    assert!(err.contains("conflict:") && err.contains(&format!("(drive {drive:?}, id {})", lines[5]["id"])), "{err}");
    let _ = (stop_a.send(()), stop_b.send(()));
}
