//! # teebus — the openral camera bus
//!
//! One GStreamer pipeline per camera owns the frames. Consumers attach to its tee as branches at
//! run time and detach when done; two permanent legs (policy and observability) are never
//! disturbed, whatever a branch's consumer does.
//!
//! ```no_run
//! use std::time::Duration;
//! use teebus::{BranchSpec, CameraPipeline, PipelineOptions, PixelFormat, SourceSpec};
//!
//! let source = SourceSpec::TestPattern {
//!     width: 1280, height: 720, fps: 60.0, pattern: "smpte".into(), format: PixelFormat::Rgb,
//! };
//! let bus = CameraPipeline::new(source, PipelineOptions::default())?;
//! bus.start()?;
//! let mut spec = BranchSpec::new("det", PixelFormat::Rgb);
//! spec.width = Some(640);
//! spec.height = Some(640);
//! let branch = bus.attach(spec)?;
//! if let Some(frame) = branch.pull(Duration::from_secs(1))? {
//!     println!("frame {} {}x{}", frame.seq, frame.width, frame.height);
//! }
//! bus.detach(&branch)?;
//! assert_eq!(bus.policy().stats().gaps, 0);
//! bus.stop()?;
//! # Ok::<(), teebus::Error>(())
//! ```
//!
//! # Modules
//!
//! | module | what it holds |
//! |---|---|
//! | `pipeline` | [`CameraPipeline`]: building the pipeline (source, tee, permanent legs) and its public methods; [`PipelineOptions`] |
//! | `supervise` | the source's supervision: installing and removing the source bin, restart scheduling and backoff, reconnect, missing plugins, fatal and ended states |
//! | `busloop` | the `openral-bus` thread and how it attributes each bus message |
//! | `events` | [`EventKind`], [`BusEvent`], [`BusState`] and the bounded event log |
//! | `stamper` | the tee sink probe giving each buffer its sequence number and capture time; source CPU per frame |
//! | `leg` | [`Leg`] and the one leg builder shared by the permanent legs and branches (queue, rate limit, conversion, appsink) |
//! | `rate` | [`RateSchedule`], the one rate limiter: a leg's `max_fps`, and the HTTP doors' tool calls per client |
//! | `tee` | [`TeeManager`] (attach and detach on the live tee) and the reaper thread that finishes detached branches |
//! | `branch` | [`BranchSpec`], [`Memory`], [`Resize`], and the [`Branch`] handle consumers pull from |
//! | `pinned` | page-locked host buffers for what a CUDA bus uploads from system memory (a buffer pool answering `cudaupload`'s allocation query) |
//! | `upload` | the shared CUDA context, a CUDA bus's feed (the bin between source and tee: NVDEC's CUDA NV12 passes through, system memory is converted and uploaded) and [`Feed`], what feeds the tee as it runs |
//! | `source` | [`SourceSpec`] and the source bin each one becomes |
//! | `images` | still images: decoding them once, pushing them at a rate |
//! | [`replay`] | MCAP recordings played as a source |
//! | [`cuda`], `format`, `frame`, [`meta`], `stats`, `video`, `missing`, `error` | CUDA frames, pixel formats, frames, buffer metas, counters, the MP4 writer, missing plugins, [`Error`] |
//! | `observe` | [`Observer`]: each camera's recent frames in a [`FrameRing`] (samples shared, not copied) and observations across cameras matched by capture time ([`match_times`]) |
//! | `element` | the one element factory (`make`, [`Error::MissingElement`]) and `PadProbe`, a probe id kept beside its pad |
//! | [`sync`] | the poison-tolerant [`sync::lock`] every lock of the crate goes through |
//!
//! Every probe the crate keeps on a pad is a `PadProbe` stored in the struct that owns the pad's
//! element (a leg, a branch, the built source, the pipeline) and removed at its teardown; the
//! two that are not return `Remove` themselves (a detach's IDLE probe) or last one call (an
//! attach's block). Closures given to GStreamer (probes, signals, the bus thread) hold weak
//! references to the crate's shared state, never strong ones.
//!
//! # Lock order
//!
//! Every `Mutex` and `RwLock` of the crate, outermost first. A lock may be taken while holding
//! one above it in this list, never one below it the other way round; locks marked *leaf* are
//! held alone, briefly, and never across a call that waits on a streaming thread.
//!
//! 1. `CameraPipeline::bus_thread` — `stop` joins the bus thread while holding it, so it comes
//!    before everything the bus thread takes.
//! 2. `TeeManager::topology` (`RwLock`) — shared while a bin is added, removed or changes state
//!    (attach, the reaper, a source rebuild); exclusive for state changes of the whole pipeline.
//!    GStreamer's own locks (state changes, adding and removing bins) are taken inside it.
//!    Never taken on a streaming thread.
//! 3. `Inner::source` — the source bin and its threads; held across the source bin's state
//!    changes and while starting or stopping the images / replay threads, so it may take
//!    `ImagePusher`'s stop flag and the replay's `Control` (both leaves, their threads' own).
//! 4. `Inner::status` — *leaf*.
//! 5. the event log (`EventLog::events`, with its condvar) — *leaf*.
//! 6. `TeeManager::branches` — *leaf*: detach takes the branch out of the map before any
//!    GStreamer call.
//! 7. a branch's `BranchInner::pads` (tee pad and probes) — *leaf*, taken inside `topology` at
//!    attach; and `BranchInner::error` — *leaf*.
//! 8. the reaper's `tx`, `pending` (with its condvar) and `thread` — *leaves*; its thread
//!    takes `topology` shared, then `pending` after letting it go.
//! 9. a branch's on-demand converter (`OnDemand::chain`), held across one conversion on the
//!    puller's thread (its private pipeline's push never waits: its appsink drops), then the
//!    converter's error text (`Chain::error`, *leaf*) inside it; detach takes the converter
//!    holding no lock above.
//! 10. on streaming threads: `Stamper::state`, then `Stamper::cpu` inside it; a leg's rate
//!     limit schedule and `ArrivalCounter::state` — *leaves*, taken in probes, never held across
//!     anything that waits; a `PinnedPool`'s `host` and `layout` — *leaves*, taken while it is
//!     configured or allocates a buffer.
//!
//! Never hold one of these while waiting on a GStreamer lock that a streaming thread may hold
//! while it waits for us (the rule of gst-plugins-rs): the only GStreamer calls made under one
//! are those listed above.

