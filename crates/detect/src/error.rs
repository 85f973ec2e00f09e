//! The crate's one error type. Every fallible function in `detect` returns [`Result`].

use std::path::PathBuf;

/// Everything that can go wrong while loading the runtime, a model, or running a detector.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No ONNX Runtime shared library at the path tried (or no path was given at all).
    #[error(
        "ONNX Runtime library not found ({tried}): {reason}; install it with \
         `pip install onnxruntime` (or onnxruntime-gpu), or set ORT_DYLIB_PATH to the absolute \
         path of libonnxruntime.so"
    )]
    RuntimeMissing {
        /// The path that was tried, or a description of where we looked.
        tried: String,
        /// Why the path did not give a library.
        reason: String,
    },

    /// The library loaded but is older than the ONNX Runtime API this crate is built for.
    #[error(
        "ONNX Runtime at {path} is version {found}, older than the minimum {minimum}; \
         upgrade with `pip install -U onnxruntime`"
    )]
    RuntimeTooOld {
        /// The library file.
        path: PathBuf,
        /// The version string the library reports.
        found: String,
        /// The oldest version accepted.
        minimum: String,
    },

    /// The file exists but is not a usable ONNX Runtime library (not loadable, no API, ...).
    #[error("cannot load ONNX Runtime from {path}: {reason}")]
    RuntimeLoad {
        /// The library file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },

    /// A runtime was already loaded from another file; one process holds one runtime.
    #[error(
        "ONNX Runtime is already loaded from {loaded}; cannot load a second one from {requested}"
    )]
    RuntimeConflict {
        /// The library loaded first.
        loaded: PathBuf,
        /// The library asked for now.
        requested: PathBuf,
    },

    /// The model file is missing, unreadable or not a valid ONNX graph.
    #[error("cannot load model {path}: {reason}")]
    ModelLoad {
        /// The model file.
        path: PathBuf,
        /// What ONNX Runtime (or the file system) said.
        reason: String,
    },

    /// The model's inputs or outputs do not have the shape the chosen engine needs.
    #[error("model does not fit the detector: expected {expected}, found {found}")]
    ModelMismatch {
        /// What the engine and configuration need.
        expected: String,
        /// What the model declares (or produced).
        found: String,
    },

    /// The frame handed to preprocessing is inconsistent (size, stride, buffer length).
    #[error("bad frame: {reason}")]
    BadFrame {
        /// What is wrong with it.
        reason: String,
    },

    /// A configuration value is out of range (zero size, zero std, wrong buffer length, ...).
    #[error("bad detector configuration: {reason}")]
    BadConfig {
        /// What is wrong with it.
        reason: String,
    },

    /// Raw model outputs handed to a decoder have inconsistent lengths.
    #[error("bad model output: {reason}")]
    BadOutput {
        /// What is wrong with them.
        reason: String,
    },

    /// ONNX Runtime failed while running the session.
    #[error("inference failed: {0}")]
    Inference(String),
}

impl Error {
    /// A stable snake_case code per variant (`runtime_missing`, `model_mismatch`, ...), for
    /// callers that branch on the kind of failure (the Python binding sets it as `.code`).
    pub fn code(&self) -> &'static str {
        match self {
            Error::RuntimeMissing { .. } => "runtime_missing",
            Error::RuntimeTooOld { .. } => "runtime_too_old",
            Error::RuntimeLoad { .. } => "runtime_load",
            Error::RuntimeConflict { .. } => "runtime_conflict",
            Error::ModelLoad { .. } => "model_load",
            Error::ModelMismatch { .. } => "model_mismatch",
            Error::BadFrame { .. } => "bad_frame",
            Error::BadConfig { .. } => "bad_config",
            Error::BadOutput { .. } => "bad_output",
            Error::Inference(_) => "inference",
        }
    }
}

/// `Result` with [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
