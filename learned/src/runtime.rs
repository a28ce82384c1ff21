//! Finding and loading the ONNX Runtime shared library (ort `load-dynamic`).
//!
//! The library comes from the `onnxruntime` wheel on PyPI, which ships
//! `onnxruntime/capi/libonnxruntime.so.<version>`; `scripts/setup-ort.sh`
//! unpacks it into `.ort/pkgs`. Looked up, in order:
//! 1. the library a setting names ([`use_library`]: `--ort-library` of the
//!    server and the CLI, `ort_library` in the server's TOML);
//! 2. `$ORT_DYLIB_PATH`;
//! 3. `.ort/pkgs` in the working directory or any folder above it, or above
//!    the running executable (a `target/…/objloc` inside the repository);
//! 4. an `onnxruntime` wheel installed for the `python3` on `PATH`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::LearnedError;

/// The ONNX Runtime release the model was exported and tested with.
pub const ORT_VERSION: &str = "1.32.0";

/// What a user is told to do when the library is missing.
pub fn install_hint() -> String {
    format!(
        "install it with `./scripts/setup-ort.sh` (pip install onnxruntime=={ORT_VERSION} into .ort/pkgs) \
         or point ORT_DYLIB_PATH at libonnxruntime.so"
    )
}

static CHOSEN: OnceLock<PathBuf> = OnceLock::new();

/// Names the library to load (step 1 of the search order). Call it before
/// the first model is loaded; later calls are ignored (one runtime per process).
pub fn use_library(path: &Path) {
    let _ = CHOSEN.set(path.to_path_buf());
}

fn must_exist(p: PathBuf, what: &str) -> Result<PathBuf, LearnedError> {
    if p.is_file() {
        Ok(p)
    } else {
        Err(LearnedError::Runtime(format!("{what} {} is not a file; {}", p.display(), install_hint())))
    }
}

/// The ONNX Runtime library this process would load.
pub fn find_library() -> Result<PathBuf, LearnedError> {
    if let Some(p) = CHOSEN.get() {
        return must_exist(p.clone(), "the ONNX Runtime library");
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        return must_exist(PathBuf::from(p), "ORT_DYLIB_PATH =");
    }
    let mut roots: Vec<PathBuf> =
        std::env::current_dir().map(|d| d.ancestors().map(Path::to_path_buf).collect()).unwrap_or_default();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    for root in roots {
        if let Some(found) = capi_library(&root.join(".ort").join("pkgs").join("onnxruntime")) {
            return Ok(found);
        }
    }
    if let Some(found) = python_onnxruntime_dir().and_then(|d| capi_library(&d)) {
        return Ok(found);
    }
    Err(LearnedError::Runtime(format!(
        "the ONNX Runtime library (libonnxruntime.so) was not found; {}",
        install_hint()
    )))
}

/// `onnxruntime/capi/libonnxruntime.so.*` under a package folder.
fn capi_library(package: &Path) -> Option<PathBuf> {
    let mut found: Vec<PathBuf> = std::fs::read_dir(package.join("capi"))
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("libonnxruntime.so")))
        .collect();
    found.sort();
    found.pop()
}

fn python_onnxruntime_dir() -> Option<PathBuf> {
    let out = std::process::Command::new("python3")
        .args(["-c", "import onnxruntime, os; print(os.path.dirname(onnxruntime.__file__))"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    out.status.success().then(|| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
}

/// Loads ONNX Runtime once per process and returns its environment (ort
/// allows one; it panics on a library it cannot load, so the file is
/// checked first). The environment lives as long as the process.
pub fn init() -> Result<&'static ort::environment::Environment, LearnedError> {
    static ENV: OnceLock<Result<ort::environment::Environment, String>> = OnceLock::new();
    let r = ENV.get_or_init(|| {
        let path = find_library().map_err(|e| e.to_string())?;
        let builder =
            ort::init_from(&path).map_err(|e| format!("loading {}: {e}; {}", path.display(), install_hint()))?;
        builder.with_name("objloc").build().map_err(|e| format!("starting ONNX Runtime from {}: {e}", path.display()))
    });
    r.as_ref().map_err(|e| LearnedError::Runtime(e.clone()))
}
