//! Maps every core error variant onto the Python exception hierarchy in `openral.errors`.
//!
//! The classes are defined in Python (so they can carry attributes like `ManifestError.errors`)
//! and looked up here by name; this file is the only place that decides which is which.

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::types::PyType;

/// Builds an instance of `openral.errors.<class>` with `message`.
pub fn openral_error(py: Python<'_>, class: &str, message: String) -> PyErr {
    let cls = py
        .import("openral.errors")
        .and_then(|m| m.getattr(class))
        .and_then(|c| c.cast_into::<PyType>().map_err(PyErr::from));
    match cls {
        Ok(cls) => PyErr::from_type(cls, message),
        Err(_) => PyRuntimeError::new_err(format!("{class}: {message}")),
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
        E::Init(_) | E::MissingElement(_) | E::State(_) | E::Gst(_) => "BusError",
    };
    Python::attach(|py| openral_error(py, class, e.to_string()))
}
