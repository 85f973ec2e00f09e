//! Branches: what a consumer asks for ([`BranchSpec`]) and the handle it pulls frames from
//! ([`Branch`]). Attaching and detaching them is the [`crate::TeeManager`]'s.

use crate::defaults::DEFAULT_JPEG_QUALITY;
use crate::element::PadProbe;
use crate::format::Memory;
use crate::stats::{BranchCounters, BranchStats};
use crate::sync::lock;
use crate::{Error, Frame, PixelFormat, Resize, Result, Wait};
use gst::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// What a consumer wants from the camera.
#[derive(Clone, Debug, PartialEq)]
pub struct BranchSpec {
    /// Unique name of the branch on this bus.
    pub name: String,
    /// Pixel format delivered.
    pub format: PixelFormat,
    /// Delivered width; `None` keeps the source's.
    pub width: Option<u32>,
    /// Delivered height; `None` keeps the source's.
    pub height: Option<u32>,
    /// Deliver at most this many frames per second; `None` for every frame.
    pub max_fps: Option<f64>,
    /// Frames the branch holds before it drops the oldest (in its leaky queue; in its appsink
    /// too for a rate-limited branch, which keeps the newest admitted frames there; in its
    /// appsink only for a CUDA branch on a CUDA bus and, converting [`Convert::OnPull`], a
    /// system branch without a rate limit on a system bus, which have no queue).
    pub queue_depth: u32,
    /// How to fit the frame into `width` x `height`.
    pub resize: Resize,
    /// Where frames live.
    pub memory: Memory,
    /// JPEG quality (1..=100) of a [`PixelFormat::Jpeg`] branch.
    pub jpeg_quality: u8,
    /// When a system branch without a rate limit on a system bus converts its frames.
    pub convert: Convert,
}

/// When a system-memory branch without a rate limit, on a system-memory bus, converts its
/// frames (every other branch converts on arrival, behind its queue).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Convert {
    /// The frame a consumer takes, on the consumer's thread, when it pulls (see
    /// `teebus::ondemand`): the newest frame for a slow consumer, nothing spent on frames
    /// nobody reads. Its appsink holds up to `queue_depth` of the source's own buffers.
    #[default]
    OnPull,
    /// Every frame its queue lets through, on the branch's own (nicer) thread, as it arrives:
    /// past its queue it holds the converter's frames, not the source's (its queue holds up
    /// to `queue_depth` of the source's while its consumer lags). What an observation ring
    /// needs, which keeps several frames and empties its appsink as each comes.
    OnArrival,
}

impl Convert {
    /// `"on_pull"` or `"on_arrival"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Convert::OnPull => "on_pull",
            Convert::OnArrival => "on_arrival",
        }
    }

    /// Parses `on_pull` / `on_arrival` (case-insensitive); [`Error::Spec`] names both.
    pub fn parse(name: &str) -> Result<Convert> {
        match name.to_ascii_lowercase().as_str() {
            "on_pull" => Ok(Convert::OnPull),
            "on_arrival" => Ok(Convert::OnArrival),
            _ => Err(Error::Spec(format!(
                "convert '{name}' is invalid (on_pull or on_arrival)"
            ))),
        }
    }
}

impl BranchSpec {
    /// A system-memory branch of the given name and format at the source's size.
    pub fn new(name: impl Into<String>, format: PixelFormat) -> BranchSpec {
        BranchSpec {
            name: name.into(),
            format,
            width: None,
            height: None,
            max_fps: None,
            queue_depth: 2,
            resize: Resize::Stretch,
            memory: Memory::System,
            jpeg_quality: DEFAULT_JPEG_QUALITY,
            convert: Convert::OnPull,
        }
    }

    /// Checks the spec; every problem is a [`Error::Spec`] naming the field.
    pub fn validate(&self) -> Result<()> {
        if self.name.is_empty()
            || self.name.len() > 64
            || !self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '.')
        {
            return Err(Error::Spec(format!(
                "branch name '{}' is invalid (1-64 characters of A-Z a-z 0-9 _ - .)",
                self.name
            )));
        }
        match (self.width, self.height) {
            (None, None) => {}
            (Some(w), Some(h)) if w > 0 && h > 0 && w <= 16384 && h <= 16384 => {}
            (Some(w), Some(h)) => {
                return Err(Error::Spec(format!(
                    "branch '{}': size {w}x{h} is invalid (each side must be 1..=16384)",
                    self.name
                )))
            }
            _ => {
                return Err(Error::Spec(format!(
                    "branch '{}': give both width and height, or neither",
                    self.name
                )))
            }
        }
        if let Some(f) = self.max_fps {
            if !f.is_finite() || f <= 0.0 {
                return Err(Error::Spec(format!(
                    "branch '{}': max_fps {f} is invalid (must be > 0, or None for every frame)",
                    self.name
                )));
            }
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return Err(Error::Spec(format!(
                "branch '{}': jpeg_quality {} is invalid (1..=100)",
                self.name, self.jpeg_quality
            )));
        }
        if self.queue_depth == 0 || self.queue_depth > 1024 {
            return Err(Error::Spec(format!(
                "branch '{}': queue_depth {} is invalid (1..=1024)",
                self.name, self.queue_depth
            )));
        }
        if self.memory == Memory::Cuda && !crate::cuda::DEVICE_FORMATS.contains(&self.format) {
            return Err(Error::Spec(format!(
                "branch '{}': format {} cannot be carried in CUDA memory here (one of: {})",
                self.name,
                self.format,
                crate::cuda::device_format_names()
            )));
        }
        if self.resize == Resize::Letterbox && self.width.is_none() {
            return Err(Error::Spec(format!(
                "branch '{}': letterbox needs a width and height",
                self.name
            )));
        }
        Ok(())
    }
}

