//! The camera pipeline: one source, one tee, two permanent legs, any number of live branches.
//!
//! ```text
//!  openral_src (bin) ──► tee openral_cam_tee ──┬─► queue ! convert ! appsink   openral_policy
//!   (rebuilt on        ▲ stamping probe:       ├─► queue ! (rate) ! convert ! appsink
//!    reconnect/loop)   │ seq + capture time    │                              openral_observe
//!                                              └─► branches (TeeManager)
//! ```
//!
//! A bus thread (`openral-bus`) reads the pipeline's bus: it attributes errors to the source, a
//! branch or the rest, rebuilds a failed live source with backoff, restarts looping files, and
//! records everything as [`BusEvent`]s. No state change ever happens on a streaming thread.
//!
//! Lock order (never two at once, except as listed): `source` → (GStreamer calls);
//! `status` and `events` are leaves, taken briefly and never across a GStreamer call;
//! `TeeManager::branches` is a leaf as well.

use crate::cuda::CudaShare;
use crate::meta::{add_capture_time, add_seq, has_capture_time, seq_reference, unix_now_ns};
use crate::replay::{McapPusher, Recording};
use crate::source::{
    build_source, decode_image, make, BuiltSource, ImagePusher, StillImage, StopFlag,
};
use crate::stats::{ArrivalCounter, LegStats};
use crate::tee::{
    build_leg, install_rate_limit, Branch, BranchSpec, LegMemory, Memory, TeeManager,
};
use crate::video::packed_buffer;
use crate::{Error, Frame, PixelFormat, Resize, Result, SourceSpec, CAT};
use gst::prelude::*;
use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, Weak};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Name of the camera tee.
pub const TEE_NAME: &str = "openral_cam_tee";
/// Name of a CUDA bus's upload bin (source → device memory, before the tee).
pub const UPLOAD_BIN: &str = "openral_upload";
/// Name of the policy leg's appsink.
pub const POLICY_SINK: &str = "openral_policy";
/// Name of the observability leg's appsink.
pub const OBSERVE_SINK: &str = "openral_observe";
const EVENT_LOG: usize = 512;
const RESTART_MESSAGE: &str = "openral-restart";
const SOURCE_EOS_MESSAGE: &str = "openral-source-eos";

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Options of a camera pipeline.
#[derive(Clone, Debug)]
pub struct PipelineOptions {
    /// Identifier of the camera, carried by every frame (`frame_id` downstream).
    pub sensor_id: String,
    /// Pixel format of the policy leg's frames.
    pub policy_format: PixelFormat,
    /// Frame rate of the observability leg; `None` for every frame.
    pub observability_fps: Option<f64>,
    /// Rebuild the source after a failure; `None` = only for live sources.
    pub reconnect: Option<bool>,
    /// How long `start` waits for the first frame.
    pub start_timeout: Duration,
    /// First reconnect delay (doubles each failed attempt).
    pub backoff_initial: Duration,
    /// Longest reconnect delay.
    pub backoff_max: Duration,
    /// What the tee carries: [`Memory::Cuda`] uploads each source frame once (`cudaupload`)
    /// before the tee, so GPU branches share it and only CPU legs and branches download.
    pub memory: Memory,
    /// The pixel format of a CUDA bus's device frames (RGBA, BGRA, RGBx, BGRx or NV12).
    pub device_format: PixelFormat,
    /// The CUDA context GStreamer's CUDA elements must use (normally the device's primary
    /// context, the one the GPU tier and torch use). Needed for [`Memory::Cuda`] and for CUDA
    /// branches on a system-memory bus.
    pub cuda: Option<CudaShare>,
}

impl Default for PipelineOptions {
    fn default() -> Self {
        PipelineOptions {
            sensor_id: "cam0".into(),
            policy_format: PixelFormat::Rgb,
            observability_fps: Some(10.0),
            reconnect: None,
            start_timeout: Duration::from_secs(10),
            backoff_initial: Duration::from_millis(250),
            backoff_max: Duration::from_secs(8),
            memory: Memory::System,
            device_format: PixelFormat::Rgba,
            cuda: None,
        }
    }
}

/// What happened on the bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    /// An element reported an error that stopped the pipeline.
    Error,
    /// An element reported a warning.
    Warning,
    /// The source ended and the pipeline reached end of stream.
    Eos,
    /// The source failed (or ended) and will be rebuilt.
    SourceLost,
    /// A rebuild of the source is scheduled.
    Reconnecting,
    /// A rebuilt source is producing frames again.
    Reconnected,
    /// A looping file started again from the beginning.
    Looped,
    /// An element inside a branch failed; only that branch is affected.
    BranchError,
}

impl EventKind {
    /// A stable snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::Error => "error",
            EventKind::Warning => "warning",
            EventKind::Eos => "eos",
            EventKind::SourceLost => "source_lost",
            EventKind::Reconnecting => "reconnecting",
            EventKind::Reconnected => "reconnected",
            EventKind::Looped => "looped",
            EventKind::BranchError => "branch_error",
        }
    }
}

/// One event on the bus.
#[derive(Clone, Debug)]
pub struct BusEvent {
    /// What happened.
    pub kind: EventKind,
    /// In words.
    pub message: String,
    /// The element path it came from, if any.
    pub origin: String,
    /// The branch it concerns, for branch errors.
    pub branch: Option<String>,
    /// When, ns since the Unix epoch.
    pub at_ns: u64,
}

/// Where the bus is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BusState {
    /// Built, never started.
    Created,
    /// Frames flow (or a live source is being reconnected).
    Playing,
    /// Paused.
    Paused,
    /// The source ended.
    Eos,
    /// A fatal error stopped the pipeline (see `last_error`).
    Error,
    /// Stopped by the application.
    Stopped,
}

impl BusState {
    /// A stable snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            BusState::Created => "created",
            BusState::Playing => "playing",
            BusState::Paused => "paused",
            BusState::Eos => "eos",
            BusState::Error => "error",
            BusState::Stopped => "stopped",
        }
    }
}

