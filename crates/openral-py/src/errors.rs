//! Maps every core error variant onto the Python exception hierarchy in `openral.errors`.
//!
//! The classes are defined in Python (so they can carry attributes like `ManifestError.errors`);
//! this file is the only place that decides which is which. Each class is looked up once and
//! kept ([`Class`]), and every exception gets the variant's stable `.code` from its core crate
//! (`teebus::Error::code`, `nvmm::Error::code`, `detect::Error::code`).

use pyo3::exceptions::PyRuntimeError;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyType;

/// The `openral.errors` classes the core's errors become.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Class {
    Openral,
    Bus,
    Source,
    Spec,
    Frame,
    BranchNotAttached,
    BranchExists,
    BranchFailed,
    Gpu,
    Detector,
}

const CLASSES: usize = 10;
static CELLS: [PyOnceLock<Py<PyType>>; CLASSES] = [const { PyOnceLock::new() }; CLASSES];

impl Class {
    fn name(self) -> &'static str {
        match self {
            Class::Openral => "OpenralError",
            Class::Bus => "BusError",
            Class::Source => "SourceError",
            Class::Spec => "SpecError",
            Class::Frame => "FrameError",
            Class::BranchNotAttached => "BranchNotAttached",
            Class::BranchExists => "BranchExists",
            Class::BranchFailed => "BranchFailed",
            Class::Gpu => "GpuError",
            Class::Detector => "DetectorError",
        }
    }

    fn get<'py>(self, py: Python<'py>) -> PyResult<&'py Bound<'py, PyType>> {
        CELLS[self as usize].import(py, "openral.errors", self.name())
    }
}

/// Builds an instance of `openral.errors.<class>` with `message` and `.code`.
pub fn openral_error(py: Python<'_>, class: Class, message: String, code: Option<&str>) -> PyErr {
    let err = match class.get(py) {
        Ok(cls) => PyErr::from_type(cls.clone(), message),
        // Only if openral.errors cannot be imported at all (a broken install).
        Err(e) => {
            return PyRuntimeError::new_err(format!("{}: {message} ({e})", class.name()));
        }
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
                    Class::Openral,
                    format!("internal error (a bug in openral, please report it): {what}"),
                    Some("internal"),
                )
            }))
        }
    }
}

/// The Python class of a camera-bus error.
fn bus_class(e: &teebus::Error) -> Class {
    use teebus::Error as E;
    match e {
        E::Spec(_) => Class::Spec,
        E::Source(_) | E::SourceNotFound(_) => Class::Source,
        E::Frame(_) => Class::Frame,
        E::BranchNotAttached(_) => Class::BranchNotAttached,
        E::BranchExists(_) => Class::BranchExists,
        E::BranchFailed { .. } => Class::BranchFailed,
        E::Cuda(_) => Class::Gpu,
        E::Init(_) | E::MissingElement(_) | E::State(_) | E::Gst(_) => Class::Bus,
    }
}

/// A camera-bus error (or a format name the bus refused) as its Python exception.
pub fn bus(e: impl Into<teebus::Error>) -> PyErr {
    let e = e.into();
    Python::attach(|py| openral_error(py, bus_class(&e), e.to_string(), Some(e.code())))
}

/// Every GPU-tier error is a `GpuError`, with the variant's `.code`.
pub fn gpu(e: nvmm::Error) -> PyErr {
    Python::attach(|py| openral_error(py, Class::Gpu, e.to_string(), Some(e.code())))
}

/// Every inference error is a `DetectorError`, with the variant's stable `.code`.
pub fn detect(e: detect::Error) -> PyErr {
    Python::attach(|py| openral_error(py, Class::Detector, e.to_string(), Some(e.code())))
}

/// A `DetectorError` for bad arguments (`.code = "bad_argument"`).
pub fn detector_bad_argument(message: String) -> PyErr {
    Python::attach(|py| openral_error(py, Class::Detector, message, Some("bad_argument")))
}