/// A branch's pads while it is attached: the tee's request pad it hangs from and the probes its
/// leg put on its own pads. Detaching takes both: the pad is released, the probes go with the
/// bin once it is torn down.
#[derive(Default)]
pub(crate) struct BranchPads {
    pub teepad: Option<gst::Pad>,
    pub probes: Vec<PadProbe>,
}

pub(crate) struct BranchInner {
    pub spec: BranchSpec,
    pub bin: gst::Bin,
    /// Its leaky queue; `None` for a CUDA branch on a CUDA bus and a branch that converts on
    /// demand (their appsinks hold the frames).
    pub queue: Option<gst::Element>,
    pub appsink: gst_app::AppSink,
    pub pads: Mutex<BranchPads>,
    pub counters: Arc<BranchCounters>,
    pub attached: AtomicBool,
    pub error: Mutex<Option<String>>,
    pub sensor_id: Arc<str>,
    /// When its frames come, for pulls that wait [`Wait::Near`].
    pub pace: Mutex<crate::wait::Pace>,
    /// Its converter where it converts on demand (its appsink holds the tee's frames).
    pub convert: Option<Arc<crate::ondemand::OnDemand>>,
}

/// A handle on an attached (or formerly attached) branch. Cheap to clone.
#[derive(Clone)]
pub struct Branch {
    pub(crate) inner: Arc<BranchInner>,
}

impl std::fmt::Debug for Branch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Branch")
            .field("name", &self.inner.spec.name)
            .field("attached", &self.is_attached())
            .finish()
    }
}

impl Branch {
    /// The branch's name.
    pub fn name(&self) -> &str {
        &self.inner.spec.name
    }

    /// The spec it was attached with.
    pub fn spec(&self) -> &BranchSpec {
        &self.inner.spec
    }

    /// The sensor id its frames carry (its bus's).
    pub fn sensor_id(&self) -> Arc<str> {
        self.inner.sensor_id.clone()
    }

    /// Whether `other` is a handle of this same attachment (not merely of the same name).
    pub fn same(&self, other: &Branch) -> bool {
        Arc::ptr_eq(&self.inner, &other.inner)
    }

    /// Whether it is still attached.
    pub fn is_attached(&self) -> bool {
        self.inner.attached.load(Ordering::Acquire)
    }

    /// The last error an element of this branch posted, if any.
    pub fn last_error(&self) -> Option<String> {
        lock(&self.inner.error).clone()
    }

    pub(crate) fn set_error(&self, message: String) {
        *lock(&self.inner.error) = Some(message);
    }

    /// Counters of this branch.
    pub fn stats(&self) -> BranchStats {
        let queued = self
            .inner
            .queue
            .as_ref()
            .map_or(0, |q| u64::from(q.property::<u32>("current-level-buffers")));
        self.inner.counters.snapshot(queued)
    }

    /// The next frame, waiting up to `timeout`; `Ok(None)` on timeout or end of stream.
    ///
    /// Errors with [`Error::BranchNotAttached`] once the branch is detached.
    /// For a [`Memory::Cuda`] branch use [`Branch::pull_cuda`].
    pub fn pull(&self, timeout: Duration) -> Result<Option<Frame>> {
        self.pull_waiting(timeout, Wait::Sleep)
    }

