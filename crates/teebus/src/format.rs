//! Pixel formats the bus speaks, and their mapping onto GStreamer's video formats.

use crate::{Error, Result};
use gst_video::VideoFormat;

/// A pixel format of frames on the bus or delivered to a branch.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// Packed 8-bit R, G, B.
    Rgb,
    /// Packed 8-bit B, G, R.
    Bgr,
    /// Packed 8-bit R, G, B, A.
    Rgba,
    /// Packed 8-bit B, G, R, A.
    Bgra,
    /// Packed 8-bit R, G, B and a padding byte.
    Rgbx,
    /// Packed 8-bit B, G, R and a padding byte.
    Bgrx,
    /// 8-bit luminance.
    Gray8,
    /// Planar Y with interleaved U/V at half resolution.
    Nv12,
    /// Planar Y, U, V (4:2:0).
    I420,
    /// JPEG-compressed frames (a branch encodes them with `jpegenc`): one buffer of bytes per
    /// frame, for images that leave the process (compressed topics, MJPEG, recordings).
    Jpeg,
}

impl PixelFormat {
    /// All formats, in the order error messages list them.
    pub const ALL: [PixelFormat; 10] = [
        PixelFormat::Rgb,
        PixelFormat::Bgr,
        PixelFormat::Rgba,
        PixelFormat::Bgra,
        PixelFormat::Rgbx,
        PixelFormat::Bgrx,
        PixelFormat::Gray8,
        PixelFormat::Nv12,
        PixelFormat::I420,
        PixelFormat::Jpeg,
    ];

    /// Parses a format name (`"RGB"`, `"bgrx"`, `"NV12"`, ...; case-insensitive).
    pub fn parse(name: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|f| f.as_str().eq_ignore_ascii_case(name))
            .ok_or_else(|| {
                let known: Vec<&str> = Self::ALL.iter().map(|f| f.as_str()).collect();
                Error::Spec(format!(
                    "unknown pixel format '{name}' (expected one of {})",
                    known.join(", ")
                ))
            })
    }

    /// The GStreamer name of the format.
    pub fn as_str(self) -> &'static str {
        match self {
            PixelFormat::Rgb => "RGB",
            PixelFormat::Bgr => "BGR",
            PixelFormat::Rgba => "RGBA",
            PixelFormat::Bgra => "BGRA",
            PixelFormat::Rgbx => "RGBx",
            PixelFormat::Bgrx => "BGRx",
            PixelFormat::Gray8 => "GRAY8",
            PixelFormat::Nv12 => "NV12",
            PixelFormat::I420 => "I420",
            PixelFormat::Jpeg => "JPEG",
        }
    }

    /// Bytes per pixel of a packed format; `None` for planar formats.
    pub fn channels(self) -> Option<usize> {
        match self {
            PixelFormat::Rgb | PixelFormat::Bgr => Some(3),
            PixelFormat::Rgba | PixelFormat::Bgra | PixelFormat::Rgbx | PixelFormat::Bgrx => {
                Some(4)
            }
            PixelFormat::Gray8 => Some(1),
            PixelFormat::Nv12 | PixelFormat::I420 | PixelFormat::Jpeg => None,
        }
    }

    /// The matching GStreamer video format.
    pub fn video_format(self) -> VideoFormat {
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

    /// Whether frames of this format are compressed bytes rather than pixels.
    pub fn is_encoded(self) -> bool {
        self == PixelFormat::Jpeg
    }

    /// The `sensor_msgs/Image` encoding that carries this format as it is (`rgb8`, `mono8`,
    /// ...); `None` where ROS has none (padded, planar and encoded formats).
    pub fn ros_encoding(self) -> Option<&'static str> {
        match self {
            PixelFormat::Rgb => Some("rgb8"),
            PixelFormat::Bgr => Some("bgr8"),
            PixelFormat::Rgba => Some("rgba8"),
            PixelFormat::Bgra => Some("bgra8"),
            PixelFormat::Gray8 => Some("mono8"),
            _ => None,
        }
    }

    /// The bus format of a `sensor_msgs/Image` encoding (see [`PixelFormat::ros_encoding`]).
    pub fn from_ros_encoding(encoding: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|p| p.ros_encoding() == Some(encoding))
    }

    /// The bus format for a GStreamer video format, if the bus speaks it.
    pub fn from_video_format(f: VideoFormat) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.video_format() == f)
    }
}

impl std::fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_is_case_insensitive_and_round_trips() {
        for f in PixelFormat::ALL {
            assert_eq!(PixelFormat::parse(f.as_str()).ok(), Some(f));
            assert_eq!(PixelFormat::parse(&f.as_str().to_lowercase()).ok(), Some(f));
            assert_eq!(PixelFormat::from_video_format(f.video_format()), Some(f));
        }
    }

    #[test]
    fn unknown_format_names_the_problem() {
        let Err(Error::Spec(msg)) = PixelFormat::parse("YUV9000") else {
            panic!("expected a spec error");
        };
        assert!(msg.contains("YUV9000") && msg.contains("RGB"), "{msg}");
    }
}
