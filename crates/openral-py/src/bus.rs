//! `openral._native` camera-bus classes: conversion between Python values and `teebus` types.

use crate::errors;
use pyo3::buffer::PyUntypedBuffer;
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::ffi::{c_int, c_void};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use teebus::{BranchSpec, CameraPipeline, PipelineOptions, PixelFormat, Resize, SourceSpec};

/// A caller's timeout (SpecError naming it when negative or NaN).
pub(crate) fn timeout(seconds: f64) -> PyResult<Duration> {
    teebus::wait_time("timeout", seconds).map_err(errors::bus)
}

/// How long one wait lasts before Python gets a chance to run its signal handlers (Ctrl-C).
const SIGNAL_SLICE: Duration = Duration::from_millis(100);

/// Waits up to `total` for `f` to give something, in slices of [`SIGNAL_SLICE`] with the GIL
/// released, checking for signals between slices: Ctrl-C interrupts a long `pull` or `latest`
/// within about 100 ms (as `KeyboardInterrupt`).
pub(crate) fn interruptible<T: Send>(
    py: Python<'_>,
    total: Duration,
    mut f: impl FnMut(Duration) -> teebus::Result<Option<T>> + Send,
) -> PyResult<Option<T>> {
    let deadline = std::time::Instant::now() + total;
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        let slice = left.min(SIGNAL_SLICE);
        let got = py.detach(|| f(slice)).map_err(errors::bus)?;
        if got.is_some() || left <= slice {
            return Ok(got);
        }
        py.check_signals()?;
    }
}

fn format(name: &str) -> PyResult<PixelFormat> {
    PixelFormat::parse(name).map_err(errors::bus)
}

/// A Python int of any size: one beyond `i64` keeps its text (for the SpecError naming it)
/// instead of failing the conversion with an OverflowError.
pub(crate) struct AnyInt(Result<i64, String>);

impl<'a, 'py> FromPyObject<'a, 'py> for AnyInt {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        match obj.extract::<i64>() {
            Ok(v) => Ok(AnyInt(Ok(v))),
            Err(e) if e.is_instance_of::<pyo3::exceptions::PyOverflowError>(obj.py()) => {
                Ok(AnyInt(Err(obj.str()?.to_string())))
            }
            Err(e) => Err(e),
        }
    }
}

/// A size or count from Python: negative or huge values are a SpecError naming the field, not an
/// OverflowError from the conversion.
fn dim(what: &str, v: Option<AnyInt>) -> PyResult<Option<u32>> {
    match v.map(|v| v.0) {
        None => Ok(None),
        Some(Ok(v)) if (0..=i64::from(u32::MAX)).contains(&v) => Ok(Some(v as u32)),
        Some(Ok(v)) => Err(errors::bus(teebus::Error::Spec(format!(
            "{what} {v} is invalid (must be 0..={})",
            u32::MAX
        )))),
        Some(Err(text)) => Err(errors::bus(teebus::Error::Spec(format!(
            "{what} {text} is invalid (must be 0..={})",
            u32::MAX
        )))),
    }
}

fn need_dim(what: &str, v: Option<AnyInt>) -> PyResult<u32> {
    dim(what, v)?
        .ok_or_else(|| errors::bus(teebus::Error::Spec(format!("source: '{what}' is required"))))
}