    /// [`Branch::pull`], the thread waiting as `how` says ([`Wait::Spin`]: lowest latency, a
    /// core busy while it waits; [`Wait::Near`]: as low where frames come at a steady rate,
    /// spinning only just before each is due).
    pub fn pull_waiting(&self, timeout: Duration, how: Wait) -> Result<Option<Frame>> {
        if self.inner.spec.memory == Memory::Cuda {
            return Err(Error::Spec(format!(
                "branch '{}' carries CUDA memory: pull CUDA frames (pull_cuda)",
                self.inner.spec.name
            )));
        }
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let Some(sample) = self.pull_sample(left, how)? else {
                return Ok(None);
            };
            // A frame the on-demand converter dropped: the next one, within the timeout.
            if let Some(frame) = self.frame(sample)? {
                self.delivered(frame.age_us());
                return Ok(Some(frame));
            }
        }
    }

    /// A sample this (system-memory) branch's appsink gave, as the frame it delivers:
    /// converted where the branch converts on demand (see `teebus::ondemand`); `None` where
    /// its converter dropped the frame. A converter that fails fails the branch
    /// ([`Error::BranchFailed`], and every pull after).
    pub fn frame(&self, sample: gst::Sample) -> Result<Option<Frame>> {
        let sample = match &self.inner.convert {
            None => sample,
            Some(c) => match c.convert(sample) {
                Ok(Some(s)) => s,
                Ok(None) => {
                    self.inner.counters.skipped.fetch_add(1, Ordering::AcqRel);
                    return Ok(None);
                }
                Err(e) => {
                    let reason = e.to_string();
                    self.set_error(reason.clone());
                    return Err(Error::BranchFailed {
                        name: self.inner.spec.name.clone(),
                        reason,
                    });
                }
            },
        };
        Frame::from_sample(&sample, self.inner.sensor_id.clone()).map(Some)
    }

    /// The next frame of a [`Memory::Cuda`] branch, mapped as device pointers, waiting up to
    /// `timeout`; `Ok(None)` on timeout or end of stream.
    pub fn pull_cuda(&self, timeout: Duration) -> Result<Option<crate::CudaFrame>> {
        self.pull_cuda_waiting(timeout, Wait::Sleep)
    }

    /// [`Branch::pull_cuda`], the thread waiting as `how` says.
    pub fn pull_cuda_waiting(
        &self,
        timeout: Duration,
        how: Wait,
    ) -> Result<Option<crate::CudaFrame>> {
        if self.inner.spec.memory != Memory::Cuda {
            return Err(Error::Spec(format!(
                "branch '{}' carries system memory: pull frames (pull), or attach it with memory cuda",
                self.inner.spec.name
            )));
        }
        let Some(sample) = self.pull_sample(timeout, how)? else {
            return Ok(None);
        };
        let frame = crate::CudaFrame::from_sample(&sample, self.inner.sensor_id.clone())?;
        self.delivered(frame.age_us());
        Ok(Some(frame))
    }

    fn pull_sample(&self, timeout: Duration, how: Wait) -> Result<Option<gst::Sample>> {
        self.usable()?;
        let sample =
            crate::wait::pull_waiting(&self.inner.appsink, timeout, how, Some(&self.inner.pace));
        if sample.is_none() {
            self.usable()?;
        } else {
            self.inner.counters.taken.fetch_add(1, Ordering::AcqRel);
        }
        Ok(sample)
    }

    /// `Err` when the branch was detached or one of its elements failed: a consumer learns it
    /// from the pull, instead of getting `None` forever.
    fn usable(&self) -> Result<()> {
        if !self.is_attached() {
            return Err(Error::BranchNotAttached(self.inner.spec.name.clone()));
        }
        if let Some(reason) = self.last_error() {
            return Err(Error::BranchFailed {
                name: self.inner.spec.name.clone(),
                reason,
            });
        }
        Ok(())
    }

    pub(crate) fn delivered(&self, age_us: u64) {
        self.inner.counters.delivered.fetch_add(1, Ordering::AcqRel);
        self.inner
            .counters
            .last_lag_us
            .store(age_us, Ordering::Release);
    }

    /// Whether the branch has seen end of stream.
    pub fn is_eos(&self) -> bool {
        self.inner.appsink.is_eos()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_validation_names_the_field() {
        let mut s = BranchSpec::new("det", PixelFormat::Rgb);
        assert!(s.validate().is_ok());
        s.width = Some(0);
        s.height = Some(10);
        assert!(matches!(s.validate(), Err(Error::Spec(m)) if m.contains("size")));
        s.width = Some(10);
        s.height = None;
        assert!(matches!(s.validate(), Err(Error::Spec(m)) if m.contains("both")));
        let mut s = BranchSpec::new("det", PixelFormat::Rgb);
        s.queue_depth = 0;
        assert!(matches!(s.validate(), Err(Error::Spec(m)) if m.contains("queue_depth")));
        let mut s = BranchSpec::new("det", PixelFormat::Rgb);
        s.max_fps = Some(-1.0);
        assert!(matches!(s.validate(), Err(Error::Spec(m)) if m.contains("max_fps")));
        let s = BranchSpec::new("bad name!", PixelFormat::Rgb);
        assert!(matches!(s.validate(), Err(Error::Spec(m)) if m.contains("name")));
    }
}
