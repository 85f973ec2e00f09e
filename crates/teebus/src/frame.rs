//! A frame delivered to a consumer: the mapped GStreamer buffer plus its identity.
//!
//! The frame keeps the buffer mapped for as long as it lives, so consumers read the pixels in
//! place (the Python binding exposes them through the buffer protocol, without a copy).

use crate::format::GstFormat;
use crate::meta::{read_identity, unix_now_ns, FrameIdentity};
use crate::{Error, PixelFormat, Result};
use std::sync::Arc;

/// One video frame, mapped read-only.
pub struct Frame {
    map: gst::MappedBuffer<gst::buffer::Readable>,
    /// Per-source sequence number.
    pub seq: u64,
    /// Presentation timestamp of the buffer, in ns, if it has one.
    pub pts_ns: Option<u64>,
    /// Capture time, ns since the Unix epoch.
    pub capture_ns: u64,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bytes per row of plane 0.
    pub stride: usize,
    /// Offset of plane 0 in the buffer.
    pub offset: usize,
    /// Pixel format.
    pub format: PixelFormat,
    /// `(offset, stride)` of each plane in the buffer (`format.planes()` of them).
    planes: [(usize, usize); 3],
    /// Width of the source frame this one was made from (before branch scaling).
    pub source_width: u32,
    /// Height of the source frame this one was made from.
    pub source_height: u32,
    /// The sensor this frame came from.
    pub sensor_id: Arc<str>,
}

impl std::fmt::Debug for Frame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frame")
            .field("seq", &self.seq)
            .field("pts_ns", &self.pts_ns)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("format", &self.format)
            .field("sensor_id", &self.sensor_id)
            .finish()
    }
}

/// What every delivered sample carries: its video info and bus format, the buffer, and the
/// identity (sequence number, capture time, source size) the tee's stamping probe gave it.
pub(crate) struct SampleParts {
    /// Raw video's layout; `None` for encoded frames (JPEG), which are one run of bytes.
    pub info: Option<gst_video::VideoInfo>,
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    pub buffer: gst::Buffer,
    pub id: FrameIdentity,
    pub pts_ns: Option<u64>,
    /// The stamped capture time, or now for a buffer the stamping probe never saw.
    pub capture_ns: u64,
}

/// Splits a sample pulled from an appsink into [`SampleParts`].
pub(crate) fn sample_parts(sample: &gst::Sample) -> Result<SampleParts> {
    let caps = sample
        .caps()
        .ok_or_else(|| Error::Gst("sample without caps".into()))?;
    let structure = caps
        .structure(0)
        .ok_or_else(|| Error::Gst("sample caps are empty".into()))?;
    let (info, format, width, height) = if structure.name() == "image/jpeg" {
        let dim = |f: &str| {
            structure
                .get::<i32>(f)
                .ok()
                .and_then(|v| u32::try_from(v).ok())
        };
        let (Some(w), Some(h)) = (dim("width"), dim("height")) else {
            return Err(Error::Gst(format!("JPEG caps without a size: {caps}")));
        };
        (None, PixelFormat::Jpeg, w, h)
    } else {
        let info = gst_video::VideoInfo::from_caps(caps)
            .map_err(|e| Error::Gst(format!("sample caps are not raw video: {e}")))?;
        let format = PixelFormat::from_video_format(info.format()).ok_or_else(|| {
            Error::Spec(format!(
                "frame format {:?} is not a bus format",
                info.format()
            ))
        })?;
        let (w, h) = (info.width(), info.height());
        (Some(info), format, w, h)
    };
    let buffer = sample
        .buffer_owned()
        .ok_or_else(|| Error::Gst("sample without buffer".into()))?;
    let id = read_identity(&buffer).unwrap_or_default();
    let pts_ns = buffer.pts().map(|t| t.nseconds());
    let capture_ns = if id.capture_ns > 0 {
        id.capture_ns
    } else {
        unix_now_ns()
    };
    Ok(SampleParts {
        info,
        width,
        height,
        format,
        buffer,
        id,
        pts_ns,
        capture_ns,
    })
}

impl Frame {
    /// Wraps a sample pulled from an appsink.
    pub fn from_sample(sample: &gst::Sample, sensor_id: Arc<str>) -> Result<Frame> {
        let p = sample_parts(sample)?;
        let id = p.id;
        let mut planes = [(0usize, 0usize); 3];
        match &p.info {
            Some(info) => {
                for (i, plane) in planes.iter_mut().enumerate().take(info.n_planes() as usize) {
                    *plane = (info.offset()[i], info.stride()[i].max(0) as usize);
                }
            }
            None => planes[0] = (0, p.buffer.size()), // encoded: one run of bytes
        }
        if let Some(vmeta) = p.buffer.meta::<gst_video::VideoMeta>() {
            let n = (vmeta.n_planes() as usize).min(planes.len());
            for (i, plane) in planes.iter_mut().enumerate().take(n) {
                *plane = (vmeta.offset()[i], vmeta.stride()[i].max(0) as usize);
            }
        }
        let (offset, stride) = planes[0];
        let map = p
            .buffer
            .into_mapped_buffer_readable()
            .map_err(|_| Error::Gst("could not map buffer".into()))?;
        let frame = Frame {
            map,
            seq: id.seq,
            pts_ns: p.pts_ns,
            capture_ns: p.capture_ns,
            width: p.width,
            height: p.height,
            stride,
            offset,
            format: p.format,
            planes,
            source_width: if id.source_width > 0 {
                id.source_width
            } else {
                p.width
            },
            source_height: if id.source_height > 0 {
                id.source_height
            } else {
                p.height
            },
            sensor_id,
        };
        if let Some(c) = frame.format.channels() {
            let need = frame.offset
                + frame.stride * (frame.height as usize).saturating_sub(1)
                + frame.width as usize * c;
            if frame.map.len() < need {
                return Err(Error::Gst(format!(
                    "buffer of {} bytes is too small for {}x{} {} (stride {})",
                    frame.map.len(),
                    frame.width,
                    frame.height,
                    frame.format,
                    frame.stride
                )));
            }
        }
        Ok(frame)
    }

