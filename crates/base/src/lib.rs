//! openral's base: what every crate of the workspace shares and none of them needs GStreamer,
//! CUDA or ONNX Runtime for.
//!
//! ```text
//!   teebus (GStreamer) ──┐
//!   detect (ONNX Runtime)┼──► openral-base: format (PixelFormat, Resize, Colorimetry),
//!   nvmm (CUDA) ─────────┘                  sync (poison-tolerant locks), percentile,
//!                                           priority (background threads' niceness)
//! ```
//!
//! `teebus` re-exports all of it (`teebus::PixelFormat` is this crate's), adds the mapping onto
//! GStreamer's video formats and caps, and turns a [`FormatError`] into its `Error::Spec`.
//!
//! ```
//! use openral_base::{percentile, PixelFormat};
//! assert_eq!(PixelFormat::parse("nv12").unwrap().planes(), 2);
//! assert_eq!(percentile(&[1, 2, 3, 4, 5], 0.5), Some(3));
//! ```

pub mod format;
pub mod priority;
pub mod sync;

pub use format::{Colorimetry, PixelFormat, Resize, YuvMatrix};

/// A format or resize name that is not one of ours; the message names it and the choices.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct FormatError(pub String);

/// The `p`-th quantile (0..=1) of `sorted` (ascending): the sample at the rounded rank
/// `p × (n − 1)` (half away from zero), as every openral statistic reports it, Rust's and
/// Python's (the binding's `percentile` is this one); `None` for no samples.
pub fn percentile<T: Copy>(sorted: &[T], p: f64) -> Option<T> {
    let last = sorted.len().checked_sub(1)?;
    let i = (last as f64 * p.clamp(0.0, 1.0)).round() as usize;
    sorted.get(i.min(last)).copied()
}

#[cfg(test)]
mod tests {
    use super::percentile;

    #[test]
    fn percentile_is_the_rounded_rank() {
        assert_eq!(percentile::<u64>(&[], 0.5), None);
        assert_eq!(percentile(&[7], 0.99), Some(7));
        let v: Vec<u64> = (1..=100).collect();
        assert_eq!(percentile(&v, 0.5), Some(51)); // rank 49.5 rounds to 50
        assert_eq!(percentile(&v, 0.99), Some(99));
        assert_eq!(percentile(&v, 1.0), Some(100));
        assert_eq!(percentile(&v, 2.0), Some(100));
        // Half ranks round away from zero (not to even): rank 2.5 of six samples is the 4th.
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 0.5), Some(4.0));
    }
}
