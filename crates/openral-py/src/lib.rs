//! `openral._native`: the PyO3 face of the core crates. Conversion and error mapping only;
//! behaviour lives in `teebus`, `detect` and friends, and the public Python API in `openral.*`.

mod bus;
mod convert;
mod decode;
mod detect;
mod errors;
mod frame;
mod gpu;
mod observe;
mod spec;

use pyo3::prelude::*;

/// Panics with `message` inside the binding boundary's guard: what any entry point's panic
/// becomes (`OpenralError`, code `internal`) is checked with it (a test hook).
#[cfg(feature = "test-hooks")]
#[pyfunction]
fn _panic(message: &str) -> PyResult<()> {
    errors::guard(|| panic!("{message}"))
}

/// Ends teebus's idle branch worker threads now; returns how many (a test hook: tests that
/// count threads start from none).
#[cfg(feature = "test-hooks")]
#[pyfunction]
fn _release_branch_workers() -> usize {
    teebus::release_idle_branch_workers()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<bus::NativeBus>()?;
    m.add_class::<bus::NativeLeg>()?;
    m.add_class::<bus::NativeBranch>()?;
    m.add_class::<spec::BranchSpec>()?;
    m.add_class::<spec::Source>()?;
    m.add_class::<spec::BusOptions>()?;
    m.add("DEFAULT_JPEG_QUALITY", spec::DEFAULT_JPEG_QUALITY)?;
    m.add("MAX_BATCH", ::detect::MAX_BATCH)?;
    m.add_class::<frame::Frame>()?;
    m.add_class::<bus::LegStats>()?;
    m.add_class::<bus::BranchStats>()?;
    m.add_class::<bus::Feed>()?;
    m.add_class::<frame::NativeVideoWriter>()?;
    m.add_class::<bus::NativeRateSchedule>()?;
    m.add_function(wrap_pyfunction!(bus::gstreamer_version, m)?)?;
    m.add_function(wrap_pyfunction!(convert::percentile, m)?)?;
    m.add_function(wrap_pyfunction!(convert::background_nice, m)?)?;
    m.add_function(wrap_pyfunction!(convert::background_idle, m)?)?;
    m.add_function(wrap_pyfunction!(convert::lower_thread_priority, m)?)?;
    m.add_function(wrap_pyfunction!(bus::has_element, m)?)?;
    m.add_function(wrap_pyfunction!(bus::cuda_decoders, m)?)?;
    m.add_function(wrap_pyfunction!(bus::decoder_for, m)?)?;
    m.add_function(wrap_pyfunction!(bus::ros_image_encodings, m)?)?;
    #[cfg(feature = "test-hooks")]
    {
        m.add_function(wrap_pyfunction!(_panic, m)?)?;
        m.add_function(wrap_pyfunction!(_release_branch_workers, m)?)?;
        m.add_function(wrap_pyfunction!(errors::_core_error_samples, m)?)?;
    }
    detect::register(m)?;
    decode::register(m)?;
    gpu::register(m)?;
    observe::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
