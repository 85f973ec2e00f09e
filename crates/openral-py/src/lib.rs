//! `openral._native`: the PyO3 face of the core crates. Conversion and error mapping only;
//! behaviour lives in `teebus`, `detect` and friends, and the public Python API in `openral.*`.

mod bus;
mod detect;
mod errors;
mod gpu;

use pyo3::prelude::*;

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<bus::NativeBus>()?;
    m.add_class::<bus::NativeBranch>()?;
    m.add_class::<bus::Frame>()?;
    m.add_class::<bus::LegStats>()?;
    m.add_class::<bus::BranchStats>()?;
    m.add_function(wrap_pyfunction!(bus::gstreamer_version, m)?)?;
    m.add_function(wrap_pyfunction!(bus::has_element, m)?)?;
    detect::register(m)?;
    gpu::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
