//! Conversions of Python values shared by every entry point: timeouts (one converter, finite and
//! capped), interruptible waits, pixel formats and integer sizes.

use crate::errors;
use pyo3::prelude::*;
use std::time::Duration;
use teebus::PixelFormat;

/// A caller's timeout (SpecError naming it when negative or NaN).
pub(crate) fn timeout(seconds: f64) -> PyResult<Duration> {
    teebus::wait_time("timeout", seconds).map_err(errors::bus)
}

/// How a pull's thread waits, by name (`teebus::Wait::NAMES`; SpecError naming them for
/// another).
pub(crate) fn wait(name: &str) -> PyResult<teebus::Wait> {
    teebus::Wait::from_name(name).ok_or_else(|| {
        errors::bus(teebus::Error::Spec(format!(
            "wait '{name}' is not one of: {}",
            teebus::Wait::NAMES.join(", ")
        )))
    })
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

pub(crate) fn format(name: &str) -> PyResult<PixelFormat> {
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
pub(crate) fn dim(what: &str, v: Option<AnyInt>) -> PyResult<Option<u32>> {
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

/// The `q`-th quantile (0..=1) of `values` by openral's one rule (`teebus::percentile`, openral-base's:
/// the sample at the rounded rank `q × (n − 1)`); `None` for no values. NaNs sort last.
#[pyfunction]
pub fn percentile(mut values: Vec<f64>, q: f64) -> Option<f64> {
    values.sort_by(f64::total_cmp);
    teebus::percentile(&values, q)
}

/// How many niceness steps openral's background threads (tee branches, ONNX Runtime's pool,
/// the loops that read a branch) run below the camera's threads; with `steps`, sets it for
/// threads made from now on (0: off). See `openral_base::priority`.
#[pyfunction]
#[pyo3(signature = (steps=None))]
pub fn background_nice(steps: Option<i32>) -> PyResult<i32> {
    if let Some(n) = steps {
        teebus::priority::set_background_nice(n).map_err(crate::errors::bus)?;
    }
    Ok(teebus::priority::background_nice())
}

/// Whether openral's background threads also take Linux's `SCHED_IDLE` policy; with `on`, sets
/// it for threads made from now on. See `openral_base::priority::background_idle`.
#[pyfunction]
#[pyo3(signature = (on=None))]
pub fn background_idle(on: Option<bool>) -> bool {
    if let Some(on) = on {
        teebus::priority::set_background_idle(on);
    }
    teebus::priority::background_idle()
}

/// Makes the calling thread a background thread (`openral_base::priority`); its niceness now,
/// or `None` where nothing changed.
#[pyfunction]
pub fn lower_thread_priority() -> Option<i32> {
    teebus::priority::lower_current_thread()
}
