//! Live tee branches: attach a consumer to the camera's tee while it plays, detach it when done.
//!
//! ```text
//!                          ┌─► (permanent legs: policy, observability)
//! source ─► tee ───────────┤
//!  openral_cam_tee         └─► request pad ─► [ queue leaky=downstream max-size-buffers=N
//!  allow-not-linked=true                         ─► (rate limit probe) ─► convert/scale
//!                                                ─► capsfilter ─► appsink ]  openral_branch_<name>
//! ```
//!
//! Attach: build the branch bin, add it, request a tee src pad, block it with a pad probe, link,
//! sync the bin's state with the pipeline, unblock. Detach: block the tee pad with an IDLE probe
//! and unlink inside it, release the request pad, then (on the reaper thread, since it waits
//! for the branch's streaming thread) set the bin to NULL and remove it; `settle` waits for that.
//!
//! Isolation: the queue is leaky, so whatever the consumer does (never pulls, pulls slowly, dies),
//! the tee's streaming thread never waits on a branch; the queue answers serialized queries
//! (a renegotiation's ALLOCATION, DRAIN) itself rather than queueing them behind unread frames. The appsink does not drop: when the
//! consumer is behind, the branch thread waits in the appsink and the queue leaks the oldest
//! frames, so every drop is counted in one place.
//!
//! Lock order: `TeeManager::topology` → GStreamer's locks (state changes, adding and removing
//! bins); `TeeManager::branches` is taken alone and never held across a GStreamer call that can
//! wait on a streaming thread (detach takes the entry out of the map first).

use crate::source::make;
use crate::stats::{BranchCounters, BranchStats};
use crate::{Error, Frame, PixelFormat, Resize, Result};
use gst::prelude::*;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// Prefix of every branch bin's name.
pub const BRANCH_PREFIX: &str = "openral_branch_";

/// Where a branch's frames live.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Memory {
    /// System memory (the only kind a CPU consumer can read).
    #[default]
    System,
    /// CUDA device memory (`video/x-raw(memory:CUDAMemory)`), pulled as [`crate::CudaFrame`]s
    /// whose planes are device pointers. On a CUDA bus the branch shares the bus's device
    /// frame (no copy); on a system-memory bus it uploads once in its own branch.
    Cuda,
}

impl Memory {
    /// `"system"` or `"cuda"`.
    pub fn as_str(self) -> &'static str {
        match self {
            Memory::System => "system",
            Memory::Cuda => "cuda",
        }
    }

    /// Parses `"system"` / `"cuda"`.
    pub fn parse(name: &str) -> Result<Memory> {
        match name.to_ascii_lowercase().as_str() {
            "system" | "cpu" | "host" => Ok(Memory::System),
            "cuda" | "gpu" | "device" => Ok(Memory::Cuda),
            other => Err(Error::Spec(format!(
                "memory '{other}' is invalid (one of: system, cuda)"
            ))),
        }
    }
}

/// The most bytes one branch's queue may hold. Its frames are the tee's (source-sized, before the
/// branch converts them), so a deep queue of 4K frames could otherwise hold gigabytes: such a
/// spec is refused at attach with the numbers, and at run time the queue drops its oldest frame
/// before it holds more.
pub const BRANCH_QUEUE_BYTES: u64 = 256 * 1024 * 1024;

const MIB: f64 = 1024.0 * 1024.0;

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
    /// Frames the leaky queue holds before it drops the oldest.
    pub queue_depth: u32,
    /// How to fit the frame into `width` x `height`.
    pub resize: Resize,
    /// Where frames live.
    pub memory: Memory,
    /// JPEG quality (1..=100) of a [`PixelFormat::Jpeg`] branch.
    pub jpeg_quality: u8,
}