/// A permanent leg of the pipeline (policy or observability): latest-frame delivery.
pub struct Leg {
    appsink: gst_app::AppSink,
    counter: Arc<ArrivalCounter>,
    sensor_id: Arc<str>,
}

impl Leg {
    /// The newest frame not yet returned, waiting up to `timeout`; `None` if none came.
    pub fn latest(&self, timeout: Duration) -> Result<Option<Frame>> {
        match pull_waiting(&self.appsink, timeout) {
            Some(s) => Frame::from_sample(&s, self.sensor_id.clone()).map(Some),
            None => Ok(None),
        }
    }

    /// What reached the leg's sink pad, counted in Rust.
    pub fn stats(&self) -> LegStats {
        self.counter.snapshot()
    }

    /// Starts a new measurement window.
    pub fn reset_stats(&self) {
        self.counter.reset();
    }
}

/// How long stopping waits for detached branches to be torn down before it goes on.
const TEARDOWN_WAIT: Duration = Duration::from_secs(5);

/// How often a wait at end of stream looks whether frames flow again (a looping file or a
/// rebuilt source clears the end of stream).
const EOS_POLL: Duration = Duration::from_millis(20);

/// The next sample of `appsink`, waiting up to `timeout`, also at end of stream: GStreamer's
/// `try_pull_sample` returns at once there, which turns every consumer's `pull(timeout)` loop
/// into a busy loop. A wait of zero still polls.
pub(crate) fn pull_waiting(appsink: &gst_app::AppSink, timeout: Duration) -> Option<gst::Sample> {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        let wait =
            gst::ClockTime::from_nseconds(u64::try_from(left.as_nanos()).unwrap_or(u64::MAX));
        if let Some(sample) = appsink.try_pull_sample(wait) {
            return Some(sample);
        }
        if left.is_zero() || !appsink.is_eos() {
            return None; // timed out (or a poll)
        }
        std::thread::sleep(left.min(EOS_POLL));
    }
}

#[derive(Default)]
struct StamperState {
    reference: Option<gst::Caps>,
    segment: Option<gst::FormattedSegment<gst::ClockTime>>,
}

/// CPU time the calling thread has used, in ns (`CLOCK_THREAD_CPUTIME_ID`).
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes the timespec we pass.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time of the source's streaming thread between consecutive buffers: everything that
/// thread does per frame, including the tee's fan-out to every leg and branch.
#[derive(Default)]
struct SourceCpu {
    last: Option<(std::thread::ThreadId, u64)>,
    total_ns: u64,
    frames: u64,
}

/// Gives every source buffer its sequence number and capture time (tee sink pad probe).
struct Stamper {
    next_seq: AtomicU64,
    cpu: Mutex<SourceCpu>,
    state: Mutex<StamperState>,
    live: bool,
    pipeline: gst::glib::WeakRef<gst::Pipeline>,
}

impl Stamper {
    fn capture_ns(
        &self,
        pts: Option<gst::ClockTime>,
        seg: Option<&gst::FormattedSegment<gst::ClockTime>>,
    ) -> u64 {
        let now = unix_now_ns();
        if !self.live {
            return now;
        }
        let (Some(pts), Some(seg), Some(pipeline)) = (pts, seg, self.pipeline.upgrade()) else {
            return now;
        };
        let (Some(rt), Some(base), Some(clock)) = (
            seg.to_running_time(pts),
            pipeline.base_time(),
            pipeline.clock(),
        ) else {
            return now;
        };
        let captured_at = base + rt;
        let clock_now = clock.time();
        // Live sources stamp buffers with the running time of capture: age = clock now - that.
        let age = clock_now.saturating_sub(captured_at).nseconds();
        if age > 10_000_000_000 {
            return now;
        }
        now.saturating_sub(age)
    }

    fn account_cpu(&self) {
        let now = thread_cpu_ns();
        let me = std::thread::current().id();
        let mut c = lock(&self.cpu);
        if let Some((tid, prev)) = c.last {
            if tid == me && now >= prev {
                c.total_ns += now - prev;
                c.frames += 1;
            }
        }
        c.last = Some((me, now));
    }

    fn stamp(&self, buffer: &mut gst::BufferRef, st: &StamperState) {
        self.account_cpu();
        let seq = self.next_seq.fetch_add(1, Ordering::AcqRel);
        if let Some(reference) = &st.reference {
            add_seq(buffer, reference, seq);
        } else {
            add_seq(buffer, &seq_reference(0, 0), seq);
        }
        if !has_capture_time(buffer) {
            let c = self.capture_ns(buffer.pts(), st.segment.as_ref());
            add_capture_time(buffer, c);
        }
    }

    fn install(self: &Arc<Self>, pad: &gst::Pad) -> Option<gst::PadProbeId> {
        let me = Arc::downgrade(self);
        pad.add_probe(
            gst::PadProbeType::BUFFER
                | gst::PadProbeType::BUFFER_LIST
                | gst::PadProbeType::EVENT_DOWNSTREAM,
            move |_, info| {
                let Some(me) = me.upgrade() else {
                    return gst::PadProbeReturn::Ok;
                };
                let mut st = lock(&me.state);
                match &mut info.data {
                    Some(gst::PadProbeData::Buffer(buffer)) => {
                        me.stamp(buffer.make_mut(), &st);
                    }
                    Some(gst::PadProbeData::BufferList(list)) => {
                        list.make_mut().foreach_mut(|mut b, _| {
                            me.stamp(b.make_mut(), &st);
                            std::ops::ControlFlow::Continue(Some(b))
                        });
                    }
                    Some(gst::PadProbeData::Event(ev)) => match ev.view() {
                        gst::EventView::Caps(c) => {
                            let s = c.caps().structure(0);
                            let w = s.and_then(|s| s.get::<i32>("width").ok()).unwrap_or(0);
                            let h = s.and_then(|s| s.get::<i32>("height").ok()).unwrap_or(0);
                            st.reference = Some(seq_reference(w.max(0) as u32, h.max(0) as u32));
                        }
                        gst::EventView::Segment(s) => {
                            st.segment = s.segment().downcast_ref::<gst::ClockTime>().cloned();
                        }
                        gst::EventView::Eos(_) => {
                            // Reported from here, not from the pipeline's EOS message: that one
                            // waits for every sink, and a branch nobody reads never gets there.
                            if let Some(p) = me.pipeline.upgrade() {
                                let s = gst::Structure::new_empty(SOURCE_EOS_MESSAGE);
                                let _ = p.post_message(
                                    gst::message::Application::builder(s).src(&p).build(),
                                );
                            }
                        }
                        _ => {}
                    },
                    _ => {}
                }
                gst::PadProbeReturn::Ok
            },
        )
    }

