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

pub mod cuda;
mod error;
mod format;
mod frame;
pub mod meta;
mod missing;
mod pipeline;
pub mod replay;
mod source;
mod stats;
mod tee;
mod video;

pub use cuda::{CudaFrame, CudaShare};
pub use error::{Error, Result};
pub use format::{PixelFormat, Resize};
pub use frame::Frame;
pub use missing::MissingPlugin;
pub use pipeline::{
    BusEvent, BusState, CameraPipeline, EventKind, Leg, PipelineOptions, OBSERVE_SINK, POLICY_SINK,
    TEE_NAME, UPLOAD_BIN,
};
pub use source::{SourceSpec, SOURCE_BIN};
pub use stats::{percentile, BranchStats, LegStats};
pub use tee::{Branch, BranchSpec, Memory, TeeManager, BRANCH_PREFIX, BRANCH_QUEUE_BYTES};
pub use video::VideoWriter;

use std::sync::LazyLock;

pub(crate) static CAT: LazyLock<gst::DebugCategory> = LazyLock::new(|| {
    gst::DebugCategory::new(
        "openral-teebus",
        gst::DebugColorFlags::empty(),
        Some("openral camera bus"),
    )
});

/// Initialises GStreamer once per process (safe to call any number of times).
pub fn init() -> Result<()> {
    static INIT: std::sync::OnceLock<std::result::Result<(), String>> = std::sync::OnceLock::new();
    INIT.get_or_init(|| gst::init().map_err(|e| e.to_string()))
        .clone()
        .map_err(Error::Init)
}

/// The GStreamer version string of the loaded library.
pub fn gstreamer_version() -> String {
    gst::version_string().to_string()
}

/// Whether a GStreamer element factory is installed.
pub fn has_element(factory: &str) -> bool {
    init().is_ok() && gst::ElementFactory::find(factory).is_some()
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