    /// A frame made from packed pixels that did not come through a bus (a still, a simulator's
    /// render, a test's array): `pixels` holds `height` rows of `stride` bytes (the last row may
    /// end after its `width` pixels), with the identity the caller gives it. One copy, into the
    /// frame's own buffer; a bus frame needs none.
    pub fn from_pixels(
        pixels: Vec<u8>,
        width: u32,
        height: u32,
        stride: usize,
        format: PixelFormat,
        id: FrameIdentity,
        sensor_id: Arc<str>,
    ) -> Result<Frame> {
        let Some(c) = format.channels() else {
            return Err(Error::Frame(format!(
                "a frame made from pixels takes a packed format, not {format}"
            )));
        };
        let row = width as usize * c;
        let need = stride * (height as usize).saturating_sub(1) + row;
        if width == 0 || height == 0 || stride < row || pixels.len() < need {
            return Err(Error::Frame(format!(
                "{} bytes with stride {stride} do not hold {width}x{height} {format}",
                pixels.len()
            )));
        }
        crate::init()?;
        let map = gst::Buffer::from_mut_slice(pixels)
            .into_mapped_buffer_readable()
            .map_err(|_| Error::Gst("could not map buffer".into()))?;
        let source = |v: u32, own: u32| if v > 0 { v } else { own };
        Ok(Frame {
            map,
            seq: id.seq,
            pts_ns: None,
            capture_ns: if id.capture_ns > 0 {
                id.capture_ns
            } else {
                unix_now_ns()
            },
            width,
            height,
            stride,
            offset: 0,
            format,
            planes: [(0, stride), (0, 0), (0, 0)],
            source_width: source(id.source_width, width),
            source_height: source(id.source_height, height),
            sensor_id,
        })
    }

    /// The pixels: for packed formats, plane 0 from its first byte to the end of its last row;
    /// for planar formats, the whole buffer.
    pub fn data(&self) -> &[u8] {
        match self.format.channels() {
            Some(c) => {
                let end = self.offset
                    + self.stride * (self.height as usize).saturating_sub(1)
                    + self.width as usize * c;
                &self.map[self.offset..end]
            }
            None => self.map.as_slice(),
        }
    }

    /// Plane `i` of a raw frame: its bytes from its first row to the end of the buffer, and its
    /// stride; `None` past the format's planes (an NV12 frame has two: Y, then interleaved UV).
    pub fn plane(&self, i: usize) -> Option<(&[u8], usize)> {
        if i >= self.format.planes() || self.format.is_encoded() {
            return None;
        }
        let (offset, stride) = *self.planes.get(i)?;
        Some((self.map.get(offset..)?, stride))
    }

    /// Age of the frame now (capture → now), in µs.
    pub fn age_us(&self) -> u64 {
        unix_now_ns().saturating_sub(self.capture_ns) / 1000
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_pixels_keeps_the_rows_and_the_identity() {
        let id = FrameIdentity {
            seq: 7,
            capture_ns: 42,
            source_width: 8,
            source_height: 0,
        };
        let px: Vec<u8> = (0..2 * 4 * 3 + 2).map(|v| v as u8).collect();
        let f = Frame::from_pixels(px, 2, 2, 4 * 3 + 2, PixelFormat::Rgb, id, "cam1".into())
            .expect("a 2x2 RGB frame with padded rows");
        assert_eq!((f.seq, f.capture_ns, f.stride), (7, 42, 14));
        assert_eq!((f.source_width, f.source_height), (8, 2));
        assert_eq!(f.data().len(), 14 + 6);
        assert_eq!(&f.data()[14..17], &[14, 15, 16]);
        let unstamped = FrameIdentity::default();
        let now = Frame::from_pixels(vec![0; 3], 1, 1, 3, PixelFormat::Rgb, unstamped, "c".into());
        assert!(now.expect("one pixel").capture_ns > 0);
    }

    #[test]
    fn from_pixels_refuses_what_does_not_fit() {
        let id = FrameIdentity::default();
        for (len, w, h, stride, fmt) in [
            (5, 2, 1, 6, PixelFormat::Rgb),
            (6, 2, 1, 5, PixelFormat::Rgb),
            (0, 0, 0, 0, PixelFormat::Rgb),
            (6, 2, 2, 2, PixelFormat::Nv12),
        ] {
            let got = Frame::from_pixels(vec![0; len], w, h, stride, fmt, id, "c".into());
            assert!(matches!(got, Err(Error::Frame(_))), "{len} {w}x{h} {fmt}");
        }
    }
}
