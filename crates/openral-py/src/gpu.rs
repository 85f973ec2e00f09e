//! `openral._native` GPU-tier probes: conversion of `nvmm` results only.

use crate::errors;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// NVRTC as the GPU tier finds it (or, with `path`, loaded from that file or folder):
/// `{"path", "builtins", "version", "archs"}`; raises GpuError saying where it looked.
#[pyfunction]
#[pyo3(signature = (path=None))]
pub fn nvrtc_info(py: Python<'_>, path: Option<std::path::PathBuf>) -> PyResult<Bound<'_, PyDict>> {
    let info = py
        .detach(|| match &path {
            Some(p) => nvmm::nvrtc::load_from(p),
            None => nvmm::nvrtc::info(),
        })
        .map_err(errors::gpu)?;
    let d = PyDict::new(py);
    d.set_item("path", info.path.to_string_lossy().to_string())?;
    d.set_item(
        "builtins",
        info.builtins.map(|p| p.to_string_lossy().to_string()),
    )?;
    d.set_item("version", info.version)?;
    d.set_item("archs", info.supported_archs)?;
    Ok(d)
}

/// Compiles the preprocessing kernel to a cubin for `sm_<major><minor>` (no GPU needed);
/// returns its size in bytes.
#[pyfunction]
pub fn compile_kernel(py: Python<'_>, major: u32, minor: u32) -> PyResult<usize> {
    py.detach(|| nvmm::nvrtc::compile_cubin((major, minor)))
        .map(|c| c.len())
        .map_err(errors::gpu)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(nvrtc_info, m)?)?;
    m.add_function(wrap_pyfunction!(compile_kernel, m)?)?;
    Ok(())
}