mod branch;
mod busloop;
mod convert;
pub mod cuda;
pub mod defaults;
mod element;
mod error;
mod events;
mod format;
mod frame;
mod images;
mod leg;
mod limits;
pub mod meta;
mod missing;
mod observe;
mod ondemand;
mod pinned;
mod pipeline;
mod rate;
pub mod replay;
mod source;
mod sourcecheck;
mod sourcespec;
mod stamper;
mod state;
mod stats;
mod supervise;
mod taskpool;
/// Poison-tolerant locking (openral-base's, one copy for every crate).
pub use openral_base::priority;

/// Ends the branch threads that are idle now (each waits a while for the next branch's task
/// before it ends by itself); returns how many. For tests that count threads.
pub fn release_idle_branch_workers() -> usize {
    taskpool::workers::BRANCH.release_idle()
}
pub use openral_base::sync;
mod tee;
mod upload;
mod video;
mod wait;

pub use branch::{Branch, BranchSpec, Convert};
pub use cuda::{CudaFrame, CudaShare};
pub use defaults::BRANCH_QUEUE_BYTES;
pub use element::has_element;
pub use error::{Error, Result};
pub use events::{BusEvent, BusState, EventKind};
pub use format::{
    CapsColorimetry, Colorimetry, FormatError, GstFormat, Memory, PixelFormat, Resize, YuvMatrix,
};
pub use frame::Frame;
pub use leg::Leg;
pub use limits::{raise_open_files, OpenFiles};
pub use missing::MissingPlugin;
pub use observe::{
    match_times, Absence, FrameRing, Observation, ObserveOptions, Observer, Recent,
    DEFAULT_RING_DEPTH,
};
pub use openral_base::percentile;
pub use pinned::pinned_blocks;
pub use pipeline::{
    CameraPipeline, PipelineOptions, OBSERVE_SINK, POLICY_SINK, TEE_NAME, UPLOAD_BIN,
};
pub use rate::RateSchedule;
pub use source::{cuda_decoders, decoder_for, SOURCE_BIN};
pub use sourcespec::SourceSpec;
pub use stats::{BranchStats, LegStats};
pub use tee::{TeeManager, BRANCH_PREFIX};
pub use upload::Feed;
pub use video::VideoWriter;
pub use wait::{Wait, NEAR_GRACE, NEAR_LEAD};

use std::sync::LazyLock;

pub(crate) static CAT: LazyLock<gst::DebugCategory> = LazyLock::new(|| {
    gst::DebugCategory::new(
        "openral-teebus",
        gst::DebugColorFlags::empty(),
        Some("openral camera bus"),
    )
});

/// Initialises GStreamer once per process (safe to call any number of times), and raises the
/// process's open-file limit to its hard limit ([`raise_open_files`]): dozens of buses need more
/// file descriptors than the usual soft limit of 1024.
pub fn init() -> Result<()> {
    static INIT: std::sync::OnceLock<std::result::Result<(), String>> = std::sync::OnceLock::new();
    INIT.get_or_init(|| {
        gst::init().map_err(|e| e.to_string())?;
        if let Some(l) = raise_open_files().filter(|l| l.after != l.before) {
            gst::info!(
                CAT,
                "open-file limit raised from {} to {}",
                l.before,
                l.after
            );
        }
        Ok(())
    })
    .clone()
    .map_err(Error::Init)
}

/// The GStreamer version string of the loaded library.
pub fn gstreamer_version() -> String {
    gst::version_string().to_string()
}

/// The longest wait a caller may ask for; longer ones (an infinite timeout included) are capped.
pub const MAX_WAIT: std::time::Duration = std::time::Duration::from_secs(1_000_000);

/// A caller's timeout in seconds as a wait: 0 polls, `inf` waits [`MAX_WAIT`].
///
/// # Errors
/// [`Error::Spec`] naming `what` when `seconds` is negative or NaN.
pub fn wait_time(what: &str, seconds: f64) -> Result<std::time::Duration> {
    if seconds.is_nan() || seconds < 0.0 {
        return Err(Error::Spec(format!(
            "{what} {seconds} is invalid (seconds >= 0)"
        )));
    }
    Ok(std::time::Duration::from_secs_f64(
        seconds.min(MAX_WAIT.as_secs_f64()),
    ))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn wait_time_refuses_negative_and_nan_and_caps_infinity() {
        assert_eq!(
            wait_time("timeout", 0.0).unwrap(),
            std::time::Duration::ZERO
        );
        assert_eq!(
            wait_time("timeout", 1.5).unwrap(),
            std::time::Duration::from_millis(1500)
        );
        assert_eq!(wait_time("timeout", f64::INFINITY).unwrap(), MAX_WAIT);
        for bad in [-1.0, f64::NAN, f64::NEG_INFINITY] {
            let e = wait_time("timeout", bad).unwrap_err();
            assert!(
                matches!(&e, Error::Spec(m) if m.contains("timeout")),
                "{e:?}"
            );
        }
    }
}