fn source_from_dict(d: &Bound<'_, PyDict>) -> PyResult<SourceSpec> {
    fn get<'py, T: for<'a> FromPyObject<'a, 'py>>(
        d: &Bound<'py, PyDict>,
        k: &str,
    ) -> PyResult<Option<T>> {
        match d.get_item(k)? {
            Some(v) if !v.is_none() => Ok(Some(v.extract::<T>().map_err(Into::into)?)),
            _ => Ok(None),
        }
    }
    fn need<'py, T: for<'a> FromPyObject<'a, 'py>>(d: &Bound<'py, PyDict>, k: &str) -> PyResult<T> {
        get(d, k)?
            .ok_or_else(|| errors::bus(teebus::Error::Spec(format!("source: '{k}' is required"))))
    }
    let kind: String = need(d, "kind")?;
    let spec = match kind.as_str() {
        "test_pattern" => SourceSpec::TestPattern {
            width: need_dim("width", get(d, "width")?)?,
            height: need_dim("height", get(d, "height")?)?,
            fps: need(d, "fps")?,
            pattern: get(d, "pattern")?.unwrap_or_else(|| "smpte".to_string()),
            format: format(&get::<String>(d, "format")?.unwrap_or_else(|| "RGB".into()))?,
        },
        "file" => SourceSpec::file(
            need::<PathBuf>(d, "path")?,
            get(d, "loop")?.unwrap_or(false),
        )
        .map_err(errors::bus)?,
        "uri" => SourceSpec::Uri {
            uri: need(d, "uri")?,
            looping: get(d, "loop")?.unwrap_or(false),
            live: get(d, "live")?,
        },
        "v4l2" => SourceSpec::V4l2 {
            device: need(d, "device")?,
            width: dim("width", get(d, "width")?)?,
            height: dim("height", get(d, "height")?)?,
            fps: get(d, "fps")?,
        },
        "images" => SourceSpec::Images {
            paths: SourceSpec::expand_images(&need::<Vec<PathBuf>>(d, "paths")?)
                .map_err(errors::bus)?,
            fps: need(d, "fps")?,
            width: dim("width", get(d, "width")?)?,
            height: dim("height", get(d, "height")?)?,
            looping: get(d, "loop")?.unwrap_or(true),
        },
        "mcap" => SourceSpec::Mcap {
            path: need(d, "path")?,
            topic: get(d, "topic")?,
            looping: need(d, "loop")?,
            rate: need(d, "rate")?,
            recorded_stamps: need(d, "recorded_stamps")?,
            start_paused: get(d, "start_paused")?.unwrap_or(false),
        },
        "appsrc" => SourceSpec::AppSrc {
            width: need_dim("width", get(d, "width")?)?,
            height: need_dim("height", get(d, "height")?)?,
            fps: need(d, "fps")?,
            format: format(&get::<String>(d, "format")?.unwrap_or_else(|| "RGB".into()))?,
        },
        other => {
            return Err(errors::bus(teebus::Error::Spec(format!(
            "unknown source kind '{other}' (test_pattern, file, uri, v4l2, images, mcap, appsrc)"
        ))))
        }
    };
    Ok(spec)
}

/// A numpy-like uint8 frame (`HxW` or `HxWxC`, C-contiguous rows) borrowed through the buffer
/// protocol: what `push` and the video writer take.
struct PackedRows {
    buf: PyUntypedBuffer,
    height: usize,
    width: usize,
    channels: usize,
    row_bytes: usize,
    len: usize,
}

impl PackedRows {
    fn get(frame: &Bound<'_, PyAny>) -> PyResult<PackedRows> {
        let bad = |m: String| errors::bus(teebus::Error::Frame(m));
        let buf = PyUntypedBuffer::get(frame).map_err(|_| {
            bad(format!(
                "expected a numpy uint8 array, got {}",
                frame
                    .get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_default()
            ))
        })?;
        let fmt = buf.format().to_string_lossy().to_string();
        if buf.item_size() != 1 || !matches!(fmt.as_str(), "B" | "=B" | "<B" | ">B" | "|B") {
            return Err(bad(format!(
                "expected dtype uint8, got buffer format '{fmt}' with item size {}",
                buf.item_size()
            )));
        }
        let shape = buf.shape().to_vec();
        let strides = buf.strides().to_vec();
        let (h, w, c) = match shape.as_slice() {
            [h, w, c] => (*h, *w, *c),
            [h, w] => (*h, *w, 1),
            _ => return Err(bad(format!("expected an HxWxC array, got shape {shape:?}"))),
        };
        let row_ok = match strides.as_slice() {
            [_, sw, sc] => *sc == 1 && *sw == c as isize,
            [_, sw] => *sw == 1,
            _ => false,
        };
        if !row_ok || strides[0] < (w * c) as isize || h == 0 {
            return Err(bad(format!(
                "expected C-contiguous rows (use numpy.ascontiguousarray), got strides {strides:?}"
            )));
        }
        let row_bytes = strides[0] as usize;
        let len = row_bytes * (h - 1) + w * c;
        Ok(PackedRows {
            buf,
            height: h,
            width: w,
            channels: c,
            row_bytes,
            len,
        })
    }

