//! objloc's learned object matcher: the network of "That's My Point"
//! (Pramatarov et al., ICRA 2024), trained by `train/`, exported to ONNX and
//! run by ONNX Runtime through `ort` (`load-dynamic`: the library is found at
//! run time, see [`runtime`]). Kept out of `objloc-core` so the core stays
//! free of native dependencies.

pub mod matcher;
pub mod model;
pub mod runtime;

pub use matcher::{net_input, LearnedMatcher, LearnedParams, Mode};
pub use model::{LearnedModel, NetInput, Scores, BUNDLED_MODEL};

/// What can go wrong with the learned matcher.
#[derive(Debug, thiserror::Error)]
pub enum LearnedError {
    /// ONNX Runtime is missing or would not load.
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    /// The model would not load.
    #[error("model: {0}")]
    Model(String),
    /// Inputs the network cannot take.
    #[error("input: {0}")]
    Input(String),
    /// Inference failed.
    #[error("inference: {0}")]
    Inference(String),
}
