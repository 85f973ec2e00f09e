//! `openral._native` observations: `teebus::Observer` and `teebus::Observation`, converted.
//! Frames come out as they are kept (a `Frame` over the branch's buffer, or a `CudaFrame` on a
//! CUDA branch): nothing is copied.

use crate::bus::NativeBranch;
use crate::convert::timeout;
use crate::errors;
use crate::frame::Frame;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How long one wait lasts before Python may run its signal handlers (Ctrl-C).
const SIGNAL_SLICE: Duration = Duration::from_millis(100);

/// The rings of a robot's cameras (`teebus::Observer`).
#[pyclass(module = "openral._native", frozen)]
pub struct NativeObserver {
    inner: teebus::Observer,
    /// Each camera's GPU, for its CUDA frames (they keep the primary context alive).
    gpus: Mutex<HashMap<String, Option<nvmm::Gpu>>>,
}

/// One frame per camera matched by capture time, each with its age, the set with its skew,
/// and every camera left out with why.
#[pyclass(module = "openral._native", frozen, get_all)]
pub struct Observation {
    /// The cameras asked for, in order.
    cameras: Vec<String>,
    /// Camera → `Frame` (or `CudaFrame` on a CUDA branch), for the cameras in the set.
    frames: Py<PyDict>,
    /// Camera → age of its frame in ms when the set was taken.
    ages_ms: Py<PyDict>,
    /// Camera → why it is left out, in words.
    missing: Py<PyDict>,
    /// Camera → why it is left out, as a name: `not_running`, `no_frame`, `stale`,
    /// `unmatched`, `ended`.
    missing_kinds: Py<PyDict>,
    /// Newest minus oldest capture time of the frames in the set, ms.
    skew_ms: f64,
    /// The capture time the set was matched around (ns since the Unix epoch), if any.
    reference_ns: Option<u64>,
    /// When the set was taken, ns since the Unix epoch.
    taken_ns: u64,
}

#[pymethods]
impl Observation {
    /// Whether every camera asked for is in the set.
    #[getter]
    fn complete(&self, py: Python<'_>) -> bool {
        self.missing.bind(py).is_empty()
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        format!(
            "Observation(cameras={:?}, skew_ms={:.2}, missing={})",
            self.cameras,
            self.skew_ms,
            self.missing.bind(py)
        )
    }
}

#[pymethods]
impl NativeObserver {
    #[new]
    #[pyo3(signature = (cameras, depth=teebus::DEFAULT_RING_DEPTH))]
    fn new(cameras: Vec<String>, depth: usize) -> PyResult<Self> {
        let inner = teebus::Observer::new(&cameras, depth).map_err(errors::bus)?;
        Ok(NativeObserver {
            inner,
            gpus: Mutex::new(HashMap::new()),
        })
    }

    /// The cameras, in order.
    #[getter]
    fn cameras(&self) -> Vec<String> {
        self.inner.cameras()
    }

    /// Makes `branch` camera `name`'s observation branch: its frames fill the camera's ring
    /// (nothing is left to pull from the branch itself).
    fn tap(&self, name: &str, branch: &NativeBranch) -> PyResult<()> {
        crate::errors::guard(|| {
            self.inner.tap(name, &branch.inner).map_err(errors::bus)?;
            teebus::sync::lock(&self.gpus).insert(name.to_owned(), branch.gpu.clone());
            Ok(())
        })
    }

    /// Lets go of camera `name`'s ring (its bus is going away).
    fn untap(&self, name: &str) {
        self.inner.untap(name);
    }