    fn frames(&self) -> u64 {
        self.next_seq.load(Ordering::Acquire)
    }
}

#[derive(Default)]
struct SourceState {
    built: Option<BuiltSource>,
    images: Option<Arc<Vec<StillImage>>>,
    pusher: Option<ImagePusher>,
    recording: Option<Recording>,
    replay: Option<McapPusher>,
    /// The replay holds before its next frame (kept across source restarts).
    replay_paused: bool,
    restart_at: Option<Instant>,
    attempts: u32,
    frames_at_restart: Option<u64>,
}

struct Status {
    state: BusState,
    last_error: Option<String>,
    started: bool,
    /// Video decoders decodebin found missing (their words end a source error).
    missing: Vec<crate::MissingPlugin>,
}

struct Inner {
    spec: SourceSpec,
    opts: PipelineOptions,
    sensor_id: Arc<str>,
    pipeline: gst::Pipeline,
    tee: gst::Element,
    /// Where the source bin links: the upload bin's sink on a CUDA bus, else the tee's.
    head: gst::Pad,
    tees: TeeManager,
    policy: Leg,
    observability: Leg,
    stamper: Arc<Stamper>,
    source: Mutex<SourceState>,
    status: Mutex<Status>,
    events: Mutex<VecDeque<BusEvent>>,
    events_cv: Condvar,
    stopping: StopFlag,
}

/// One camera's pipeline. Dropping it stops it.
pub struct CameraPipeline {
    inner: Arc<Inner>,
    bus_thread: Mutex<Option<JoinHandle<()>>>,
}

fn build_permanent_leg(
    pipeline: &gst::Pipeline,
    tee: &gst::Element,
    name: &str,
    format: PixelFormat,
    fps: Option<f64>,
    sensor_id: Arc<str>,
    bus_memory: Memory,
) -> Result<Leg> {
    let bin = gst::Bin::with_name(&format!("{name}_leg"));
    let memory = LegMemory {
        bus: bus_memory,
        out: Memory::System,
    };
    let (queue, appsink) = build_leg(
        &bin,
        format,
        crate::tee::DEFAULT_JPEG_QUALITY,
        None,
        Resize::Stretch,
        8,
        true,
        memory,
    )?;
    appsink.set_property("name", name);
    if fps.is_some() {
        if let Some(qsrc) = queue.static_pad("src") {
            install_rate_limit(&qsrc, fps, None);
        }
    }
    let counter = Arc::new(ArrivalCounter::default());
    let sinkpad = appsink
        .static_pad("sink")
        .ok_or_else(|| Error::Gst("appsink without sink pad".into()))?;
    let c = Arc::downgrade(&counter);
    sinkpad.add_probe(gst::PadProbeType::BUFFER, move |_, info| {
        if let (Some(c), Some(buffer)) = (c.upgrade(), info.buffer()) {
            c.record(crate::meta::read_identity(buffer).map(|id| id.seq));
        }
        gst::PadProbeReturn::Ok
    });
    pipeline.add(&bin)?;
    let teepad = tee
        .request_pad_simple("src_%u")
        .ok_or_else(|| Error::Gst("the tee refused a src pad".into()))?;
    let sink = bin
        .static_pad("sink")
        .ok_or_else(|| Error::Gst("leg without sink pad".into()))?;
    teepad
        .link(&sink)
        .map_err(|e| Error::Gst(format!("cannot link leg {name}: {e:?}")))?;
    Ok(Leg {
        appsink,
        counter,
        sensor_id,
    })
}

/// Sets the shared CUDA context on the pipeline (and answers later `need-context` queries with
/// it) where the options give one; checks that a CUDA bus can be built. Returns whether CUDA
/// elements have a context.
fn share_cuda_context(pipeline: &gst::Pipeline, opts: &PipelineOptions) -> Result<bool> {
    if opts.memory == Memory::Cuda {
        if !crate::cuda::DEVICE_FORMATS.contains(&opts.device_format) {
            return Err(Error::Spec(format!(
                "device_format {} cannot be carried in CUDA memory (one of: RGBA, BGRA, RGBx, BGRx, NV12)",
                opts.device_format
            )));
        }
        if opts.cuda.is_none() {
            return Err(Error::Cuda(
                "a CUDA bus needs the CUDA context to share (open the GPU first)".into(),
            ));
        }
    }
    let Some(share) = opts.cuda else {
        return Ok(false);
    };
    if !crate::cuda::cuda_elements_available() {
        return Err(Error::Cuda(
            "GStreamer's cudaupload/cudadownload are not registered: the nvcodec plugin \
             (gstreamer1.0-plugins-bad) registers them only where the NVIDIA driver works"
                .into(),
        ));
    }
    let context = crate::cuda::wrapped_context(share)?;
    crate::cuda::share_context(pipeline, &context);
    if let Some(bus) = pipeline.bus() {
        bus.set_sync_handler(move |_, msg| {
            if crate::cuda::answer_need_context(msg, &context) {
                gst::BusSyncReply::Drop
            } else {
                gst::BusSyncReply::Pass
            }
        });
    }
    Ok(true)
}

