//! The exported network (`model/matcher.onnx`, made by `train/`): object
//! sets in, the dual-normalised score matrix out. Sessions are pooled, one
//! per concurrent caller, each on one intra-op thread (the server and `eval`
//! parallelise across requests, not inside one).

use std::borrow::Cow;
use std::path::Path;
use std::sync::Mutex;

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;

use crate::{runtime, LearnedError};

/// The shipped model, compiled in so a binary needs no model path.
pub static BUNDLED_MODEL: &[u8] = include_bytes!("../model/matcher.onnx");

/// Input and output names of the exported graph (train/objloc_train/export.py).
const INPUTS: [&str; 4] = ["xyz_a", "cls_a", "xyz_b", "cls_b"];
const OUTPUT: &str = "scores";

/// One object set as the network reads it.
#[derive(Debug, Clone, Default)]
pub struct NetInput {
    /// Centroids, metres, row-major [n, 3].
    pub xyz: Vec<f32>,
    /// SemanticKITTI training ids (0–18).
    pub classes: Vec<i64>,
}

impl NetInput {
    /// Objects in the set.
    pub fn len(&self) -> usize {
        self.classes.len()
    }

    /// Whether the set is empty.
    pub fn is_empty(&self) -> bool {
        self.classes.is_empty()
    }
}

/// Scores of every (a, b) object pair, row-major [n_a, n_b].
#[derive(Debug, Clone)]
pub struct Scores {
    /// Rows (objects of set a).
    pub rows: usize,
    /// Columns (objects of set b).
    pub cols: usize,
    /// Row-major values.
    pub values: Vec<f32>,
}

impl Scores {
    /// Score of a's object `i` against b's object `j`.
    pub fn get(&self, i: usize, j: usize) -> f32 {
        self.values[i * self.cols + j]
    }
}

/// The network, ready to run.
pub struct LearnedModel {
    bytes: Cow<'static, [u8]>,
    idle: Mutex<Vec<Session>>,
}

impl LearnedModel {
    /// The model compiled into this build.
    pub fn bundled() -> Result<LearnedModel, LearnedError> {
        LearnedModel::from_bytes(Cow::Borrowed(BUNDLED_MODEL))
    }

    /// A model from an `.onnx` file.
    pub fn from_file(path: &Path) -> Result<LearnedModel, LearnedError> {
        let bytes = std::fs::read(path).map_err(|e| LearnedError::Model(format!("reading {}: {e}", path.display())))?;
        LearnedModel::from_bytes(Cow::Owned(bytes))
    }

    fn from_bytes(bytes: Cow<'static, [u8]>) -> Result<LearnedModel, LearnedError> {
        let model = LearnedModel { bytes, idle: Mutex::new(Vec::new()) };
        // Build one session now so a bad model fails here, not on a request.
        let session = model.new_session()?;
        model.idle.lock().expect("session pool poisoned").push(session);
        Ok(model)
    }

    fn new_session(&self) -> Result<Session, LearnedError> {
        let err = |e: String| LearnedError::Model(format!("loading the ONNX model: {e}"));
        Session::builder(runtime::init()?)
            .map_err(|e| err(e.to_string()))?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| err(e.to_string()))?
            .with_intra_threads(1)
            .map_err(|e| err(e.to_string()))?
            .with_inter_threads(1)
            .map_err(|e| err(e.to_string()))?
            .commit_from_memory(&self.bytes)
            .map_err(|e| err(e.to_string()))
    }

    /// Scores of `a`'s objects against `b`'s. Both sets need ≥ 2 objects.
    pub fn scores(&self, a: &NetInput, b: &NetInput) -> Result<Scores, LearnedError> {
        if a.len() < 2 || b.len() < 2 || a.xyz.len() != 3 * a.len() || b.xyz.len() != 3 * b.len() {
            return Err(LearnedError::Input(format!(
                "the network needs two sets of ≥ 2 objects with 3 coordinates each (got {} and {})",
                a.len(),
                b.len()
            )));
        }
        let taken = self.idle.lock().expect("session pool poisoned").pop();
        let mut session = match taken {
            Some(s) => s,
            None => self.new_session()?,
        };
        let result = run(&mut session, a, b);
        self.idle.lock().expect("session pool poisoned").push(session);
        result
    }
}

fn run(session: &mut Session, a: &NetInput, b: &NetInput) -> Result<Scores, LearnedError> {
    let err = |e: ort::Error| LearnedError::Inference(e.to_string());
    let (n, m) = (a.len(), b.len());
    let outputs = session
        .run(ort::inputs![
            INPUTS[0] => TensorRef::from_array_view(([n, 3], a.xyz.as_slice())).map_err(err)?,
            INPUTS[1] => TensorRef::from_array_view(([n], a.classes.as_slice())).map_err(err)?,
            INPUTS[2] => TensorRef::from_array_view(([m, 3], b.xyz.as_slice())).map_err(err)?,
            INPUTS[3] => TensorRef::from_array_view(([m], b.classes.as_slice())).map_err(err)?,
        ])
        .map_err(err)?;
    let scores = outputs[OUTPUT].try_extract_array::<f32>().map_err(err)?;
    if scores.shape() != [n, m] {
        return Err(LearnedError::Inference(format!("scores of shape {:?}, expected [{n}, {m}]", scores.shape())));
    }
    Ok(Scores { rows: n, cols: m, values: scores.iter().copied().collect() })
}
