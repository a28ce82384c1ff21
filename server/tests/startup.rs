//! What an operator sees when the server cannot start: one line naming the
//! setting or the missing part, exit status 1, no backtrace.

use std::process::Command;

fn start(args: &[&str], envs: &[(&str, &str)]) -> (i32, String) {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_objloc-server"))
        .args(["--data", dir.path().to_str().unwrap(), "--grpc", "127.0.0.1:0", "--http", "127.0.0.1:0"])
        .args(args)
        .envs(envs.iter().copied())
        .env_remove("RUST_BACKTRACE")
        .env("RUST_LOG", "off")
        .output()
        .expect("objloc-server runs");
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn a_bad_setting_is_one_line_naming_it() {
    let (code, stderr) = start(&["--token", "short"], &[]);
    assert_eq!(code, 1, "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(
        stderr.starts_with("objloc-server: settings: tokens (operators' and viewers') must be at least 8 characters"),
        "{stderr}"
    );
}

#[test]
fn a_missing_onnx_runtime_is_one_line_saying_what_to_install() {
    let (code, stderr) =
        start(&["--matcher", "learned", "--ort-library", "/nonexistent/libonnxruntime.so.1.32.0"], &[]);
    assert_eq!(code, 1, "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.starts_with("objloc-server: matcher:"), "{stderr}");
    assert!(stderr.contains("/nonexistent/libonnxruntime.so.1.32.0") && stderr.contains("setup-ort.sh"), "{stderr}");
}