/// `videoconvert ! capsfilter ! cudaupload ! capsfilter(memory:CUDAMemory)` between the
/// source and the tee (permanent: rebuilding the source never touches it). Returns its sink.
fn build_upload(
    pipeline: &gst::Pipeline,
    tee_sink: &gst::Pad,
    format: PixelFormat,
) -> Result<gst::Pad> {
    let bin = gst::Bin::with_name(UPLOAD_BIN);
    let convert = make("videoconvert", None)?;
    let host = make("capsfilter", None)?;
    let caps = gst::Caps::builder("video/x-raw")
        .field("format", format.as_str())
        .build();
    host.set_property("caps", &caps);
    let upload = make("cudaupload", None)?;
    let device = make("capsfilter", None)?;
    device.set_property("caps", crate::cuda::with_cuda_feature(&caps));
    let chain = [convert, host, upload, device];
    bin.add_many(chain.iter())?;
    gst::Element::link_many(chain.iter())
        .map_err(|e| Error::Gst(format!("cannot build the CUDA upload: {e}")))?;
    let sink = chain[0]
        .static_pad("sink")
        .ok_or_else(|| Error::Gst("videoconvert without sink pad".into()))?;
    let src = chain[3]
        .static_pad("src")
        .ok_or_else(|| Error::Gst("capsfilter without src pad".into()))?;
    bin.add_pad(
        &gst::GhostPad::builder_with_target(&sink)?
            .name("sink")
            .build(),
    )?;
    bin.add_pad(
        &gst::GhostPad::builder_with_target(&src)?
            .name("src")
            .build(),
    )?;
    pipeline.add(&bin)?;
    bin.static_pad("src")
        .ok_or_else(|| Error::Gst("upload bin without src pad".into()))?
        .link(tee_sink)
        .map_err(|e| Error::Gst(format!("cannot link the CUDA upload to the tee: {e:?}")))?;
    bin.static_pad("sink")
        .ok_or_else(|| Error::Gst("upload bin without sink pad".into()))
}

impl CameraPipeline {
    /// Builds (but does not start) the pipeline for a source.
    pub fn new(spec: SourceSpec, opts: PipelineOptions) -> Result<CameraPipeline> {
        crate::init()?;
        spec.validate()?;
        if opts.sensor_id.is_empty() {
            return Err(Error::Spec("sensor_id must not be empty".into()));
        }
        if let Some(f) = opts.observability_fps {
            if !f.is_finite() || f <= 0.0 {
                return Err(Error::Spec(format!("observability_fps {f} must be > 0")));
            }
        }
        let images = match &spec {
            SourceSpec::Images {
                paths,
                width,
                height,
                ..
            } => {
                let size = width.zip(*height);
                let decoded: Result<Vec<StillImage>> =
                    paths.iter().map(|p| decode_image(p, size)).collect();
                Some(Arc::new(decoded?))
            }
            _ => None,
        };
        let recording = match &spec {
            SourceSpec::Mcap { path, topic, .. } => Some(Recording::open(path, topic.as_deref())?),
            _ => None,
        };
        let replay_paused = matches!(
            spec,
            SourceSpec::Mcap {
                start_paused: true,
                ..
            }
        );
        let sensor_id: Arc<str> = Arc::from(opts.sensor_id.as_str());
        let pipeline = gst::Pipeline::with_name(&format!("openral_{}", opts.sensor_id));
        let cuda_ready = share_cuda_context(&pipeline, &opts)?;
        let tee = make("tee", Some(TEE_NAME))?;
        tee.set_property("allow-not-linked", true);
        pipeline.add(&tee)?;
        let tee_sink = tee
            .static_pad("sink")
            .ok_or_else(|| Error::Gst("tee without sink pad".into()))?;
        let head = match opts.memory {
            Memory::System => tee_sink.clone(),
            Memory::Cuda => build_upload(&pipeline, &tee_sink, opts.device_format)?,
        };
        let policy = build_permanent_leg(
            &pipeline,
            &tee,
            POLICY_SINK,
            opts.policy_format,
            None,
            sensor_id.clone(),
            opts.memory,
        )?;
        let observability = build_permanent_leg(
            &pipeline,
            &tee,
            OBSERVE_SINK,
            opts.policy_format,
            opts.observability_fps,
            sensor_id.clone(),
            opts.memory,
        )?;
        let stamper = Arc::new(Stamper {
            next_seq: AtomicU64::new(0),
            cpu: Mutex::new(SourceCpu::default()),
            state: Mutex::new(StamperState::default()),
            live: spec.is_live(),
            pipeline: pipeline.downgrade(),
        });
        stamper.install(&tee_sink);
        let tees = TeeManager::new(
            pipeline.clone(),
            tee.clone(),
            sensor_id.clone(),
            opts.memory,
            opts.device_format,
            cuda_ready,
        );
        let inner = Arc::new(Inner {
            spec,
            opts,
            sensor_id,
            pipeline,
            tee,
            head,
            tees,
            policy,
            observability,
            stamper,
            source: Mutex::new(SourceState {
                images,
                recording,
                replay_paused,
                ..SourceState::default()
            }),
            status: Mutex::new(Status {
                state: BusState::Created,
                last_error: None,
                started: false,
                missing: Vec::new(),
            }),
            events: Mutex::new(VecDeque::new()),
            events_cv: Condvar::new(),
            stopping: StopFlag::default(),
        });
        inner.install_source()?;
        Ok(CameraPipeline {
            inner,
            bus_thread: Mutex::new(None),
        })
    }

    /// Starts the pipeline and waits for the first source frame (or the source's failure).
    pub fn start(&self) -> Result<()> {
        self.start_until(|| false)
    }