    fn data(&self) -> &[u8] {
        // SAFETY: the buffer stays acquired (and its exporter alive) while `self` lives; `len`
        // bytes exist, as the shape and strides checked in `get` guarantee.
        unsafe { std::slice::from_raw_parts(self.buf.buf_ptr() as *const u8, self.len) }
    }
}

/// An MP4 written from frames with their capture times (`teebus::VideoWriter`).
#[pyclass(module = "openral._native")]
pub struct NativeVideoWriter {
    inner: Mutex<teebus::VideoWriter>,
}

#[pymethods]
impl NativeVideoWriter {
    #[new]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        width: u32,
        height: u32,
        format: &str,
        fragment_ms: u32,
    ) -> PyResult<Self> {
        crate::errors::guard(|| {
            let format = teebus::PixelFormat::parse(format).map_err(errors::bus)?;
            let w = py
                .detach(|| teebus::VideoWriter::create(&path, width, height, format, fragment_ms))
                .map_err(errors::bus)?;
            Ok(NativeVideoWriter {
                inner: Mutex::new(w),
            })
        })
    }

    /// Writes an HxWxC uint8 frame; False when its capture time is not after the last one's.
    fn write(&self, py: Python<'_>, frame: &Bound<'_, PyAny>, capture_ns: u64) -> PyResult<bool> {
        crate::errors::guard(|| {
            let rows = PackedRows::get(frame)?;
            let data = rows.data();
            let dims = (rows.height, rows.width, rows.channels);
            let row_bytes = rows.row_bytes;
            let r = py.detach(|| {
                self.inner
                    .lock()
                    .map_err(|_| teebus::Error::State("the video writer is poisoned".into()))?
                    .write(data, dims, row_bytes, capture_ns)
            });
            drop(rows);
            r.map_err(errors::bus)
        })
    }

    /// Ends the file (waits for the muxer, at most 10 s). Idempotent.
    fn finish(&self, py: Python<'_>) -> PyResult<()> {
        crate::errors::guard(|| {
            py.detach(|| {
                self.inner
                    .lock()
                    .map_err(|_| teebus::Error::State("the video writer is poisoned".into()))?
                    .finish()
            })
            .map_err(errors::bus)
        })
    }

    #[getter]
    fn frames(&self) -> u64 {
        self.inner.lock().map(|w| w.frames()).unwrap_or(0)
    }

    /// Frames dropped before the encoder because it fell a second behind.
    #[getter]
    fn dropped(&self) -> u64 {
        self.inner.lock().map(|w| w.dropped()).unwrap_or(0)
    }
}

/// A video frame; exposes its pixels through the buffer protocol (read-only, no copy).
#[pyclass(module = "openral._native", frozen)]
pub struct Frame {
    inner: Arc<teebus::Frame>,
    shape: [ffi::Py_ssize_t; 3],
    strides: [ffi::Py_ssize_t; 3],
    ndim: c_int,
}

impl Frame {
    fn new(inner: teebus::Frame) -> Frame {
        Frame::from_shared(Arc::new(inner))
    }

    /// Wraps a frame another owner (e.g. a detector runner's result) shares.
    pub fn from_shared(inner: Arc<teebus::Frame>) -> Frame {
        let (shape, strides, ndim) = match inner.format.channels() {
            Some(c) => (
                [inner.height as isize, inner.width as isize, c as isize],
                [inner.stride as isize, c as isize, 1],
                3,
            ),
            None => ([inner.data().len() as isize, 0, 0], [1, 0, 0], 1),
        };
        Frame {
            inner,
            shape,
            strides,
            ndim,
        }
    }
}

