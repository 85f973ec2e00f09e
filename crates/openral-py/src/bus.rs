//! `openral._native` camera-bus classes: conversion between Python values and `teebus` types.

use crate::errors;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use teebus::CameraPipeline;

use crate::convert::{dim, interruptible, timeout, wait, AnyInt};
use crate::frame::{Frame, PackedRows};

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

/// What feeds a bus's tee as it runs (`teebus::Feed`).
#[pyclass(module = "openral._native", frozen, get_all)]
pub struct Feed {
    decoders: Vec<String>,
    caps: Option<String>,
    working: Vec<String>,
    decoders_share_context: Option<bool>,
}

impl From<teebus::Feed> for Feed {
    fn from(f: teebus::Feed) -> Self {
        Feed {
            decoders: f.decoders,
            caps: f.caps,
            working: f.working,
            decoders_share_context: f.decoders_share_context,
        }
    }
}

#[pymethods]
impl Feed {
    fn __repr__(&self) -> String {
        let caps = self
            .caps
            .as_ref()
            .map_or("None".into(), |c| format!("{c:?}"));
        let shared = match self.decoders_share_context {
            None => "None",
            Some(true) => "True",
            Some(false) => "False",
        };
        format!(
            "Feed(decoders={:?}, caps={caps}, working={:?}, decoders_share_context={shared})",
            self.decoders, self.working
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
    /// The spec it was attached with (names canonical, defaults filled).
    fn spec(&self) -> crate::spec::BranchSpec {
        crate::spec::BranchSpec::from_native(self.inner.spec())
    }
    /// Whether `other` is a handle of this same attachment.
    fn same(&self, other: &NativeBranch) -> bool {
        self.inner.same(&other.inner)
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
    /// The next frame, or None after `timeout` seconds. Releases the GIL while waiting;
    /// `wait` is how (`teebus::Wait`: "sleep", "spin" or "near").
    #[pyo3(signature = (timeout, wait = "sleep"))]
    fn pull(&self, py: Python<'_>, timeout: f64, wait: &str) -> PyResult<Option<Frame>> {
        crate::errors::guard(|| {
            let (b, how) = (&self.inner, self::wait(wait)?);
            let f = interruptible(py, self::timeout(timeout)?, |t| b.pull_waiting(t, how))?;
            Ok(f.map(Frame::new))
        })
    }
    /// The next CUDA frame of a `memory="cuda"` branch, or None after `timeout` seconds.
    #[pyo3(signature = (timeout, wait = "sleep"))]
    fn pull_cuda(
        &self,
        py: Python<'_>,
        timeout: f64,
        wait: &str,
    ) -> PyResult<Option<crate::gpu::CudaFrame>> {
        crate::errors::guard(|| {
            let (b, how) = (&self.inner, self::wait(wait)?);
            let f = interruptible(py, self::timeout(timeout)?, |t| b.pull_cuda_waiting(t, how))?;
            Ok(f.map(|f| crate::gpu::CudaFrame::new(f, self.gpu.clone())))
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

    /// The newest device frame of a CUDA policy leg (`policy_memory="cuda"`), waiting up to
    /// `timeout` s (GIL released).
    fn latest_cuda(&self, py: Python<'_>, timeout: f64) -> PyResult<Option<crate::gpu::CudaFrame>> {
        crate::errors::guard(|| {
            let leg = self.leg();
            let f = interruptible(py, self::timeout(timeout)?, |t| leg.latest_cuda(t))?;
            Ok(f.map(|f| crate::gpu::CudaFrame::new(f, self.bus.get().gpu.clone())))
        })
    }

    /// `"system"` or `"cuda"`: what the leg delivers.
    #[getter]
    fn memory(&self) -> &'static str {
        self.leg().memory().as_str()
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
    #[pyo3(signature = (source, options, cuda_device))]
    fn new(
        py: Python<'_>,
        source: &crate::spec::Source,
        options: &crate::spec::BusOptions,
        cuda_device: Option<usize>,
    ) -> PyResult<Self> {
        crate::errors::guard(|| {
            let spec = source.inner.clone();
            let mut opts = options.pipeline();
            let gpu = py
                .detach(|| nvmm::Gpu::for_bus(opts.memory, cuda_device))
                .map_err(errors::gpu)?;
            opts.cuda = gpu.as_ref().map(nvmm::Gpu::cuda_share);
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

    fn attach(&self, py: Python<'_>, spec: &crate::spec::BranchSpec) -> PyResult<NativeBranch> {
        crate::errors::guard(|| {
            let spec = spec.inner.clone();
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

    /// What feeds the tee now: decoders, caps, elements that work on every frame.
    fn feed(&self) -> Feed {
        self.inner.feed().into()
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

/// The installed decoders that output CUDA memory (NVDEC's), by name.
#[pyfunction]
pub fn cuda_decoders() -> Vec<String> {
    teebus::cuda_decoders()
}

/// The decoder a bus would try first for a stream of `caps` (an NV12 CUDA bus, `cuda_bus`,
/// prefers NVDEC's).
#[pyfunction]
pub fn decoder_for(caps: &str, cuda_bus: bool) -> Option<String> {
    teebus::decoder_for(caps, cuda_bus)
}

/// `teebus::RateSchedule`: events at most `per_second` a second, bursts of `burst`, judged by
/// the timestamps given (the HTTP doors' tool calls per client; Python holds one per client).
#[pyclass(module = "openral._native")]
pub struct NativeRateSchedule {
    inner: std::sync::Mutex<teebus::RateSchedule>,
}

#[pymethods]
impl NativeRateSchedule {
    #[new]
    fn new(per_second: f64, burst: AnyInt) -> PyResult<Self> {
        crate::errors::guard(|| {
            let burst = dim("burst", Some(burst))?.unwrap_or_default();
            let inner = teebus::RateSchedule::new(per_second, burst).map_err(errors::bus)?;
            Ok(NativeRateSchedule {
                inner: std::sync::Mutex::new(inner),
            })
        })
    }

    /// Whether an event at `t_ns` passes (counted when it does).
    fn admit(&self, t_ns: u64) -> PyResult<bool> {
        crate::errors::guard(|| Ok(teebus::sync::lock(&self.inner).admit(t_ns)))
    }

    /// Nanoseconds after `t_ns` until an event would pass (0: now).
    fn wait_ns(&self, t_ns: u64) -> PyResult<u64> {
        crate::errors::guard(|| Ok(teebus::sync::lock(&self.inner).wait_ns(t_ns)))
    }
}