    /// [`CameraPipeline::start`] that gives up when `interrupted()` turns true while it waits
    /// for the first frame (a Ctrl-C in a binding): the bus is stopped and
    /// [`Error::State`] says so.
    pub fn start_until(&self, interrupted: impl Fn() -> bool) -> Result<()> {
        let inner = &self.inner;
        {
            let st = lock(&inner.status);
            if st.started && matches!(st.state, BusState::Playing) {
                return Ok(());
            }
        }
        inner.stopping.clear();
        {
            let mut st = lock(&inner.status);
            st.last_error = None;
            st.missing.clear();
            st.state = BusState::Playing;
        }
        {
            let mut src = lock(&inner.source);
            if src.built.is_none() {
                drop(src);
                inner.install_source()?;
                src = lock(&inner.source);
            }
            inner.start_pusher(&mut src)?;
        }
        self.spawn_bus_thread()?;
        let frames_before = inner.stamper.frames();
        let topology = inner.tees.topology_exclusive();
        if let Err(e) = inner.pipeline.set_state(gst::State::Playing) {
            drop(topology);
            let why = inner.pop_error_text().unwrap_or_else(|| e.to_string());
            return Err(self.fail_start(Error::Source(format!("{}: {why}", inner.spec.describe()))));
        }
        if let Some(bin) = inner.current_source_bin() {
            if let Err(e) = inner.set_source_state(&bin, gst::State::Playing) {
                drop(topology);
                return Err(self.fail_start(e));
            }
        }
        drop(topology);
        let deadline = Instant::now() + inner.opts.start_timeout;
        loop {
            if inner.stamper.frames() > frames_before {
                lock(&inner.status).started = true;
                return Ok(());
            }
            let (state, err) = {
                let st = lock(&inner.status);
                (st.state, st.last_error.clone())
            };
            if state == BusState::Error
                || (state == BusState::Eos && inner.stamper.frames() == frames_before)
            {
                let why = err.unwrap_or_else(|| "end of stream before the first frame".into());
                return Err(
                    self.fail_start(Error::Source(format!("{}: {why}", inner.spec.describe())))
                );
            }
            if matches!(inner.spec, SourceSpec::AppSrc { .. }) || self.replay_paused() {
                // Frames come from the application, or when the replay is let go: there is
                // nothing to wait for.
                lock(&inner.status).started = true;
                return Ok(());
            }
            if Instant::now() > deadline {
                return Err(self.fail_start(Error::Source(format!(
                    "{}: no frame within {:.1} s",
                    inner.spec.describe(),
                    inner.opts.start_timeout.as_secs_f64()
                ))));
            }
            if interrupted() {
                return Err(self.fail_start(Error::State(format!(
                    "{}: start interrupted while waiting for the first frame",
                    inner.spec.describe()
                ))));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    /// Records why `start` failed (state `Error`, `last_error`), stops, and hands the error back.
    fn fail_start(&self, e: Error) -> Error {
        {
            let mut st = lock(&self.inner.status);
            st.state = BusState::Error;
            st.last_error = Some(e.to_string());
        }
        let _ = self.stop();
        e
    }

    /// Pauses the pipeline (live sources stop producing).
    pub fn pause(&self) -> Result<()> {
        let _topology = self.inner.tees.topology_exclusive();
        if let Some(bin) = self.inner.current_source_bin() {
            self.inner.set_source_state(&bin, gst::State::Paused)?;
        }
        self.inner.pipeline.set_state(gst::State::Paused)?;
        lock(&self.inner.status).state = BusState::Paused;
        Ok(())
    }

    /// The topic an MCAP source replays (the one found when none was named); `None` for other
    /// sources.
    pub fn replay_topic(&self) -> Option<String> {
        lock(&self.inner.source)
            .recording
            .as_ref()
            .map(|r| r.topic().to_string())
    }

    /// Holds an MCAP replay before its next frame (`true`) or lets it play on (`false`); after
    /// a pause the recording's timing starts again from the frame it held. [`Error::State`]
    /// for other sources.
    pub fn set_replay_paused(&self, paused: bool) -> Result<()> {
        let mut src = lock(&self.inner.source);
        if src.recording.is_none() {
            return Err(Error::State(format!(
                "{} is not a replay: only MCAP sources pause",
                self.inner.spec.describe()
            )));
        }
        src.replay_paused = paused;
        if let Some(p) = &src.replay {
            p.set_held(paused);
        }
        Ok(())
    }

    /// Whether an MCAP replay is held ([`CameraPipeline::set_replay_paused`]); `false` for
    /// other sources.
    pub fn replay_paused(&self) -> bool {
        let src = lock(&self.inner.source);
        src.recording.is_some() && src.replay_paused
    }

    /// Stops the pipeline and detaches every branch. Idempotent.
    pub fn stop(&self) -> Result<()> {
        let inner = &self.inner;
        inner.stopping.set();
        {
            let mut src = lock(&inner.source);
            if let Some(mut p) = src.pusher.take() {
                p.stop();
            }
            if let Some(mut p) = src.replay.take() {
                p.stop();
            }
            src.restart_at = None;
        }
        if !inner.tees.settle(TEARDOWN_WAIT) {
            gst::warning!(
                CAT,
                "stop: detached branches still tearing down after {:?}; going on",
                TEARDOWN_WAIT
            );
        }
        let res = {
            let _topology = inner.tees.topology_exclusive();
            if let Some(bin) = inner.current_source_bin() {
                let _ = bin.set_state(gst::State::Null);
            }
            inner.pipeline.set_state(gst::State::Null)
        };
        inner.tees.detach_all();
        if !inner.tees.settle(TEARDOWN_WAIT) {
            gst::warning!(
                CAT,
                "stop: {} branch bin(s) not torn down after {:?} (a consumer holding frames?)",
                inner.tees.pending(),
                TEARDOWN_WAIT
            );
        }
        if let Some(t) = lock(&self.bus_thread).take() {
            let _ = t.join();
        }
        {
            let mut st = lock(&inner.status);
            if st.state != BusState::Error {
                st.state = BusState::Stopped;
            }
            st.started = false;
        }
        res.map(|_| ()).map_err(Error::from)
    }

    fn spawn_bus_thread(&self) -> Result<()> {
        let mut slot = lock(&self.bus_thread);
        if slot.is_some() {
            return Ok(());
        }
        let weak = Arc::downgrade(&self.inner);
        let bus = self
            .inner
            .pipeline
            .bus()
            .ok_or_else(|| Error::Gst("pipeline without bus".into()))?;
        let t = std::thread::Builder::new()
            .name("openral-bus".into())
            .spawn(move || bus_loop(weak, bus))
            .map_err(|e| Error::Gst(format!("cannot start bus thread: {e}")))?;
        *slot = Some(t);
        Ok(())
    }

    /// Attaches a branch (see [`TeeManager::attach`]).
    pub fn attach(&self, spec: BranchSpec) -> Result<Branch> {
        self.inner.tees.attach(spec)
    }

    /// Detaches a branch (see [`TeeManager::detach`]).
    pub fn detach(&self, branch: &Branch) -> Result<()> {
        self.inner.tees.detach(branch)
    }

    /// The branches attached now.
    pub fn branches(&self) -> Vec<Branch> {
        self.inner.tees.branches()
    }

    /// Waits until detached branches are fully torn down (see [`TeeManager::settle`]).
    pub fn settle(&self, timeout: Duration) -> bool {
        self.inner.tees.settle(timeout)
    }

    /// The policy leg.
    pub fn policy(&self) -> &Leg {
        &self.inner.policy
    }

    /// The observability leg.
    pub fn observability(&self) -> &Leg {
        &self.inner.observability
    }

    /// The sensor id.
    pub fn sensor_id(&self) -> &str {
        &self.inner.sensor_id
    }

    /// The source spec.
    pub fn source(&self) -> &SourceSpec {
        &self.inner.spec
    }

    /// Buffers the source has produced so far (the next sequence number).
    pub fn source_frames(&self) -> u64 {
        self.inner.stamper.frames()
    }

    /// Mean CPU time (µs) the source's streaming thread spends per frame since the last reset:
    /// producing the frame plus the tee's fan-out to every leg and branch.
    pub fn source_cpu_per_frame_us(&self) -> f64 {
        let c = lock(&self.inner.stamper.cpu);
        if c.frames == 0 {
            0.0
        } else {
            c.total_ns as f64 / c.frames as f64 / 1e3
        }
    }

    /// Starts a new window for [`Self::source_cpu_per_frame_us`].
    pub fn reset_source_cpu(&self) {
        *lock(&self.inner.stamper.cpu) = SourceCpu::default();
    }

    /// The bus's state.
    pub fn state(&self) -> BusState {
        lock(&self.inner.status).state
    }

    /// The last fatal error, if any.
    pub fn last_error(&self) -> Option<String> {
        lock(&self.inner.status).last_error.clone()
    }

    /// The next event, waiting up to `timeout`.
    pub fn next_event(&self, timeout: Duration) -> Option<BusEvent> {
        let inner = &self.inner;
        let deadline = Instant::now() + timeout;
        let mut ev = lock(&inner.events);
        loop {
            if let Some(e) = ev.pop_front() {
                return Some(e);
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            ev = match inner.events_cv.wait_timeout(ev, deadline - now) {
                Ok((g, _)) => g,
                Err(p) => p.into_inner().0,
            };
        }
    }

    /// Pushes one frame into an `AppSrc` source: `data` holds `height` rows of `row_bytes`
    /// (at least `width * channels`) bytes each.
    pub fn push(
        &self,
        data: &[u8],
        height: usize,
        width: usize,
        channels: usize,
        row_bytes: usize,
        capture_ns: Option<u64>,
    ) -> Result<()> {
        let SourceSpec::AppSrc {
            width: w,
            height: h,
            format,
            ..
        } = &self.inner.spec
        else {
            return Err(Error::State("push() needs an appsrc source".into()));
        };
        if capture_ns == Some(u64::MAX) {
            // GStreamer's "no time" value: not a capture time a frame can carry.
            return Err(Error::Frame(format!(
                "capture_ns {} is out of range (0..{})",
                u64::MAX,
                u64::MAX
            )));
        }
        let c = format.channels().unwrap_or(0);
        if (height, width, channels) != (*h as usize, *w as usize, c) {
            return Err(Error::Frame(format!(
                "expected a {}x{}x{c} uint8 frame ({format}), got {height}x{width}x{channels}",
                h, w
            )));
        }
        let mut buffer = packed_buffer(*format, *w, *h, data, row_bytes)?;
        if let Some(c) = capture_ns {
            if let Some(b) = buffer.get_mut() {
                add_capture_time(b, c);
            }
        }
        let appsrc = lock(&self.inner.source)
            .built
            .as_ref()
            .and_then(|b| b.appsrc.clone())
            .ok_or_else(|| Error::State("the appsrc is not built".into()))?;
        match appsrc.push_buffer(buffer) {
            Ok(_) => Ok(()),
            Err(gst::FlowError::Flushing) => Err(Error::State(
                "the bus is not started: call start() first".into(),
            )),
            Err(gst::FlowError::Eos) => Err(Error::State("the appsrc has ended".into())),
            Err(e) => Err(Error::Gst(format!("push failed: {e:?}"))),
        }
    }

    /// Ends an `AppSrc` source's stream.
    pub fn end_of_stream(&self) -> Result<()> {
        let appsrc = lock(&self.inner.source)
            .built
            .as_ref()
            .and_then(|b| b.appsrc.clone());
        match appsrc {
            Some(a) => a
                .end_of_stream()
                .map(|_| ())
                .map_err(|e| Error::Gst(format!("{e:?}"))),
            None => Err(Error::State(
                "end_of_stream() needs an appsrc or images source".into(),
            )),
        }
    }

    /// The underlying GStreamer pipeline (for inspection; don't change its topology).
    pub fn gst_pipeline(&self) -> &gst::Pipeline {
        &self.inner.pipeline
    }

    /// The camera tee.
    pub fn tee(&self) -> &gst::Element {
        &self.inner.tee
    }

    /// What the tee carries.
    pub fn memory(&self) -> Memory {
        self.inner.opts.memory
    }
}

impl Drop for CameraPipeline {
    fn drop(&mut self) {
        let _ = self.stop();
    }
}

impl Inner {
    fn push_event(&self, kind: EventKind, message: String, origin: String, branch: Option<String>) {
        let mut ev = lock(&self.events);
        if ev.len() >= EVENT_LOG {
            ev.pop_front();
        }
        ev.push_back(BusEvent {
            kind,
            message,
            origin,
            branch,
            at_ns: unix_now_ns(),
        });
        drop(ev);
        self.events_cv.notify_all();
    }

    fn reconnects(&self) -> bool {
        self.opts.reconnect.unwrap_or_else(|| self.spec.is_live())
            && !matches!(
                self.spec,
                SourceSpec::AppSrc { .. } | SourceSpec::Images { .. } | SourceSpec::Mcap { .. }
            )
    }

    fn pop_error_text(&self) -> Option<String> {
        let bus = self.pipeline.bus()?;
        while let Some(msg) = bus.pop_filtered(&[gst::MessageType::Error]) {
            if let gst::MessageView::Error(e) = msg.view() {
                return Some(e.error().to_string());
            }
        }
        None
    }

    /// Builds the source bin, links it to the tee and syncs its state.
    fn install_source(&self) -> Result<()> {
        let built = build_source(&self.spec)?;
        let bin = built.bin.clone();
        self.pipeline.add(&bin)?;
        let src = bin
            .static_pad("src")
            .ok_or_else(|| Error::Gst("source bin without src pad".into()))?;
        src.link(&self.head)
            .map_err(|e| Error::Gst(format!("cannot link source: {e:?}")))?;
        let restart_on_eos =
            self.spec.loops() && matches!(self.spec, SourceSpec::Uri { .. }) || self.reconnects();
        if restart_on_eos {
            let weak = self.pipeline.downgrade();
            src.add_probe(gst::PadProbeType::EVENT_DOWNSTREAM, move |_, info| {
                let is_eos = matches!(info.event().map(|e| e.type_()), Some(gst::EventType::Eos));
                if !is_eos {
                    return gst::PadProbeReturn::Ok;
                }
                if let Some(p) = weak.upgrade() {
                    let s = gst::Structure::new_empty(RESTART_MESSAGE);
                    let _ = p.post_message(gst::message::Application::builder(s).src(&p).build());
                }
                // Consume the EOS (HANDLED): the tee must never see it, or every leg would end.
                // (Returning DROP for an event makes GStreamer 1.22 unref a NULL pointer here.)
                drop(info.take_event());
                gst::PadProbeReturn::Handled
            });
        }
        // The source bin runs its own state: the pipeline (tee, legs, branches: all
        // synchronous) never waits on a decoder's preroll, and rebuilding the source while it
        // plays never makes the rest of the pipeline lose its state.
        bin.set_locked_state(true);
        let running = self.pipeline.current_state() == gst::State::Playing;
        if running {
            if let (Some(pad), Some(clock), Some(base)) = (
                &built.offset_pad,
                self.pipeline.clock(),
                self.pipeline.base_time(),
            ) {
                // A rebuilt file source starts at running time 0: shift it to now.
                let rt = clock.time().saturating_sub(base);
                pad.set_offset(rt.nseconds() as i64);
            }
        }
        let mut st = lock(&self.source);
        st.built = Some(built);
        if running {
            self.set_source_state(&bin, gst::State::Playing)?;
            self.start_pusher(&mut st)?;
        }
        Ok(())
    }

    /// Moves the (locked) source bin to `state` on the pipeline's clock and base time.
    fn set_source_state(&self, bin: &gst::Bin, state: gst::State) -> Result<()> {
        if state > gst::State::Ready {
            if let Some(clock) = self.pipeline.clock() {
                let _ = bin.set_clock(Some(&clock));
            }
            if let Some(base) = self.pipeline.base_time() {
                bin.set_base_time(base);
            }
            bin.set_start_time(gst::ClockTime::NONE);
        }
        bin.set_state(state).map(|_| ()).map_err(|_| {
            let why = self
                .pop_error_text()
                .unwrap_or_else(|| format!("the source refused state {state:?}"));
            Error::Source(format!("{}: {why}", self.spec.describe()))
        })
    }

    fn current_source_bin(&self) -> Option<gst::Bin> {
        lock(&self.source).built.as_ref().map(|b| b.bin.clone())
    }

    fn start_pusher(&self, st: &mut SourceState) -> Result<()> {
        if st.pusher.is_some() {
            return Ok(());
        }
        if let (SourceSpec::Images { fps, looping, .. }, Some(images), Some(appsrc)) = (
            &self.spec,
            st.images.clone(),
            st.built.as_ref().and_then(|b| b.appsrc.clone()),
        ) {
            st.pusher = Some(ImagePusher::start(appsrc, images, *fps, *looping)?);
        }
        if st.replay.is_some() {
            return Ok(());
        }
        if let (
            SourceSpec::Mcap {
                looping,
                rate,
                recorded_stamps,
                ..
            },
            Some(rec),
            Some(appsrc),
        ) = (
            &self.spec,
            st.recording.clone(),
            st.built.as_ref().and_then(|b| b.appsrc.clone()),
        ) {
            st.replay = Some(McapPusher::start(
                appsrc,
                rec,
                *rate,
                *looping,
                *recorded_stamps,
                st.replay_paused,
            )?);
        }
        Ok(())
    }

    fn remove_source(&self) {
        let old = {
            let mut st = lock(&self.source);
            if let Some(mut p) = st.pusher.take() {
                p.stop();
            }
            if let Some(mut p) = st.replay.take() {
                p.stop();
            }
            st.built.take()
        };
        if let Some(old) = old {
            let _ = old.bin.set_state(gst::State::Null);
            let _ = self.pipeline.remove(&old.bin);
        }
    }

    fn schedule_restart(&self, immediate: bool) {
        let mut st = lock(&self.source);
        if st.restart_at.is_some() {
            return;
        }
        let delay = if immediate {
            Duration::ZERO
        } else {
            let factor = 1u32 << st.attempts.min(16);
            (self.opts.backoff_initial * factor).min(self.opts.backoff_max)
        };
        if !immediate {
            st.attempts += 1;
        }
        st.restart_at = Some(Instant::now() + delay);
        let attempt = st.attempts;
        drop(st);
        if !immediate {
            self.push_event(
                EventKind::Reconnecting,
                format!(
                    "reconnecting in {:.2} s (attempt {attempt})",
                    delay.as_secs_f64()
                ),
                self.spec.describe(),
                None,
            );
        }
    }

    fn run_due_restart(&self) {
        let due = {
            let st = lock(&self.source);
            st.restart_at.is_some_and(|t| Instant::now() >= t)
        };
        if !due || self.stopping.is_set() {
            return;
        }
        lock(&self.source).restart_at = None;
        let _topology = self.tees.topology();
        self.remove_source();
        match self.install_source() {
            Ok(()) => {
                lock(&self.source).frames_at_restart = Some(self.stamper.frames());
            }
            Err(e) => {
                self.push_event(
                    EventKind::SourceLost,
                    e.to_string(),
                    self.spec.describe(),
                    None,
                );
                self.schedule_restart(false);
            }
        }
    }

    fn check_reconnected(&self) {
        let mut st = lock(&self.source);
        if let Some(n) = st.frames_at_restart {
            if self.stamper.frames() > n {
                st.frames_at_restart = None;
                let was_reconnect = st.attempts > 0;
                st.attempts = 0;
                drop(st);
                if was_reconnect {
                    self.push_event(
                        EventKind::Reconnected,
                        "source producing frames again".into(),
                        self.spec.describe(),
                        None,
                    );
                }
            }
        }
    }

    fn is_source_object(&self, obj: &gst::Object) -> bool {
        let st = lock(&self.source);
        st.built.as_ref().is_some_and(|b| {
            obj == b.bin.upcast_ref::<gst::Object>() || obj.has_as_ancestor(&b.bin)
        })
    }

    /// A source error's text, led by what decoder is missing when one is (decodebin's own error
    /// says only "not-linked" or "missing a plug-in").
    fn with_missing_plugins(&self, text: String) -> String {
        let st = lock(&self.status);
        if st.missing.is_empty() {
            return text;
        }
        let why: Vec<String> = st
            .missing
            .iter()
            .map(crate::MissingPlugin::explain)
            .collect();
        format!("{} (GStreamer: {text})", why.join("; "))
    }

    fn fatal(&self, message: String, origin: String) {
        {
            let mut st = lock(&self.status);
            st.state = BusState::Error;
            st.last_error = Some(message.clone());
        }
        self.push_event(EventKind::Error, message, origin, None);
    }

    fn source_ended(&self, origin: String) {
        {
            let mut st = lock(&self.status);
            if matches!(
                st.state,
                BusState::Eos | BusState::Stopped | BusState::Error
            ) {
                return;
            }
            st.state = BusState::Eos;
        }
        self.push_event(EventKind::Eos, "end of stream".into(), origin, None);
    }

    fn handle(&self, msg: &gst::Message) {
        let origin_obj = msg.src();
        let origin = origin_obj
            .map(|o| o.path_string().to_string())
            .unwrap_or_default();
        match msg.view() {
            gst::MessageView::Error(e) => {
                let text = match e.debug() {
                    Some(d) => format!("{} ({d})", e.error()),
                    None => e.error().to_string(),
                };
                let Some(obj) = origin_obj else {
                    self.fatal(text, origin);
                    return;
                };
                if obj != self.pipeline.upcast_ref::<gst::Object>()
                    && !obj.has_as_ancestor(&self.pipeline)
                {
                    // From a source bin or branch that was already removed.
                    return;
                }
                if let Some(branch) = self.tees.branch_of(obj) {
                    branch.set_error(text.clone());
                    self.push_event(
                        EventKind::BranchError,
                        text,
                        origin,
                        Some(branch.name().to_string()),
                    );
                    return;
                }
                let text = self.with_missing_plugins(text);
                if self.is_source_object(obj) {
                    let started = lock(&self.status).started;
                    if started && self.reconnects() && !self.stopping.is_set() {
                        self.push_event(EventKind::SourceLost, text, origin, None);
                        self.schedule_restart(false);
                        return;
                    }
                }
                self.fatal(text, origin);
            }
            gst::MessageView::Element(_) => {
                let Some(missing) = crate::MissingPlugin::from_message(msg) else {
                    return;
                };
                if !missing.is_visual() {
                    return; // an audio track nobody decodes stops nothing
                }
                self.push_event(EventKind::Warning, missing.explain(), origin, None);
                let mut st = lock(&self.status);
                if !st.missing.contains(&missing) && st.missing.len() < 8 {
                    st.missing.push(missing);
                }
            }
            gst::MessageView::Warning(w) => {
                self.push_event(EventKind::Warning, w.error().to_string(), origin, None);
            }
            gst::MessageView::Eos(_) => self.source_ended(origin),
            gst::MessageView::Application(a)
                if a.structure()
                    .is_some_and(|s| s.name() == SOURCE_EOS_MESSAGE) =>
            {
                self.source_ended(origin)
            }
            gst::MessageView::Application(a)
                if a.structure().is_some_and(|s| s.name() == RESTART_MESSAGE)
                    && !self.stopping.is_set() =>
            {
                if self.spec.loops() {
                    self.push_event(
                        EventKind::Looped,
                        "playing again from the start".into(),
                        origin,
                        None,
                    );
                    self.schedule_restart(true);
                } else {
                    self.push_event(
                        EventKind::SourceLost,
                        "the live source ended".into(),
                        origin,
                        None,
                    );
                    self.schedule_restart(false);
                }
            }
            _ => {}
        }
    }
}

fn bus_loop(weak: Weak<Inner>, bus: gst::Bus) {
    loop {
        let Some(inner) = weak.upgrade() else { return };
        if inner.stopping.is_set() {
            return;
        }
        if let Some(msg) = bus.timed_pop(gst::ClockTime::from_mseconds(20)) {
            inner.handle(&msg);
        }
        inner.run_due_restart();
        inner.check_reconnected();
    }
}
