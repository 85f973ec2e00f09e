//! The camera pipeline: one source, one tee, two permanent legs, any number of live branches.
//!
//! ```text
//!  openral_src (bin) ──► tee openral_cam_tee ──┬─► queue ! convert ! appsink   openral_policy
//!   (rebuilt on        ▲ stamping probe:       ├─► queue ! (rate) ! convert ! appsink
//!    reconnect/loop)   │ seq + capture time    │                              openral_observe
//!                                              └─► branches (TeeManager)
//! ```
//!
//! This file builds the pipeline and holds [`CameraPipeline`]'s public methods. A bus thread
//! (`openral-bus`, `busloop.rs`) reads the pipeline's bus: it attributes errors to the source, a
//! branch or the rest, and has the source rebuilt with backoff or restarted (`supervise.rs`),
//! recording everything as [`BusEvent`]s. No state change ever happens on a streaming thread.
//!
//! What the parts share ([`Inner`](crate::state), the options) is in `state.rs`, below them.
//!
//! Locks: `Inner::source`, `Inner::status`, the event log's and `CameraPipeline::bus_thread`;
//! their order is the crate's (see `# Lock order` in lib.rs).

use crate::branch::{Branch, BranchSpec};
use crate::busloop::bus_loop;
use crate::convert::LegMemory;
use crate::element::{make, static_pad};
use crate::events::{BusEvent, BusState, EventLog};
use crate::format::Memory;
use crate::images::{decode_image, StillImage};
use crate::leg::{build_permanent_leg, Leg};
pub use crate::leg::{OBSERVE_SINK, POLICY_SINK};
use crate::meta::add_capture_time;
use crate::replay::Recording;
use crate::stamper::Stamper;
use crate::state::{Inner, SourceState, Status};
pub use crate::state::{PipelineOptions, TEE_NAME, UPLOAD_BIN};
use crate::sync::{lock, StopFlag};
use crate::tee::TeeManager;
use crate::upload::{build_upload, share_cuda_context, Feed};
use crate::video::packed_buffer;
use crate::{Error, PixelFormat, Result, SourceSpec, CAT};
use gst::prelude::*;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long stopping waits for detached branches to be torn down before it goes on.
const TEARDOWN_WAIT: Duration = Duration::from_secs(5);

/// One camera's pipeline. Dropping it stops it.
pub struct CameraPipeline {
    inner: Arc<Inner>,
    bus_thread: Mutex<Option<JoinHandle<()>>>,
}

/// The options' own checks (the source's are `SourceSpec::validate`).
fn check_options(opts: &PipelineOptions) -> Result<()> {
    openral_base::priority::check_env()?;
    if opts.sensor_id.is_empty() {
        return Err(Error::Spec("sensor_id must not be empty".into()));
    }
    if opts.policy_memory == Memory::Cuda && opts.memory != Memory::Cuda {
        return Err(Error::Spec(
            "policy_memory 'cuda' needs a CUDA bus (memory 'cuda'): a system-memory bus has no \
             device frame to hand the policy"
                .into(),
        ));
    }
    if let Some(f) = opts.observability_fps {
        if !f.is_finite() || f <= 0.0 {
            return Err(Error::Spec(format!("observability_fps {f} must be > 0")));
        }
    }
    Ok(())
}

/// The still images of an `Images` source, decoded once; `None` for other sources.
fn decode_stills(
    spec: &SourceSpec,
    opts: &PipelineOptions,
) -> Result<Option<Arc<Vec<StillImage>>>> {
    let SourceSpec::Images {
        paths,
        width,
        height,
        ..
    } = spec
    else {
        return Ok(None);
    };
    let size = width.zip(*height);
    // On a CUDA bus each image is decoded into the device format once, so that
    // nothing is converted per frame before the upload.
    let format = match opts.memory {
        Memory::Cuda if crate::cuda::DEVICE_FORMATS.contains(&opts.device_format) => {
            opts.device_format
        }
        _ => PixelFormat::Rgb,
    };
    let decoded: Result<Vec<StillImage>> = paths
        .iter()
        .map(|p| decode_image(p, size, format))
        .collect();
    Ok(Some(Arc::new(decoded?)))
}

/// The policy leg (every frame) and the observability leg (at most `observability_fps`).
fn permanent_legs(
    pipeline: &gst::Pipeline,
    tee: &gst::Element,
    opts: &PipelineOptions,
    sensor_id: &Arc<str>,
) -> Result<(Leg, Leg)> {
    // A device policy leg takes the tee's frame as it is: the device format, no conversion.
    let policy_format = match opts.policy_memory {
        Memory::Cuda => opts.device_format,
        Memory::System => opts.policy_format,
    };
    let policy = build_permanent_leg(
        pipeline,
        tee,
        POLICY_SINK,
        policy_format,
        None,
        sensor_id.clone(),
        LegMemory {
            bus: opts.memory,
            out: opts.policy_memory,
        },
    )?;
    let observability = build_permanent_leg(
        pipeline,
        tee,
        OBSERVE_SINK,
        opts.policy_format,
        opts.observability_fps,
        sensor_id.clone(),
        LegMemory {
            bus: opts.memory,
            out: Memory::System,
        },
    )?;
    Ok((policy, observability))
}

impl CameraPipeline {
    /// Builds (but does not start) the pipeline for a source.
    pub fn new(spec: SourceSpec, opts: PipelineOptions) -> Result<CameraPipeline> {
        crate::init()?;
        spec.validate()?;
        check_options(&opts)?;
        let images = decode_stills(&spec, &opts)?;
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
        let cuda_context = share_cuda_context(&pipeline, &opts)?;
        let cuda_ready = cuda_context.is_some();
        crate::busloop::install_sync_handler(&pipeline, cuda_context);
        let tee = make("tee", Some(TEE_NAME))?;
        tee.set_property("allow-not-linked", true);
        pipeline.add(&tee)?;
        let tee_sink = static_pad(&tee, "sink", "tee")?;
        let (head, pinned_probe) = match opts.memory {
            Memory::System => (tee_sink.clone(), None),
            Memory::Cuda => build_upload(&pipeline, &tee_sink, opts.device_format, opts.cuda)?,
        };
        let (policy, observability) = permanent_legs(&pipeline, &tee, &opts, &sensor_id)?;
        let stamper = Stamper::new(&pipeline, spec.is_live());
        let stamp_probe = stamper.install(&tee_sink);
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
            _stamp_probe: stamp_probe,
            _pinned_probe: pinned_probe,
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
            events: EventLog::default(),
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
        self.inner.stamper.cpu_per_frame_us()
    }

    /// Starts a new window for [`Self::source_cpu_per_frame_us`].
    pub fn reset_source_cpu(&self) {
        self.inner.stamper.reset_cpu();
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
        self.inner.events.next(timeout)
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

    /// What feeds the tee now: the source's decoders, the tee's caps, the elements on the way
    /// that work on every frame, and whether CUDA decoders share the bus's context (see
    /// [`Feed`]).
    pub fn feed(&self) -> Feed {
        let source = self.inner.current_source_bin();
        let upload = self
            .inner
            .pipeline
            .by_name(UPLOAD_BIN)
            .and_then(|e| e.downcast::<gst::Bin>().ok());
        crate::upload::feed(
            source.as_ref(),
            upload.as_ref(),
            &self.inner.tee,
            self.inner.opts.cuda.map(|c| c.context),
        )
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