#[pymethods]
impl Frame {
    /// Per-source sequence number.
    #[getter]
    fn seq(&self) -> u64 {
        self.inner.seq
    }
    /// Presentation timestamp (ns), or None.
    #[getter]
    fn pts_ns(&self) -> Option<u64> {
        self.inner.pts_ns
    }
    /// Capture time, ns since the Unix epoch.
    #[getter]
    fn capture_ns(&self) -> u64 {
        self.inner.capture_ns
    }
    #[getter]
    fn width(&self) -> u32 {
        self.inner.width
    }
    #[getter]
    fn height(&self) -> u32 {
        self.inner.height
    }
    /// Pixel format name ("RGB", ...).
    #[getter]
    fn format(&self) -> &'static str {
        self.inner.format.as_str()
    }
    #[getter]
    fn sensor_id(&self) -> &str {
        &self.inner.sensor_id
    }
    /// Bytes per row of the pixel data.
    #[getter]
    fn stride(&self) -> usize {
        self.inner.stride
    }
    /// Width of the source frame this one was scaled from.
    #[getter]
    fn source_width(&self) -> u32 {
        self.inner.source_width
    }
    /// Height of the source frame this one was scaled from.
    #[getter]
    fn source_height(&self) -> u32 {
        self.inner.source_height
    }
    /// The pixels as a read-only numpy array (HxWxC uint8 for packed formats), without a copy.
    #[getter]
    fn array<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyAny>> {
        crate::errors::guard(|| slf.py().import("numpy")?.getattr("asarray")?.call1((slf,)))
    }

    fn __repr__(&self) -> String {
        format!(
            "Frame(seq={}, {}x{} {}, sensor_id={:?})",
            self.inner.seq,
            self.inner.width,
            self.inner.height,
            self.inner.format,
            &*self.inner.sensor_id
        )
    }

    unsafe fn __getbuffer__(
        slf: Bound<'_, Self>,
        view: *mut ffi::Py_buffer,
        flags: c_int,
    ) -> PyResult<()> {
        if view.is_null() {
            return Err(pyo3::exceptions::PyBufferError::new_err("view is null"));
        }
        if (flags & ffi::PyBUF_WRITABLE) == ffi::PyBUF_WRITABLE {
            return Err(pyo3::exceptions::PyBufferError::new_err(
                "frames are read-only",
            ));
        }
        let this = slf.get();
        let data = this.inner.data();
        let contiguous = this.ndim == 1 || this.strides[0] == this.shape[1] * this.shape[2];
        if (flags & ffi::PyBUF_STRIDES) != ffi::PyBUF_STRIDES && !contiguous {
            return Err(pyo3::exceptions::PyBufferError::new_err(
                "frame rows are padded: request a strided buffer (numpy.asarray does)",
            ));
        }
        // SAFETY: `view` is a valid Py_buffer the interpreter asked us to fill; the pointers we
        // store (data, shape, strides) live inside this frozen object, which the view keeps alive
        // through `obj`.
        unsafe {
            (*view).obj = slf.clone().into_any().into_ptr();
            (*view).buf = data.as_ptr() as *mut c_void;
            (*view).len = data.len() as ffi::Py_ssize_t;
            (*view).readonly = 1;
            (*view).itemsize = 1;
            (*view).format = if (flags & ffi::PyBUF_FORMAT) == ffi::PyBUF_FORMAT {
                c"B".as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).ndim = this.ndim;
            (*view).shape = if (flags & ffi::PyBUF_ND) == ffi::PyBUF_ND {
                this.shape.as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).strides = if (flags & ffi::PyBUF_STRIDES) == ffi::PyBUF_STRIDES {
                this.strides.as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).suboffsets = std::ptr::null_mut();
            (*view).internal = std::ptr::null_mut();
        }
        Ok(())
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {}
}

/// Counters of a permanent leg.
#[pyclass(module = "openral._native", frozen, get_all)]
pub struct LegStats {
    received: u64,
    gaps: u64,
    last_seq: Option<u64>,
    max_interarrival_ms: f64,
    p50_interarrival_ms: f64,
    p99_interarrival_ms: f64,
    fps: f64,
}

impl From<teebus::LegStats> for LegStats {
    fn from(s: teebus::LegStats) -> Self {
        LegStats {
            received: s.received,
            gaps: s.gaps,
            last_seq: s.last_seq,
            max_interarrival_ms: s.max_interarrival_ms,
            p50_interarrival_ms: s.p50_interarrival_ms,
            p99_interarrival_ms: s.p99_interarrival_ms,
            fps: s.fps,
        }
    }
}