/// One error of every core variant, as the exception a caller would get: `(crate, variant,
/// exception)` triples, for the test that checks every variant's class and code (a test hook).
#[cfg(feature = "test-hooks")]
#[pyfunction]
pub fn _core_error_samples(py: Python<'_>) -> PyResult<Bound<'_, pyo3::types::PyList>> {
    let out = pyo3::types::PyList::empty(py);
    for (name, e) in samples::bus() {
        out.append(("teebus", name, bus(e).into_value(py)))?;
    }
    for (name, e) in samples::gpu() {
        out.append(("nvmm", name, gpu(e).into_value(py)))?;
    }
    for (name, e) in samples::detect() {
        out.append(("detect", name, detect(e).into_value(py)))?;
    }
    Ok(out)
}

/// One value of every variant of each core crate's error, named.
#[cfg(feature = "test-hooks")]
mod samples {
    use std::path::PathBuf;

    fn s() -> String {
        "sample".to_string()
    }

    fn p() -> PathBuf {
        PathBuf::from("/x")
    }

    pub(super) fn bus() -> Vec<(&'static str, teebus::Error)> {
        vec![
            ("Init", teebus::Error::Init(s())),
            ("Spec", teebus::Error::Spec(s())),
            ("Source", teebus::Error::Source(s())),
            ("SourceNotFound", teebus::Error::SourceNotFound(s())),
            ("Frame", teebus::Error::Frame(s())),
            ("BranchNotAttached", teebus::Error::BranchNotAttached(s())),
            ("BranchExists", teebus::Error::BranchExists(s())),
            (
                "BranchFailed",
                teebus::Error::BranchFailed {
                    name: s(),
                    reason: s(),
                },
            ),
            (
                "MissingElement",
                teebus::Error::MissingElement("x264enc".into()),
            ),
            ("State", teebus::Error::State(s())),
            ("Cuda", teebus::Error::Cuda(s())),
            ("Gst", teebus::Error::Gst(s())),
        ]
    }

    pub(super) fn gpu() -> Vec<(&'static str, nvmm::Error)> {
        vec![
            ("NoDriver", nvmm::Error::NoDriver(s())),
            (
                "NvrtcMissing",
                nvmm::Error::NvrtcMissing {
                    searched: vec![PathBuf::from("/x")],
                },
            ),
            (
                "Compile",
                nvmm::Error::Compile {
                    arch: (9, 0),
                    log: s(),
                },
            ),
            ("Cuda", nvmm::Error::Cuda(s())),
            ("BadSurface", nvmm::Error::BadSurface(s())),
            ("Unsupported", nvmm::Error::Unsupported(s())),
        ]
    }

    pub(super) fn detect() -> Vec<(&'static str, detect::Error)> {
        vec![
            (
                "RuntimeMissing",
                detect::Error::RuntimeMissing {
                    tried: s(),
                    reason: s(),
                },
            ),
            (
                "RuntimeTooOld",
                detect::Error::RuntimeTooOld {
                    path: p(),
                    found: s(),
                    minimum: s(),
                },
            ),
            (
                "RuntimeLoad",
                detect::Error::RuntimeLoad {
                    path: p(),
                    reason: s(),
                },
            ),
            (
                "RuntimeConflict",
                detect::Error::RuntimeConflict {
                    loaded: p(),
                    requested: p(),
                },
            ),
            (
                "ModelLoad",
                detect::Error::ModelLoad {
                    path: p(),
                    reason: s(),
                },
            ),
            (
                "ModelMismatch",
                detect::Error::ModelMismatch {
                    expected: s(),
                    found: s(),
                },
            ),
            ("BadFrame", detect::Error::BadFrame { reason: s() }),
            ("BadConfig", detect::Error::BadConfig { reason: s() }),
            ("BadOutput", detect::Error::BadOutput { reason: s() }),
            ("Inference", detect::Error::Inference(s())),
        ]
    }
}
