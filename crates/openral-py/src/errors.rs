//! Maps every core error variant onto the Python exception hierarchy in `openral.errors`.
//!
//! The classes are defined in Python (so they can carry attributes like `ManifestError.errors`)
//! and looked up here by name; this file is the only place that decides which is which.

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyType;

/// Builds an instance of `openral.errors.<class>` with `message` (and a stable `.code`).
pub fn openral_error(py: Python<'_>, class: &str, message: String, code: Option<&str>) -> PyErr {
    let cls = py
        .import("openral.errors")
        .and_then(|m| m.getattr(class))
        .and_then(|c| c.cast_into::<PyType>().map_err(PyErr::from));
    let err = match cls {
        Ok(cls) => PyErr::from_type(cls, message),
        Err(_) => return PyRuntimeError::new_err(format!("{class}: {message}")),
    };
    if let Some(code) = code {
        // Best effort: the message already says everything.
        let _ = err.value(py).setattr("code", code);
    }
    err
}

/// Runs one binding entry point: a panic in it (ours or a library's) becomes
/// `openral.OpenralError` with code `internal` and the panic's message, not PyO3's
/// `PanicException` (a `BaseException` that `except Exception` and `except OpenralError` miss).
pub fn guard<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(result) => result,
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic without a message".into());
            Err(Python::attach(|py| {
                openral_error(
                    py,
                    "OpenralError",
                    format!("internal error (a bug in openral, please report it): {what}"),
                    Some("internal"),
                )
            }))
        }
    }
}

/// The Python class of each camera-bus error.
pub fn bus(e: teebus::Error) -> PyErr {
    use teebus::Error as E;
    let class = match &e {
        E::Spec(_) => "SpecError",
        E::Source(_) => "SourceError",
        E::Frame(_) => "FrameError",
        E::BranchNotAttached(_) => "BranchNotAttached",
        E::BranchExists(_) => "BranchExists",
        E::BranchFailed { .. } => "BranchFailed",
        E::Cuda(_) => "GpuError",
        E::Init(_) | E::MissingElement(_) | E::State(_) | E::Gst(_) => "BusError",
    };
    Python::attach(|py| openral_error(py, class, e.to_string(), None))
}

/// Every GPU-tier error is a `GpuError`.
pub fn gpu(e: nvmm::Error) -> PyErr {
    Python::attach(|py| openral_error(py, "GpuError", e.to_string(), None))
}

/// Every inference error is a `DetectorError`, with the variant's stable `.code`.
pub fn detect(e: detect::Error) -> PyErr {
    Python::attach(|py| openral_error(py, "DetectorError", e.to_string(), Some(e.code())))
}

/// A `DetectorError` for bad arguments (`.code = "bad_argument"`).
pub fn detector_bad_argument(message: String) -> PyErr {
    Python::attach(|py| openral_error(py, "DetectorError", message, Some("bad_argument")))
}
