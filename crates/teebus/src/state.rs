//! What a camera pipeline's parts share, below the code that acts on it: the pipeline's options
//! and element names, and [`Inner`], the state `pipeline.rs` (the public methods),
//! `busloop.rs` (the bus thread), `supervise.rs` (the source's supervision) and `upload.rs`
//! (a CUDA bus's feed) all work on. Each of those files adds its own `impl Inner` block; none of
//! them imports another's.
//!
//! Locks: `Inner::source`, `Inner::status` and the event log's; their order is the crate's
//! (see `# Lock order` in lib.rs).

use crate::cuda::CudaShare;
use crate::element::PadProbe;
use crate::events::EventLog;
use crate::format::Memory;
use crate::images::{ImagePusher, StillImage};
use crate::leg::Leg;
use crate::replay::{McapPusher, Recording};
use crate::source::BuiltSource;
use crate::stamper::Stamper;
use crate::sync::StopFlag;
use crate::tee::TeeManager;
use crate::{events::BusState, PixelFormat, SourceSpec};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Name of the camera tee.
pub const TEE_NAME: &str = "openral_cam_tee";
/// Name of a CUDA bus's upload bin (source → device memory, before the tee).
pub const UPLOAD_BIN: &str = "openral_upload";

/// Options of a camera pipeline.
#[derive(Clone, Debug)]
pub struct PipelineOptions {
    /// Identifier of the camera, carried by every frame (`frame_id` downstream).
    pub sensor_id: String,
    /// Pixel format of the policy leg's frames (and the observability leg's); with
    /// `policy_memory` cuda, the observability leg's only (the policy leg then delivers the
    /// tee's `device_format`).
    pub policy_format: PixelFormat,
    /// What the policy leg delivers: [`Memory::System`] (frames on the host, downloaded and
    /// converted to `policy_format`) or, on a CUDA bus only, [`Memory::Cuda`]: the tee's device
    /// frame as it is (`device_format`), nothing downloaded, pulled with
    /// [`crate::Leg::latest_cuda`]. The observability leg stays in system memory.
    pub policy_memory: Memory,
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
    /// The pixel format of a CUDA bus's device frames (NV12 by default, or RGBA, BGRA, RGBx,
    /// BGRx). On NV12, frames an NVDEC decoder writes into CUDA memory reach the tee as they
    /// are; see `upload.rs`.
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
            policy_memory: Memory::System,
            observability_fps: Some(10.0),
            reconnect: None,
            start_timeout: Duration::from_secs(10),
            backoff_initial: Duration::from_millis(250),
            backoff_max: Duration::from_secs(8),
            memory: Memory::System,
            device_format: crate::defaults::DEVICE_FORMAT,
            cuda: None,
        }
    }
}

/// What the pipeline, its bus thread and its source supervision share.
pub(crate) struct Inner {
    pub spec: SourceSpec,
    pub opts: PipelineOptions,
    pub sensor_id: Arc<str>,
    pub pipeline: gst::Pipeline,
    pub tee: gst::Element,
    /// Where the source bin links: the upload bin's sink on a CUDA bus, else the tee's.
    pub head: gst::Pad,
    pub tees: TeeManager,
    pub policy: Leg,
    pub observability: Leg,
    pub stamper: Arc<Stamper>,
    /// The stamping probe on the tee's sink pad, removed with the pipeline.
    pub _stamp_probe: Option<PadProbe>,
    /// A CUDA bus's probe handing page-locked buffers to what `cudaupload` uploads, removed
    /// with the pipeline.
    pub _pinned_probe: Option<PadProbe>,
    pub source: Mutex<SourceState>,
    pub status: Mutex<Status>,
    pub events: EventLog,
    pub stopping: StopFlag,
}

/// The source bin and everything that feeds or restarts it (`Inner::source`).
#[derive(Default)]
pub(crate) struct SourceState {
    pub built: Option<BuiltSource>,
    pub images: Option<Arc<Vec<StillImage>>>,
    pub pusher: Option<ImagePusher>,
    pub recording: Option<Recording>,
    pub replay: Option<McapPusher>,
    /// The replay holds before its next frame (kept across source restarts).
    pub replay_paused: bool,
    pub restart_at: Option<Instant>,
    pub attempts: u32,
    pub frames_at_restart: Option<u64>,
    /// The restart follows an error on a CUDA bus: its upload bin goes through NULL too.
    pub cycle_feed: bool,
}

/// Where the bus is and why (`Inner::status`).
pub(crate) struct Status {
    pub state: BusState,
    pub last_error: Option<String>,
    pub started: bool,
    /// Video decoders decodebin found missing (their words end a source error).
    pub missing: Vec<crate::MissingPlugin>,
}