#[pymethods]
impl LegStats {
    fn __repr__(&self) -> String {
        format!(
            "LegStats(received={}, gaps={}, max_interarrival_ms={:.3}, p99_interarrival_ms={:.3}, fps={:.2})",
            self.received, self.gaps, self.max_interarrival_ms, self.p99_interarrival_ms, self.fps
        )
    }
}

/// Counters of a branch.
#[pyclass(module = "openral._native", frozen, get_all)]
pub struct BranchStats {
    received: u64,
    dropped: u64,
    rate_limited: u64,
    delivered: u64,
    last_lag_us: u64,
}

#[pymethods]
impl BranchStats {
    fn __repr__(&self) -> String {
        format!(
            "BranchStats(received={}, dropped={}, rate_limited={}, delivered={}, last_lag_us={})",
            self.received, self.dropped, self.rate_limited, self.delivered, self.last_lag_us
        )
    }
}

/// A tee branch handle.
#[pyclass(module = "openral._native", frozen)]
pub struct NativeBranch {
    pub(crate) inner: teebus::Branch,
    /// The bus's GPU: CUDA frames hold it, so the primary context outlives their memory.
    pub(crate) gpu: Option<nvmm::Gpu>,
}

#[pymethods]
impl NativeBranch {
    #[getter]
    fn name(&self) -> &str {
        self.inner.name()
    }
    #[getter]
    fn attached(&self) -> bool {
        self.inner.is_attached()
    }
    #[getter]
    fn eos(&self) -> bool {
        self.inner.is_eos()
    }
    fn last_error(&self) -> Option<String> {
        self.inner.last_error()
    }
    /// The next frame, or None after `timeout` seconds. Releases the GIL while waiting.
    fn pull(&self, py: Python<'_>, timeout: f64) -> PyResult<Option<Frame>> {
        crate::errors::guard(|| {
            let b = &self.inner;
            let f = interruptible(py, self::timeout(timeout)?, |t| b.pull(t))?;
            Ok(f.map(Frame::new))
        })
    }
    /// The next CUDA frame of a `memory="cuda"` branch, or None after `timeout` seconds.
    fn pull_cuda(&self, py: Python<'_>, timeout: f64) -> PyResult<Option<crate::gpu::CudaFrame>> {
        crate::errors::guard(|| {
            let b = &self.inner;
            let f = interruptible(py, self::timeout(timeout)?, |t| b.pull_cuda(t))?;
            Ok(f.map(|f| crate::gpu::CudaFrame {
                inner: Arc::new(f),
                _gpu: self.gpu.clone(),
            }))
        })
    }
    /// `"system"` or `"cuda"`.
    #[getter]
    fn memory(&self) -> &'static str {
        self.inner.spec().memory.as_str()
    }
    fn stats(&self) -> BranchStats {
        let s = self.inner.stats();
        BranchStats {
            received: s.received,
            dropped: s.dropped,
            rate_limited: s.rate_limited,
            delivered: s.delivered,
            last_lag_us: s.last_lag_us,
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum LegName {
    Policy,
    Observability,
}

/// One of a bus's two permanent legs (`teebus::Leg`); it keeps its bus alive.
#[pyclass(module = "openral._native", frozen)]
pub struct NativeLeg {
    bus: Py<NativeBus>,
    which: LegName,
}

impl NativeLeg {
    fn leg(&self) -> &teebus::Leg {
        let bus = &self.bus.get().inner;
        match self.which {
            LegName::Policy => bus.policy(),
            LegName::Observability => bus.observability(),
        }
    }
}

#[pymethods]
impl NativeLeg {
    /// `"policy"` or `"observability"`.
    #[getter]
    fn name(&self) -> &'static str {
        match self.which {
            LegName::Policy => "policy",
            LegName::Observability => "observability",
        }
    }

    /// The newest frame not yet returned, waiting up to `timeout` s (GIL released).
    fn latest(&self, py: Python<'_>, timeout: f64) -> PyResult<Option<Frame>> {
        crate::errors::guard(|| {
            let leg = self.leg();
            let f = interruptible(py, self::timeout(timeout)?, |t| leg.latest(t))?;
            Ok(f.map(Frame::new))
        })
    }

    /// What reached the leg's sink pad, counted in Rust.
    fn stats(&self) -> LegStats {
        self.leg().stats().into()
    }

    /// Starts a new measurement window.
    fn reset_stats(&self) {
        self.leg().reset_stats()
    }
}

/// One camera pipeline.
#[pyclass(module = "openral._native", frozen)]
pub struct NativeBus {
    inner: CameraPipeline,
    /// The GPU whose primary context the bus shares with GStreamer (kept retained while the
    /// bus lives).
    gpu: Option<nvmm::Gpu>,
}

impl Drop for NativeBus {
    /// A bus dropped without `stop()` is stopped here, with the GIL released while it waits for
    /// GStreamer's threads (which may need it to finish a Python-side pull).
    fn drop(&mut self) {
        let inner = &self.inner;
        Python::attach(|py| {
            let _ = py.detach(|| inner.stop());
        });
    }
}

#[pymethods]
impl NativeBus {
    #[new]
    #[pyo3(signature = (source, sensor_id, policy_format, observability_fps, reconnect, start_timeout_s, memory="system", device_format="RGBA", cuda_device=None))]
    #[allow(clippy::too_many_arguments)] // mirrors the Python signature
    fn new(
        py: Python<'_>,
        source: &Bound<'_, PyDict>,
        sensor_id: String,
        policy_format: &str,
        observability_fps: Option<f64>,
        reconnect: Option<bool>,
        start_timeout_s: f64,
        memory: &str,
        device_format: &str,
        cuda_device: Option<usize>,
    ) -> PyResult<Self> {
        crate::errors::guard(|| {
            let spec = source_from_dict(source)?;
            let memory = teebus::Memory::parse(memory).map_err(errors::bus)?;
            let cuda_device = match (memory, cuda_device) {
                (teebus::Memory::Cuda, None) => Some(0),
                (_, d) => d,
            };
            let gpu = match cuda_device {
                Some(d) => Some(py.detach(|| nvmm::Gpu::open(d)).map_err(errors::gpu)?),
                None => None,
            };
            let opts = PipelineOptions {
                sensor_id,
                policy_format: format(policy_format)?,
                observability_fps,
                reconnect,
                start_timeout: teebus::wait_time("start_timeout_s", start_timeout_s)
                    .map_err(errors::bus)?,
                memory,
                device_format: format(device_format)?,
                cuda: gpu.as_ref().map(|g| teebus::CudaShare {
                    context: g.cu_context(),
                    device: g.ordinal() as i32,
                }),
                ..PipelineOptions::default()
            };
            let inner = py
                .detach(move || CameraPipeline::new(spec, opts))
                .map_err(errors::bus)?;
            Ok(NativeBus { inner, gpu })
        })
    }

    /// `"system"` or `"cuda"`: what the tee carries.
    #[getter]
    fn memory(&self) -> &'static str {
        self.inner.memory().as_str()
    }

    /// The CUDA device the bus shares its context with, if any.
    #[getter]
    fn cuda_device(&self) -> Option<usize> {
        self.gpu.as_ref().map(|g| g.ordinal())
    }

    /// Starts and waits for the first frame; Ctrl-C interrupts the wait (KeyboardInterrupt).
    fn start(&self, py: Python<'_>) -> PyResult<()> {
        crate::errors::guard(|| {
            let signal: std::sync::Mutex<Option<PyErr>> = std::sync::Mutex::new(None);
            let interrupted = || {
                // Python runs signal handlers only with the GIL, on the main thread: take it
                // for a moment every few milliseconds of the wait.
                Python::attach(|py| match py.check_signals() {
                    Ok(()) => false,
                    Err(e) => {
                        *teebus::sync::lock(&signal) = Some(e);
                        true
                    }
                })
            };
            let started = py.detach(|| self.inner.start_until(interrupted));
            if let Some(e) = signal.into_inner().unwrap_or_else(|p| p.into_inner()) {
                return Err(e);
            }
            started.map_err(errors::bus)
        })
    }
    fn stop(&self, py: Python<'_>) -> PyResult<()> {
        crate::errors::guard(|| py.detach(|| self.inner.stop()).map_err(errors::bus))
    }
    fn pause(&self, py: Python<'_>) -> PyResult<()> {
        crate::errors::guard(|| py.detach(|| self.inner.pause()).map_err(errors::bus))
    }
    #[getter]
    fn state(&self) -> &'static str {
        self.inner.state().as_str()
    }
    #[getter]
    fn sensor_id(&self) -> String {
        self.inner.sensor_id().to_string()
    }
    #[getter]
    fn source_frames(&self) -> u64 {
        self.inner.source_frames()
    }
    #[getter]
    fn is_live(&self) -> bool {
        self.inner.source().is_live()
    }
    #[getter]
    fn replay_topic(&self) -> Option<String> {
        self.inner.replay_topic()
    }
    #[getter]
    fn replay_paused(&self) -> bool {
        self.inner.replay_paused()
    }
    fn set_replay_paused(&self, paused: bool) -> PyResult<()> {
        self.inner.set_replay_paused(paused).map_err(errors::bus)
    }
    /// Mean CPU µs the source's streaming thread spends per frame (produce + tee fan-out).
    fn source_cpu_per_frame_us(&self) -> f64 {
        self.inner.source_cpu_per_frame_us()
    }
    fn reset_source_cpu(&self) {
        self.inner.reset_source_cpu()
    }
    fn describe_source(&self) -> String {
        self.inner.source().describe()
    }
    fn last_error(&self) -> Option<String> {
        self.inner.last_error()
    }

    #[pyo3(signature = (name, format, width, height, max_fps, queue_depth, resize, memory="system", jpeg_quality=None))]
    #[allow(clippy::too_many_arguments)]
    fn attach(
        &self,
        py: Python<'_>,
        name: String,
        format: &str,
        width: Option<AnyInt>,
        height: Option<AnyInt>,
        max_fps: Option<f64>,
        queue_depth: AnyInt,
        resize: &str,
        memory: &str,
        jpeg_quality: Option<AnyInt>,
    ) -> PyResult<NativeBranch> {
        crate::errors::guard(|| {
            let width = dim("width", width)?;
            let height = dim("height", height)?;
            let queue_depth = dim("queue_depth", Some(queue_depth))?.unwrap_or(0);
            let resize = Resize::parse(resize).map_err(errors::bus)?;
            let mut spec = BranchSpec::new(name, self::format(format)?);
            spec.width = width;
            spec.height = height;
            spec.max_fps = max_fps;
            spec.queue_depth = queue_depth;
            spec.resize = resize;
            spec.memory = teebus::Memory::parse(memory).map_err(errors::bus)?;
            if let Some(q) = dim("jpeg_quality", jpeg_quality)? {
                spec.jpeg_quality = u8::try_from(q).map_err(|_| {
                    errors::bus(teebus::Error::Spec(format!(
                        "branch '{}': jpeg_quality {q} is invalid (1..=100)",
                        spec.name
                    )))
                })?;
            }
            let b = py.detach(|| self.inner.attach(spec)).map_err(errors::bus)?;
            Ok(NativeBranch {
                inner: b,
                gpu: self.gpu.clone(),
            })
        })
    }

    fn detach(&self, py: Python<'_>, branch: &NativeBranch) -> PyResult<()> {
        crate::errors::guard(|| {
            py.detach(|| self.inner.detach(&branch.inner))
                .map_err(errors::bus)
        })
    }

    fn branches(&self) -> Vec<NativeBranch> {
        self.inner
            .branches()
            .into_iter()
            .map(|inner| NativeBranch {
                inner,
                gpu: self.gpu.clone(),
            })
            .collect()
    }

    /// The policy leg (every frame, latest-frame delivery).
    #[getter]
    fn policy(slf: &Bound<'_, Self>) -> NativeLeg {
        NativeLeg {
            bus: slf.clone().unbind(),
            which: LegName::Policy,
        }
    }

    /// The observability leg (rate-limited, latest-frame delivery).
    #[getter]
    fn observability(slf: &Bound<'_, Self>) -> NativeLeg {
        NativeLeg {
            bus: slf.clone().unbind(),
            which: LegName::Observability,
        }
    }

    /// Pushes an HxWxC uint8 array (any object with the buffer protocol) into an appsrc source.
    #[pyo3(signature = (frame, capture_ns=None))]
    fn push(
        &self,
        py: Python<'_>,
        frame: &Bound<'_, PyAny>,
        capture_ns: Option<i128>,
    ) -> PyResult<()> {
        crate::errors::guard(|| {
            let bad = |m: String| errors::bus(teebus::Error::Frame(m));
            let capture_ns = capture_ns
                .map(|t| {
                    u64::try_from(t).map_err(|_| {
                        bad(format!("capture_ns {t} is out of range (0..{})", u64::MAX))
                    })
                })
                .transpose()?;
            let rows = PackedRows::get(frame)?;
            let (h, w, c, row_bytes) = (rows.height, rows.width, rows.channels, rows.row_bytes);
            let data = rows.data();
            let r = py.detach(|| self.inner.push(data, h, w, c, row_bytes, capture_ns));
            drop(rows);
            r.map_err(errors::bus)
        })
    }

    fn end_of_stream(&self) -> PyResult<()> {
        crate::errors::guard(|| self.inner.end_of_stream().map_err(errors::bus))
    }

    /// The next bus event as a dict, or None after `timeout` seconds.
    fn next_event<'py>(
        &self,
        py: Python<'py>,
        timeout: f64,
    ) -> PyResult<Option<Bound<'py, PyDict>>> {
        crate::errors::guard(|| {
            let inner = &self.inner;
            let Some(e) = interruptible(py, self::timeout(timeout)?, |t| Ok(inner.next_event(t)))?
            else {
                return Ok(None);
            };
            let d = PyDict::new(py);
            d.set_item("kind", e.kind.as_str())?;
            d.set_item("message", e.message)?;
            d.set_item("origin", e.origin)?;
            d.set_item("branch", e.branch)?;
            d.set_item("at_ns", e.at_ns)?;
            Ok(Some(d))
        })
    }

    /// Waits until detached branches are torn down; False if still pending after `timeout` s.
    fn settle(&self, py: Python<'_>, timeout: f64) -> PyResult<bool> {
        crate::errors::guard(|| {
            let inner = &self.inner;
            let settled = interruptible(py, self::timeout(timeout)?, |t| {
                Ok(inner.settle(t).then_some(()))
            })?;
            Ok(settled.is_some())
        })
    }

    /// Names of the pipeline's top-level elements (for leak checks).
    fn element_names<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyList>> {
        crate::errors::guard(|| {
            use gst::prelude::*;
            let names: Vec<String> = self
                .inner
                .gst_pipeline()
                .children()
                .iter()
                .map(|e| e.name().to_string())
                .collect();
            PyList::new(py, names)
        })
    }

    /// Number of src pads on the camera tee (the two legs plus one per branch).
    fn tee_src_pads(&self) -> usize {
        use gst::prelude::*;
        self.inner.tee().src_pads().len()
    }
}

/// Bus pixel formats that `sensor_msgs/Image` carries as they are: format → (ROS encoding,
/// bytes per pixel).
#[pyfunction]
pub fn ros_image_encodings() -> Vec<(&'static str, &'static str, usize)> {
    teebus::PixelFormat::ALL
        .into_iter()
        .filter_map(|f| Some((f.as_str(), f.ros_encoding()?, f.channels()?)))
        .collect()
}

/// The GStreamer version loaded.
#[pyfunction]
pub fn gstreamer_version() -> PyResult<String> {
    crate::errors::guard(|| {
        teebus::init().map_err(errors::bus)?;
        Ok(teebus::gstreamer_version())
    })
}

/// Whether a GStreamer element factory is installed.
#[pyfunction]
pub fn has_element(name: &str) -> bool {
    teebus::has_element(name)
}