/// The JPEG quality a branch encodes at unless its spec says otherwise.
pub const DEFAULT_JPEG_QUALITY: u8 = 85;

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
                crate::cuda::DEVICE_FORMATS
                    .iter()
                    .map(|f| f.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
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

struct BranchInner {
    spec: BranchSpec,
    bin: gst::Bin,
    queue: gst::Element,
    appsink: gst_app::AppSink,
    teepad: Mutex<Option<gst::Pad>>,
    counters: Arc<BranchCounters>,
    attached: AtomicBool,
    error: Mutex<Option<String>>,
    sensor_id: Arc<str>,
}

/// A handle on an attached (or formerly attached) branch. Cheap to clone.
#[derive(Clone)]
pub struct Branch {
    inner: Arc<BranchInner>,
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

    /// Whether it is still attached.
    pub fn is_attached(&self) -> bool {
        self.inner.attached.load(Ordering::Acquire)
    }

    /// The last error an element of this branch posted, if any.
    pub fn last_error(&self) -> Option<String> {
        self.inner.error.lock().ok().and_then(|e| e.clone())
    }

    pub(crate) fn set_error(&self, message: String) {
        if let Ok(mut e) = self.inner.error.lock() {
            *e = Some(message);
        }
    }

    /// Counters of this branch.
    pub fn stats(&self) -> BranchStats {
        let queued = self.inner.queue.property::<u32>("current-level-buffers") as u64;
        self.inner.counters.snapshot(queued)
    }

    /// The next frame, waiting up to `timeout`; `Ok(None)` on timeout or end of stream.
    ///
    /// Errors with [`Error::BranchNotAttached`] once the branch is detached.
    /// For a [`Memory::Cuda`] branch use [`Branch::pull_cuda`].
    pub fn pull(&self, timeout: Duration) -> Result<Option<Frame>> {
        if self.inner.spec.memory == Memory::Cuda {
            return Err(Error::Spec(format!(
                "branch '{}' carries CUDA memory: pull CUDA frames (pull_cuda)",
                self.inner.spec.name
            )));
        }
        let Some(sample) = self.pull_sample(timeout)? else {
            return Ok(None);
        };
        let frame = Frame::from_sample(&sample, self.inner.sensor_id.clone())?;
        self.delivered(frame.age_us());
        Ok(Some(frame))
    }

    /// The next frame of a [`Memory::Cuda`] branch, mapped as device pointers, waiting up to
    /// `timeout`; `Ok(None)` on timeout or end of stream.
    pub fn pull_cuda(&self, timeout: Duration) -> Result<Option<crate::CudaFrame>> {
        if self.inner.spec.memory != Memory::Cuda {
            return Err(Error::Spec(format!(
                "branch '{}' carries system memory: pull frames (pull), or attach it with memory cuda",
                self.inner.spec.name
            )));
        }
        let Some(sample) = self.pull_sample(timeout)? else {
            return Ok(None);
        };
        let frame = crate::CudaFrame::from_sample(&sample, self.inner.sensor_id.clone())?;
        self.delivered(frame.age_us());
        Ok(Some(frame))
    }

    fn pull_sample(&self, timeout: Duration) -> Result<Option<gst::Sample>> {
        self.usable()?;
        let sample = crate::pipeline::pull_waiting(&self.inner.appsink, timeout);
        if sample.is_none() {
            self.usable()?;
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

    fn delivered(&self, age_us: u64) {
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

    fn same(&self, other: &Branch) -> bool {
        Arc::ptr_eq(&self.inner, &other.inner)
    }
}

/// Admits events at most `fps` times a second on average, by their own timestamps: an event
/// early by up to half a period is admitted and the schedule advances by whole periods, so a
/// 30 Hz stream limited to 30 Hz keeps every frame despite jitter, and one limited to 10 Hz keeps
/// every third. A timestamp that goes back (a source restarted) starts the schedule over.
#[derive(Debug)]
pub(crate) struct RateSchedule {
    period_ns: u64,
    next_ns: Option<u64>,
}

impl RateSchedule {
    pub(crate) fn new(fps: f64) -> RateSchedule {
        RateSchedule {
            period_ns: (1e9 / fps).round().max(1.0) as u64,
            next_ns: None,
        }
    }

    /// Whether an event at `t_ns` passes.
    pub(crate) fn admit(&mut self, t_ns: u64) -> bool {
        let p = self.period_ns;
        let mut next = self.next_ns;
        if let Some(n) = next {
            if t_ns.saturating_add(p / 2) < n {
                if t_ns.saturating_add(2 * p) >= n {
                    return false;
                }
                next = None; // the clock went back
            }
        }
        self.next_ns = Some(match next {
            None => t_ns.saturating_add(p),
            Some(n) => n.saturating_add(p).max(t_ns),
        });
        true
    }
}

/// Limits a pad to `max_fps` by the buffers' timestamps (PTS; the wall clock where a buffer has
/// none), counting what it drops.
pub(crate) fn install_rate_limit(
    pad: &gst::Pad,
    max_fps: Option<f64>,
    counters: Option<Arc<BranchCounters>>,
) -> Option<gst::PadProbeId> {
    let schedule = max_fps.map(|f| Mutex::new(RateSchedule::new(f)));
    let epoch = Instant::now();
    pad.add_probe(gst::PadProbeType::BUFFER, move |_, info| {
        if let Some(c) = &counters {
            c.dequeued.fetch_add(1, Ordering::AcqRel);
        }
        let Some(schedule) = &schedule else {
            return gst::PadProbeReturn::Ok;
        };
        let t_ns = info
            .buffer()
            .and_then(|b| b.pts())
            .map(|t| t.nseconds())
            .unwrap_or_else(|| epoch.elapsed().as_nanos() as u64);
        let Ok(mut schedule) = schedule.lock() else {
            return gst::PadProbeReturn::Ok;
        };
        if schedule.admit(t_ns) {
            gst::PadProbeReturn::Ok
        } else {
            if let Some(c) = &counters {
                c.rate_limited.fetch_add(1, Ordering::AcqRel);
            }
            gst::PadProbeReturn::Drop
        }
    })
}

/// Links consecutive elements src → sink without link-time caps checks and without a
/// reconfigure event: these are raw-video elements that negotiate when the first caps event
/// arrives, and the checks (caps queries through every element) would be most of an attach's
/// cost.
pub(crate) fn link_raw(chain: &[gst::Element]) -> Result<()> {
    for pair in chain.windows(2) {
        let (Some(src), Some(sink)) = (pair[0].static_pad("src"), pair[1].static_pad("sink"))
        else {
            return Err(Error::Gst(format!(
                "cannot link {} to {}",
                pair[0].name(),
                pair[1].name()
            )));
        };
        src.link_full(&sink, gst::PadLinkCheck::NO_RECONFIGURE)
            .map_err(|e| {
                Error::Gst(format!(
                    "cannot link {} to {}: {e:?}",
                    pair[0].name(),
                    pair[1].name()
                ))
            })?;
    }
    Ok(())
}

/// What memory a leg's input carries and what it delivers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct LegMemory {
    /// What the tee carries.
    pub bus: Memory,
    /// What the appsink delivers.
    pub out: Memory,
}

/// Builds `queue ! [cudadownload] ! convert/scale ! capsfilter ! [cudaupload ! capsfilter]
/// ! appsink` for a spec, inside `bin` (a CUDA branch on a CUDA bus is `queue ! capsfilter !
/// appsink`: the device frame as the tee carries it).
/// Returns (queue, appsink); the bin gets a ghost `sink` pad on the queue.
#[allow(clippy::too_many_arguments)] // one per aspect of a leg; the two callers name each
pub(crate) fn build_leg(
    bin: &gst::Bin,
    format: PixelFormat,
    jpeg_quality: u8,
    size: Option<(u32, u32)>,
    resize: Resize,
    queue_depth: u32,
    appsink_drops: bool,
    memory: LegMemory,
) -> Result<(gst::Element, gst_app::AppSink)> {
    let queue = make("queue", None)?;
    queue.set_property_from_str("leaky", "downstream");
    queue.set_property("max-size-buffers", queue_depth);
    queue.set_property("max-size-bytes", BRANCH_QUEUE_BYTES as u32);
    queue.set_property("max-size-time", 0u64);
    queue.set_property("silent", true);
    let mut chain: Vec<gst::Element> = vec![queue.clone()];
    let shares_device_frame = memory.bus == Memory::Cuda && memory.out == Memory::Cuda;
    if memory.bus == Memory::Cuda && memory.out == Memory::System {
        chain.push(make("cudadownload", None)?);
    }
    if !shares_device_frame {
        if let Ok(cs) = make("videoconvertscale", None) {
            chain.push(cs);
        } else {
            chain.push(make("videoconvert", None)?);
            if size.is_some() {
                chain.push(make("videoscale", None)?);
            }
        }
        if let Some(scaler) = chain.last() {
            if scaler.find_property("add-borders").is_some() {
                scaler.set_property("add-borders", resize == Resize::Letterbox);
            }
        }
    }
    let filter = make("capsfilter", None)?;
    // A JPEG branch converts to I420 (what jpegenc takes without converting again) and encodes.
    let raw = if format.is_encoded() {
        PixelFormat::I420
    } else {
        format
    };
    let mut caps = gst::Caps::builder("video/x-raw").field("format", raw.as_str());
    if let Some((w, h)) = size {
        caps = caps
            .field("width", w as i32)
            .field("height", h as i32)
            .field("pixel-aspect-ratio", gst::Fraction::new(1, 1));
    }
    let caps = caps.build();
    if shares_device_frame {
        filter.set_property("caps", crate::cuda::with_cuda_feature(&caps));
        chain.push(filter);
    } else if memory.out == Memory::Cuda {
        filter.set_property("caps", &caps);
        chain.push(filter);
        chain.push(make("cudaupload", None)?);
        let device = make("capsfilter", None)?;
        device.set_property("caps", crate::cuda::with_cuda_feature(&caps));
        chain.push(device);
    } else {
        filter.set_property("caps", &caps);
        chain.push(filter);
    }
    if format == PixelFormat::Jpeg {
        let enc = make("jpegenc", None)?;
        enc.set_property("quality", i32::from(jpeg_quality));
        chain.push(enc);
    }
    let appsink = gst_app::AppSink::builder()
        .sync(false)
        .async_(false)
        .max_buffers(1)
        .drop(appsink_drops)
        .wait_on_eos(false)
        .enable_last_sample(false)
        .build();
    chain.push(appsink.clone().upcast());
    bin.add_many(chain.iter())?;
    link_raw(&chain)?;
    let qsink = queue
        .static_pad("sink")
        .ok_or_else(|| Error::Gst("queue without sink pad".into()))?;
    answer_serialized_queries(&qsink);
    let ghost = gst::GhostPad::builder_with_target(&qsink)?
        .name("sink")
        .build();
    bin.add_pad(&ghost)?;
    Ok((queue, appsink))
}

/// A leg's queue answers the serialized queries that reach it (ALLOCATION when a decoder or
/// source renegotiates, DRAIN) itself: queued behind frames that a consumer has not pulled,
/// they would hold the tee's streaming thread, and every other leg with it, until that
/// consumer reads. The answer proposes no pool and no metas (the leg's converter allocates its
/// own frames), which every upstream element accepts.
fn answer_serialized_queries(queue_sink: &gst::Pad) {
    queue_sink.add_probe(gst::PadProbeType::QUERY_DOWNSTREAM, |_, info| {
        match info.query().map(|q| q.view()) {
            Some(gst::QueryView::Allocation(_)) | Some(gst::QueryView::Drain(_)) => {
                gst::PadProbeReturn::Handled
            }
            _ => gst::PadProbeReturn::Ok,
        }
    });
}

/// Finishes detached branches off the caller's thread: setting a bin to NULL waits for its
/// streaming thread, which may be in the middle of converting a frame (milliseconds at 1080p).
/// By then the branch is already unlinked and its tee pad released, so nothing reaches it.
struct Reaper {
    topology: Arc<std::sync::RwLock<()>>,
    tx: Mutex<Option<mpsc::Sender<gst::Bin>>>,
    pending: Arc<(Mutex<usize>, std::sync::Condvar)>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl Reaper {
    fn new(pipeline: &gst::Pipeline, topology: Arc<std::sync::RwLock<()>>) -> Reaper {
        let (tx, rx) = mpsc::channel::<gst::Bin>();
        let topo = topology.clone();
        let pending = Arc::new((Mutex::new(0usize), std::sync::Condvar::new()));
        let p2 = pending.clone();
        let weak = pipeline.downgrade();
        let thread = std::thread::Builder::new()
            .name("openral-reaper".into())
            .spawn(move || {
                for bin in rx {
                    {
                        let _t = topo.read().unwrap_or_else(|p| p.into_inner());
                        finish_bin(&bin, weak.upgrade().as_ref());
                    }
                    let (lock, cv) = &*p2;
                    let mut n = lock.lock().unwrap_or_else(|p| p.into_inner());
                    *n = n.saturating_sub(1);
                    cv.notify_all();
                }
            })
            .ok();
        Reaper {
            topology,
            tx: Mutex::new(thread.as_ref().map(|_| tx)),
            pending,
            thread: Mutex::new(thread),
        }
    }

    fn reap(&self, bin: gst::Bin, pipeline: &gst::Pipeline) {
        let tx = self.tx.lock().ok().and_then(|t| t.clone());
        if let Some(tx) = tx {
            let (lock, _) = &*self.pending;
            *lock.lock().unwrap_or_else(|p| p.into_inner()) += 1;
            if let Err(mpsc::SendError(bin)) = tx.send(bin) {
                *lock.lock().unwrap_or_else(|p| p.into_inner()) -= 1;
                let _t = self.topology.read().unwrap_or_else(|p| p.into_inner());
                finish_bin(&bin, Some(pipeline));
            }
        } else {
            let _t = self.topology.read().unwrap_or_else(|p| p.into_inner());
            finish_bin(&bin, Some(pipeline));
        }
    }

    fn settle(&self, timeout: Duration) -> bool {
        let (lock, cv) = &*self.pending;
        let deadline = Instant::now() + timeout;
        let mut n = lock.lock().unwrap_or_else(|p| p.into_inner());
        while *n > 0 {
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            n = match cv.wait_timeout(n, deadline - now) {
                Ok((g, _)) => g,
                Err(p) => p.into_inner().0,
            };
        }
        true
    }
}

impl Drop for Reaper {
    fn drop(&mut self) {
        if let Ok(mut tx) = self.tx.lock() {
            tx.take();
        }
        if let Some(t) = self.thread.lock().ok().and_then(|mut t| t.take()) {
            let _ = t.join();
        }
    }
}

fn finish_bin(bin: &gst::Bin, pipeline: Option<&gst::Pipeline>) {
    let _ = bin.set_state(gst::State::Null);
    if let (Some(p), Some(_)) = (pipeline, bin.parent()) {
        let _ = p.remove(bin);
    }
}

/// Attaches and detaches branches on the camera tee.
pub struct TeeManager {
    pipeline: gst::Pipeline,
    tee: gst::Element,
    sensor_id: Arc<str>,
    branches: Mutex<HashMap<String, Branch>>,
    next_id: AtomicU64,
    topology: Arc<std::sync::RwLock<()>>,
    reaper: Reaper,
    /// What the tee carries.
    memory: Memory,
    /// The tee's pixel format when it carries CUDA memory.
    device_format: PixelFormat,
    /// Whether the pipeline has a CUDA context to give CUDA elements.
    cuda_ready: bool,
}

impl TeeManager {
    pub(crate) fn new(
        pipeline: gst::Pipeline,
        tee: gst::Element,
        sensor_id: Arc<str>,
        memory: Memory,
        device_format: PixelFormat,
        cuda_ready: bool,
    ) -> Self {
        let topology = Arc::new(std::sync::RwLock::new(()));
        TeeManager {
            reaper: Reaper::new(&pipeline, topology.clone()),
            topology,
            pipeline,
            tee,
            sensor_id,
            branches: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(0),
            memory,
            device_format,
            cuda_ready,
        }
    }

    /// What the tee carries.
    pub fn memory(&self) -> Memory {
        self.memory
    }

    /// The topology lock, shared: held while a bin of the pipeline is added, removed or changes
    /// state (branches attaching, the reaper finishing one, the source being rebuilt). These may
    /// run concurrently; what must not run beside them is a state change of the whole pipeline
    /// (that can deadlock on GStreamer's state locks), which takes the lock exclusively.
    /// Never held on a streaming thread.
    pub(crate) fn topology(&self) -> std::sync::RwLockReadGuard<'_, ()> {
        self.topology.read().unwrap_or_else(|p| p.into_inner())
    }

    /// The topology lock, exclusive: for state changes of the whole pipeline.
    pub(crate) fn topology_exclusive(&self) -> std::sync::RwLockWriteGuard<'_, ()> {
        self.topology.write().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits until every detached branch has been set to NULL and removed from the pipeline;
    /// false if some were still pending after `timeout`.
    pub fn settle(&self, timeout: Duration) -> bool {
        self.reaper.settle(timeout)
    }

    /// Detached branch bins not torn down yet.
    pub fn pending(&self) -> usize {
        let (lock, _) = &*self.reaper.pending;
        *lock.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Branch>> {
        // A panic while holding this lock cannot leave the map half-updated: keep using it.
        self.branches.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The branches attached now.
    pub fn branches(&self) -> Vec<Branch> {
        let mut v: Vec<Branch> = self.lock().values().cloned().collect();
        v.sort_by(|a, b| a.name().cmp(b.name()));
        v
    }

    /// The attached branch that contains this object, if any.
    pub fn branch_of(&self, obj: &gst::Object) -> Option<Branch> {
        self.lock()
            .values()
            .find(|b| {
                obj.has_as_ancestor(&b.inner.bin) || obj == b.inner.bin.upcast_ref::<gst::Object>()
            })
            .cloned()
    }

    /// Bytes of one frame as the tee carries it, once its caps are negotiated.
    fn tee_frame_bytes(&self) -> Option<(u64, String)> {
        let caps = self.tee.static_pad("sink")?.current_caps()?;
        let info = gst_video::VideoInfo::from_caps(&caps).ok()?;
        let what = format!("{}x{} {}", info.width(), info.height(), info.format());
        Some((info.size() as u64, what))
    }

    /// Attaches a branch while the pipeline runs (or before it starts).
    pub fn attach(&self, spec: BranchSpec) -> Result<Branch> {
        spec.validate()?;
        if let Some((frame, what)) = self.tee_frame_bytes() {
            let need = frame.saturating_mul(u64::from(spec.queue_depth));
            if need > BRANCH_QUEUE_BYTES {
                return Err(Error::Spec(format!(
                    "branch '{}': queue_depth {} of {what} frames ({:.1} MiB each) would hold \
                     {:.1} MiB, over the branch budget of {} MiB; use queue_depth <= {}",
                    spec.name,
                    spec.queue_depth,
                    frame as f64 / MIB,
                    need as f64 / MIB,
                    BRANCH_QUEUE_BYTES >> 20,
                    (BRANCH_QUEUE_BYTES / frame.max(1)).max(1)
                )));
            }
        }
        let id = self.next_id.fetch_add(1, Ordering::AcqRel);
        let bin = gst::Bin::with_name(&format!("{BRANCH_PREFIX}{}_{id}", spec.name));
        let size = spec.width.zip(spec.height);
        if spec.memory == Memory::Cuda
            && self.memory == Memory::Cuda
            && (spec.format != self.device_format || size.is_some())
        {
            return Err(Error::Spec(format!(
                "branch '{}': a CUDA branch on a CUDA bus shares the device frame as the bus carries it ({}, the source size); ask for format {} with no size and resize on the GPU (nvmm)",
                spec.name, self.device_format, self.device_format
            )));
        }
        if spec.memory == Memory::Cuda && !self.cuda_ready {
            return Err(Error::Cuda(format!(
                "branch '{}' asks for CUDA memory, but the bus was opened without a CUDA device",
                spec.name
            )));
        }
        let (queue, appsink) = build_leg(
            &bin,
            spec.format,
            spec.jpeg_quality,
            size,
            spec.resize,
            spec.queue_depth,
            false,
            LegMemory {
                bus: self.memory,
                out: spec.memory,
            },
        )?;
        let counters = Arc::new(BranchCounters::default());
        {
            let c = counters.clone();
            let qsink = queue
                .static_pad("sink")
                .ok_or_else(|| Error::Gst("queue without sink pad".into()))?;
            qsink.add_probe(gst::PadProbeType::BUFFER, move |_, _| {
                c.received.fetch_add(1, Ordering::AcqRel);
                gst::PadProbeReturn::Ok
            });
            let qsrc = queue
                .static_pad("src")
                .ok_or_else(|| Error::Gst("queue without src pad".into()))?;
            install_rate_limit(&qsrc, spec.max_fps, Some(counters.clone()));
        }
        let branch = Branch {
            inner: Arc::new(BranchInner {
                spec,
                bin,
                queue,
                appsink,
                teepad: Mutex::new(None),
                counters,
                attached: AtomicBool::new(false),
                error: Mutex::new(None),
                sensor_id: self.sensor_id.clone(),
            }),
        };
        {
            let mut map = self.lock();
            if map.contains_key(branch.name()) {
                return Err(Error::BranchExists(branch.name().to_string()));
            }
            map.insert(branch.name().to_string(), branch.clone());
        }
        if let Err(e) = self.link(&branch) {
            self.lock().remove(branch.name());
            self.teardown(&branch);
            return Err(e);
        }
        branch.inner.attached.store(true, Ordering::Release);
        gst::debug!(
            crate::CAT,
            obj = &self.tee,
            "attached branch {}",
            branch.name()
        );
        Ok(branch)
    }

    fn link(&self, branch: &Branch) -> Result<()> {
        let _topology = self.topology();
        let bin = &branch.inner.bin;
        self.pipeline.add(bin)?;
        let sink = bin
            .static_pad("sink")
            .ok_or_else(|| Error::Gst("branch bin without sink pad".into()))?;
        let teepad = self
            .tee
            .request_pad_simple("src_%u")
            .ok_or_else(|| Error::Gst("the tee refused a new src pad".into()))?;
        if let Ok(mut p) = branch.inner.teepad.lock() {
            *p = Some(teepad.clone());
        }
        // Hold data back on the new pad until the branch is linked and playing. The link sends
        // no reconfigure event upstream: the branch converts whatever the tee carries, so the
        // source must not renegotiate (and stall the policy leg) because a consumer arrived.
        let block = teepad.add_probe(gst::PadProbeType::BLOCK_DOWNSTREAM, |_, _| {
            gst::PadProbeReturn::Ok
        });
        let linked = teepad
            .link_full(&sink, gst::PadLinkCheck::NO_RECONFIGURE)
            .map_err(|e| Error::Gst(format!("cannot link branch: {e:?}")))
            .and_then(|_| bin.sync_state_with_parent().map_err(Error::from));
        if let Some(id) = block {
            teepad.remove_probe(id);
        }
        linked
    }

    /// Detaches a branch; a second detach of the same handle is [`Error::BranchNotAttached`].
    pub fn detach(&self, branch: &Branch) -> Result<()> {
        {
            let mut map = self.lock();
            match map.get(branch.name()) {
                Some(b) if b.same(branch) => {
                    map.remove(branch.name());
                }
                _ => return Err(Error::BranchNotAttached(branch.name().to_string())),
            }
        }
        branch.inner.attached.store(false, Ordering::Release);
        self.teardown(branch);
        gst::debug!(
            crate::CAT,
            obj = &self.tee,
            "detached branch {}",
            branch.name()
        );
        Ok(())
    }

    /// Detaches every branch; returns how many there were.
    pub fn detach_all(&self) -> usize {
        let all: Vec<Branch> = self.lock().drain().map(|(_, b)| b).collect();
        for b in &all {
            b.inner.attached.store(false, Ordering::Release);
            self.teardown(b);
        }
        all.len()
    }

    fn teardown(&self, branch: &Branch) {
        let bin = &branch.inner.bin;
        let teepad = branch.inner.teepad.lock().ok().and_then(|mut p| p.take());
        if let Some(teepad) = teepad {
            let sink = bin.static_pad("sink");
            let (tx, rx) = mpsc::sync_channel::<()>(1);
            let weak_sink = sink.as_ref().map(|p| p.downgrade());
            // IDLE: runs now if no buffer is in flight on the pad, else right after it.
            let id = teepad.add_probe(gst::PadProbeType::IDLE, move |pad, _| {
                if let Some(sink) = weak_sink.as_ref().and_then(|w| w.upgrade()) {
                    let _ = pad.unlink(&sink);
                }
                let _ = tx.try_send(());
                gst::PadProbeReturn::Remove
            });
            if rx.recv_timeout(Duration::from_secs(2)).is_err() {
                gst::warning!(
                    crate::CAT,
                    obj = &teepad,
                    "tee pad never idle; unlinking anyway"
                );
                if let Some(id) = id {
                    teepad.remove_probe(id);
                }
                if let Some(sink) = &sink {
                    let _ = teepad.unlink(sink);
                }
            }
            self.tee.release_request_pad(&teepad);
        }
        self.reaper.reap(bin.clone(), &self.pipeline);
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_rate_schedule_keeps_the_rate_through_jitter() {
        // A 30 Hz stream with ±15 % jitter (deterministic), over 10 s.
        let period = 1_000_000_000u64 / 30;
        let jitter = |i: u64| (i * 7919 % 11) as i64 - 5; // -5..=5 → ±15 % of a period / 5
        let stamps: Vec<u64> = (0..301u64)
            .map(|i| ((i * period) as i64 + jitter(i) * (period as i64) * 3 / 100) as u64)
            .collect();
        let mut same = RateSchedule::new(30.0);
        assert_eq!(stamps.iter().filter(|&&t| same.admit(t)).count(), 301);
        let mut third = RateSchedule::new(10.0);
        let kept = stamps.iter().filter(|&&t| third.admit(t)).count();
        assert!((100..=102).contains(&kept), "{kept}");
        // The clock going back (a restarted source) starts over instead of dropping for ever.
        let mut s = RateSchedule::new(10.0);
        assert!(s.admit(50_000_000_000));
        assert!(s.admit(1_000));
        assert!(!s.admit(2_000));
    }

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