    /// One frame per camera of `cameras` (every camera when empty) within `max_skew_s` of each
    /// other, none older than `max_age_s`; with `wait`, waits up to `timeout_s` for every camera
    /// (GIL released, Ctrl-C interrupts). Never waits longer.
    #[pyo3(signature = (cameras, max_skew_s, max_age_s, timeout_s, wait))]
    fn observe(
        &self,
        py: Python<'_>,
        cameras: Vec<String>,
        max_skew_s: f64,
        max_age_s: f64,
        timeout_s: f64,
        wait: bool,
    ) -> PyResult<Observation> {
        crate::errors::guard(|| {
            let max_skew = teebus::wait_time("max_skew", max_skew_s).map_err(errors::bus)?;
            let max_age = teebus::wait_time("max_age", max_age_s).map_err(errors::bus)?;
            let total = timeout(timeout_s)?;
            let deadline = Instant::now() + total;
            let obs = loop {
                let left = deadline.saturating_duration_since(Instant::now());
                let opts = teebus::ObserveOptions {
                    max_skew,
                    max_age,
                    timeout: left.min(SIGNAL_SLICE),
                    wait,
                };
                let obs = py
                    .detach(|| self.inner.observe(&cameras, &opts))
                    .map_err(errors::bus)?;
                if obs.is_complete() || !wait || left <= SIGNAL_SLICE {
                    break obs;
                }
                py.check_signals()?;
            };
            // Host frames converted with the GIL released (a camera whose branch converts on
            // demand converts here, when a policy reads it).
            let host = py.detach(|| self.host_frames(&obs));
            self.convert(py, obs, host)
        })
    }
}

/// A camera's host frame as handed out: `None` for a device frame or a missing camera,
/// `Some(Ok(None))` where its converter dropped the frame.
type HostFrame = Option<teebus::Result<Option<teebus::Frame>>>;

impl NativeObserver {
    /// Each camera's host frame of `obs` (in its order), as its branch delivers it.
    fn host_frames(&self, obs: &teebus::Observation) -> Vec<HostFrame> {
        let frames = obs.cameras.iter().zip(&obs.frames);
        frames
            .map(|(name, f)| {
                let recent = f.as_ref().ok()?;
                if recent
                    .sample
                    .caps()
                    .is_some_and(teebus::cuda::caps_are_cuda)
                {
                    return None;
                }
                Some(match self.inner.ring(name) {
                    Some(r) => r.branch().frame(recent.sample.clone()),
                    None => teebus::Frame::from_sample(&recent.sample, Arc::from(name.as_str()))
                        .map(Some),
                })
            })
            .collect()
    }

    fn convert(
        &self,
        py: Python<'_>,
        obs: teebus::Observation,
        host: Vec<HostFrame>,
    ) -> PyResult<Observation> {
        let frames = PyDict::new(py);
        let ages = PyDict::new(py);
        let missing = PyDict::new(py);
        let kinds = PyDict::new(py);
        let gpus = teebus::sync::lock(&self.gpus).clone();
        for ((name, f), host) in obs.cameras.iter().zip(obs.frames).zip(host) {
            match f {
                Ok(recent) => {
                    let sensor = self
                        .inner
                        .ring(name)
                        .map(|r| r.branch().sensor_id())
                        .unwrap_or_else(|| Arc::from(name.as_str()));
                    let age = obs.taken_ns.saturating_sub(recent.capture_ns) as f64 / 1e6;
                    let gpu = gpus.get(name).cloned().flatten();
                    let frame: Py<PyAny> = match host {
                        Some(converted) => match converted.map_err(errors::bus)? {
                            Some(f) => Py::new(py, Frame::new(f))?.into_any(),
                            None => {
                                missing.set_item(name, "no frame: its converter dropped it")?;
                                kinds.set_item(name, "no_frame")?;
                                continue;
                            }
                        },
                        None => {
                            let f = teebus::CudaFrame::from_sample(&recent.sample, sensor)
                                .map_err(errors::bus)?;
                            Py::new(py, crate::gpu::CudaFrame::new(f, gpu))?.into_any()
                        }
                    };
                    frames.set_item(name, frame)?;
                    ages.set_item(name, age)?;
                }
                Err(a) => {
                    missing.set_item(name, a.describe())?;
                    kinds.set_item(name, a.kind())?;
                }
            }
        }
        Ok(Observation {
            cameras: obs.cameras,
            frames: frames.unbind(),
            ages_ms: ages.unbind(),
            missing: missing.unbind(),
            missing_kinds: kinds.unbind(),
            skew_ms: obs.skew_ns as f64 / 1e6,
            reference_ns: obs.reference_ns,
            taken_ns: obs.taken_ns,
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeObserver>()?;
    m.add_class::<Observation>()?;
    m.add("DEFAULT_RING_DEPTH", teebus::DEFAULT_RING_DEPTH)?;
    Ok(())
}
