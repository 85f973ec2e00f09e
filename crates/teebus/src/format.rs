//! The shape of frames on GStreamer's side: openral-base's [`PixelFormat`] as GStreamer's video
//! formats ([`GstFormat`]) and a frame's [`Colorimetry`] read from its caps exactly as
//! GStreamer's `videoconvert` reads it ([`CapsColorimetry`]), so the GPU kernel converts NV12 as a
//! CPU branch would. The types themselves live in openral-base (no GStreamer there, so `detect`
//! builds without it); this crate re-exports them.

use gst_video::VideoFormat;
pub use openral_base::format::{Colorimetry, PixelFormat, Resize, YuvMatrix};
pub use openral_base::FormatError;

/// [`PixelFormat`] as GStreamer's video formats.
pub trait GstFormat: Sized {
    /// The matching GStreamer video format.
    fn video_format(self) -> VideoFormat;
    /// The bus format for a GStreamer video format, if the bus speaks it.
    fn from_video_format(f: VideoFormat) -> Option<Self>;
}

impl GstFormat for PixelFormat {
    fn video_format(self) -> VideoFormat {
        match self {
            PixelFormat::Rgb => VideoFormat::Rgb,
            PixelFormat::Bgr => VideoFormat::Bgr,
            PixelFormat::Rgba => VideoFormat::Rgba,
            PixelFormat::Bgra => VideoFormat::Bgra,
            PixelFormat::Rgbx => VideoFormat::Rgbx,
            PixelFormat::Bgrx => VideoFormat::Bgrx,
            PixelFormat::Gray8 => VideoFormat::Gray8,
            PixelFormat::Nv12 => VideoFormat::Nv12,
            PixelFormat::I420 => VideoFormat::I420,
            PixelFormat::Jpeg => VideoFormat::Encoded,
        }
    }

    fn from_video_format(f: VideoFormat) -> Option<Self> {
        PixelFormat::ALL.into_iter().find(|p| p.video_format() == f)
    }
}

/// A frame's [`Colorimetry`] as GStreamer reads it.
pub trait CapsColorimetry: Sized {
    /// The colorimetry GStreamer converts a frame of this video info with: the caps'
    /// `colorimetry` field as `GstVideoInfo` parsed it, which is itself GStreamer's default when
    /// the caps have none (BT.709 above 576 lines, BT.601 otherwise; limited range). A matrix
    /// that is not a YUV one (unknown, RGB) takes that default too.
    fn from_video_info(info: &gst_video::VideoInfo) -> Self;
    /// [`CapsColorimetry::from_video_info`] of raw YUV video caps; `None` for other caps (RGB,
    /// encoded, not video).
    fn from_caps(caps: &gst::CapsRef) -> Option<Self>;
}

impl CapsColorimetry for Colorimetry {
    fn from_video_info(info: &gst_video::VideoInfo) -> Colorimetry {
        use gst_video::{VideoColorMatrix as M, VideoColorRange as R};
        let c = info.colorimetry();
        let matrix = match c.matrix() {
            M::Bt601 => YuvMatrix::Bt601,
            M::Bt709 => YuvMatrix::Bt709,
            M::Bt2020 => YuvMatrix::Bt2020,
            M::Smpte240m => YuvMatrix::Smpte240m,
            M::Fcc => YuvMatrix::Fcc,
            _ if info.height() > 576 => YuvMatrix::Bt709,
            _ => YuvMatrix::Bt601,
        };
        Colorimetry {
            matrix,
            full_range: c.range() == R::Range0_255,
        }
    }

    fn from_caps(caps: &gst::CapsRef) -> Option<Colorimetry> {
        let info = gst_video::VideoInfo::from_caps(caps).ok()?;
        info.format_info()
            .is_yuv()
            .then(|| Colorimetry::from_video_info(&info))
    }
}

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
    pub fn parse(name: &str) -> crate::Result<Memory> {
        match name.to_ascii_lowercase().as_str() {
            "system" | "cpu" | "host" => Ok(Memory::System),
            "cuda" | "gpu" | "device" => Ok(Memory::Cuda),
            _ => Err(crate::Error::Spec(format!(
                "memory '{name}' is invalid (one of: system, cuda)"
            ))),
        }
    }
}

/// Raw video caps of `format`, of `size` with square pixels where given (what a scaled leg or a
/// decoded still asks its `videoscale` for).
pub(crate) fn raw_caps_sized(format: PixelFormat, size: Option<(u32, u32)>) -> gst::Caps {
    let mut caps = gst::Caps::builder("video/x-raw").field("format", format.as_str());
    if let Some((w, h)) = size {
        caps = caps
            .field("width", w as i32)
            .field("height", h as i32)
            .field("pixel-aspect-ratio", gst::Fraction::new(1, 1));
    }
    caps.build()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Error;

    #[test]
    #[allow(clippy::unwrap_used)]
    fn colorimetry_is_read_from_caps_with_gstreamers_defaults() {
        crate::init().unwrap();
        let caps = |h: i32, c: Option<&str>| {
            let mut b = gst::Caps::builder("video/x-raw")
                .field("format", "NV12")
                .field("width", 64)
                .field("height", h)
                .field("framerate", gst::Fraction::new(30, 1));
            if let Some(c) = c {
                b = b.field("colorimetry", c);
            }
            Colorimetry::from_caps(&b.build()).unwrap()
        };
        // No colorimetry: GStreamer's default by frame size.
        assert_eq!(caps(1080, None), Colorimetry::BT709);
        assert_eq!(caps(480, None), Colorimetry::BT601);
        // Named ones, whatever the size.
        assert_eq!(caps(480, Some("bt709")), Colorimetry::BT709);
        assert_eq!(caps(1080, Some("bt601")), Colorimetry::BT601);
        assert_eq!(caps(1080, Some("bt2020")), Colorimetry::BT2020);
        // Full range (what jpegdec writes): range 1 = 0..255, matrix 4 = BT.601.
        let full = caps(1080, Some("1:4:0:0"));
        assert_eq!(
            full,
            Colorimetry {
                matrix: YuvMatrix::Bt601,
                full_range: true
            }
        );
        assert_eq!(full.to_string(), "bt601 full");
        assert!(Colorimetry::from_caps(&gst::Caps::builder("image/jpeg").build()).is_none());
        let rgb = gst::Caps::builder("video/x-raw")
            .field("format", "RGB")
            .field("width", 64)
            .field("height", 64)
            .build();
        assert!(Colorimetry::from_caps(&rgb).is_none());
    }

    #[test]
    fn every_format_maps_onto_a_gstreamer_format_and_back() {
        for f in PixelFormat::ALL {
            assert_eq!(PixelFormat::from_video_format(f.video_format()), Some(f));
        }
    }

    #[test]
    fn a_format_error_is_a_spec_error() {
        let Err(Error::Spec(msg)) = PixelFormat::parse("YUV9000").map_err(Error::from) else {
            panic!("expected a spec error");
        };
        assert!(msg.contains("YUV9000"), "{msg}");
    }
}
