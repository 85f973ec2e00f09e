//! Replaying a recording as a camera: the images of one MCAP topic pushed into the bus with the
//! timing they were recorded with.
//!
//! The topic carries `sensor_msgs/msg/CompressedImage` (JPEG or PNG, decoded in the source bin)
//! or `sensor_msgs/msg/Image` (`rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8`: pushed as they are),
//! in ROS 2's CDR encoding — what `openral run --record` and `ros2 bag record` with MCAP storage
//! write. Frames keep their recorded capture time (the header stamp) unless asked otherwise, so a
//! detector on the replayed bus reports the stamps of the original run.
//!
//! Pacing follows the header stamps, divided by `rate`; a gap longer than [`MAX_GAP`] in the
//! recording is shortened to it. A file cut short (a killed recorder) plays up to its last
//! readable chunk.

use crate::format::GstFormat;
use crate::meta::add_capture_time;
use crate::sync::{lock, wait, wait_timeout};
use crate::{Error, PixelFormat, Result};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Schema of compressed images.
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
/// Schema of raw images.
pub const IMAGE: &str = "sensor_msgs/msg/Image";
/// The longest pause between two replayed frames, whatever the recording's gap.
pub const MAX_GAP: Duration = Duration::from_secs(5);

/// One decoded image message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ImageMessage {
    /// Header stamp, ns since the Unix epoch (0 when the stamp is before the epoch).
    pub stamp_ns: u64,
    /// The caps of the data.
    pub kind: ImageKind,
    /// Where the image bytes are in the message.
    pub data: std::ops::Range<usize>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum ImageKind {
    Jpeg,
    Png,
    Raw {
        format: PixelFormat,
        width: u32,
        height: u32,
        step: u32,
    },
}

impl ImageKind {
    fn caps(&self) -> gst::Caps {
        match self {
            ImageKind::Jpeg => gst::Caps::builder("image/jpeg")
                .field("framerate", gst::Fraction::new(0, 1))
                .build(),
            ImageKind::Png => gst::Caps::builder("image/png")
                .field("framerate", gst::Fraction::new(0, 1))
                .build(),
            ImageKind::Raw {
                format,
                width,
                height,
                ..
            } => gst::Caps::builder("video/x-raw")
                .field("format", format.as_str())
                .field("width", *width as i32)
                .field("height", *height as i32)
                .field("framerate", gst::Fraction::new(0, 1))
                .build(),
        }
    }
}

/// A little reader of ROS 2 CDR (XCDR1: alignment relative to the end of the 4-byte
/// encapsulation header).
struct Cdr<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cdr<'a> {
    fn new(buf: &'a [u8]) -> std::result::Result<Self, String> {
        if buf.len() < 4 {
            return Err("shorter than a CDR header".into());
        }
        let little = match (buf[0], buf[1]) {
            (0, 1) | (0, 3) => true,
            (0, 0) | (0, 2) => false,
            (a, b) => return Err(format!("not CDR (encapsulation {a:#04x} {b:#04x})")),
        };
        Ok(Cdr {
            buf: &buf[4..],
            pos: 0,
            little,
        })
    }

    fn take(&mut self, n: usize, align: usize) -> std::result::Result<&'a [u8], String> {
        self.pos = self.pos.div_ceil(align) * align;
        let end = self.pos.checked_add(n).filter(|e| *e <= self.buf.len());
        let Some(end) = end else {
            return Err(format!("truncated at byte {}", self.pos + 4));
        };
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u32(&mut self) -> std::result::Result<u32, String> {
        let b: [u8; 4] = self.take(4, 4)?.try_into().map_err(|_| "u32")?;
        Ok(if self.little {
            u32::from_le_bytes(b)
        } else {
            u32::from_be_bytes(b)
        })
    }

    fn i32(&mut self) -> std::result::Result<i32, String> {
        Ok(self.u32()? as i32)
    }

    fn u8(&mut self) -> std::result::Result<u8, String> {
        Ok(self.take(1, 1)?[0])
    }

    fn string(&mut self) -> std::result::Result<String, String> {
        let n = self.u32()? as usize;
        let s = self.take(n, 1)?;
        let s = s.strip_suffix(&[0]).unwrap_or(s);
        Ok(String::from_utf8_lossy(s).into_owned())
    }

    /// A `uint8[]`: where its bytes are (offsets into the whole message).
    fn bytes(&mut self) -> std::result::Result<std::ops::Range<usize>, String> {
        let n = self.u32()? as usize;
        self.take(n, 1)?;
        Ok(4 + self.pos - n..4 + self.pos)
    }

    fn stamp_ns(&mut self) -> std::result::Result<u64, String> {
        let sec = self.i32()?;
        let nanosec = self.u32()?;
        let _frame_id = self.string()?;
        Ok(if sec < 0 {
            0
        } else {
            sec as u64 * 1_000_000_000 + u64::from(nanosec)
        })
    }
}

/// Decodes one image message of schema `schema`.
pub(crate) fn decode_image(schema: &str, data: &[u8]) -> std::result::Result<ImageMessage, String> {
    let mut r = Cdr::new(data)?;
    let stamp_ns = r.stamp_ns()?;
    if schema == COMPRESSED_IMAGE {
        let format = r.string()?.to_ascii_lowercase();
        let data = r.bytes()?;
        // image_transport's "bgr8; jpeg compressed bgr8", or just "jpeg".
        let kind = if format.contains("png") {
            ImageKind::Png
        } else if format.contains("jpeg") || format.contains("jpg") || format.is_empty() {
            ImageKind::Jpeg
        } else {
            return Err(format!(
                "compressed format '{format}' (only jpeg and png replay)"
            ));
        };
        return Ok(ImageMessage {
            stamp_ns,
            kind,
            data,
        });
    }
    let height = r.u32()?;
    let width = r.u32()?;
    let encoding = r.string()?;
    let _big_endian = r.u8()?;
    let step = r.u32()?;
    let data = r.bytes()?;
    let format = PixelFormat::from_ros_encoding(&encoding).ok_or_else(|| {
        format!("image encoding '{encoding}' (replayed: rgb8, bgr8, rgba8, bgra8, mono8)")
    })?;
    let row = width as usize * format.channels().unwrap_or(1);
    if width == 0
        || height == 0
        || (step as usize) < row
        || data.len() < step as usize * height as usize
    {
        return Err(format!(
            "a {width}x{height} {encoding} image with step {step} cannot hold {} bytes",
            data.len()
        ));
    }
    Ok(ImageMessage {
        stamp_ns,
        kind: ImageKind::Raw {
            format,
            width,
            height,
            step,
        },
        data,
    })
}

/// A recording, opened and checked: its memory map and the image channel to play.
#[derive(Clone)]
pub(crate) struct Recording {
    map: Arc<memmap2::Mmap>,
    topic: String,
    schema: String,
    path: PathBuf,
}

fn map_file(path: &Path) -> Result<memmap2::Mmap> {
    let file = std::fs::File::open(path)
        .map_err(|e| Error::Source(format!("cannot open recording {}: {e}", path.display())))?;
    // SAFETY: the map is read-only; a recording truncated or rewritten while it plays makes the
    // reader see an invalid record and stop, which it handles as the end of the recording.
    unsafe { memmap2::Mmap::map(&file) }
        .map_err(|e| Error::Source(format!("cannot map recording {}: {e}", path.display())))
}

fn stream(map: &[u8]) -> mcap::McapResult<mcap::MessageStream<'_>> {
    mcap::MessageStream::new_with_options(map, mcap::read::Options::IgnoreEndMagic.into())
}

impl Recording {
    /// Opens `path` and finds the image topic (`topic`, or the first image topic), checking
    /// that its first message decodes.
    pub(crate) fn open(path: &Path, topic: Option<&str>) -> Result<Recording> {
        let fail = |why: String| Error::Source(format!("recording {}: {why}", path.display()));
        let map = map_file(path)?;
        let messages = stream(&map).map_err(|e| fail(format!("not an MCAP file ({e})")))?;
        let mut seen = BTreeSet::new();
        for m in messages {
            let m = match m {
                Ok(m) => m,
                Err(e) if seen.is_empty() => return Err(fail(format!("not an MCAP file ({e})"))),
                Err(_) => break, // cut short: what was read is all there is
            };
            let schema = m
                .channel
                .schema
                .as_ref()
                .map(|s| s.name.clone())
                .unwrap_or_default();
            let is_image = schema == COMPRESSED_IMAGE || schema == IMAGE;
            let wanted = match topic {
                Some(t) => m.channel.topic == t,
                None => is_image,
            };
            if !wanted {
                seen.insert(format!("{} ({schema})", m.channel.topic));
                continue;
            }
            if !is_image {
                return Err(fail(format!(
                    "topic {} carries {schema}, not {COMPRESSED_IMAGE} or {IMAGE}",
                    m.channel.topic
                )));
            }
            if m.channel.message_encoding != "cdr" {
                return Err(fail(format!(
                    "topic {} is encoded as '{}', not cdr",
                    m.channel.topic, m.channel.message_encoding
                )));
            }
            decode_image(&schema, &m.data)
                .map_err(|e| fail(format!("topic {}: {e}", m.channel.topic)))?;
            return Ok(Recording {
                topic: m.channel.topic.clone(),
                schema,
                map: Arc::new(map),
                path: path.to_path_buf(),
            });
        }
        let what = topic.map_or_else(|| "no image topic".to_string(), |t| format!("no topic {t}"));
        let topics: Vec<String> = seen.into_iter().collect();
        Err(fail(if topics.is_empty() {
            format!("{what} (it has no messages)")
        } else {
            format!("{what}; its topics: {}", topics.join(", "))
        }))
    }

    /// The topic played.
    pub(crate) fn topic(&self) -> &str {
        &self.topic
    }
}

/// What the replay thread is told: stop, or hold (paused) before the next frame.
#[derive(Default)]
struct Control {
    stopped: bool,
    held: bool,
}

type Shared = Arc<(Mutex<Control>, Condvar)>;

/// Plays a recording's images into an appsrc with their recorded timing, on its own thread.
pub(crate) struct McapPusher {
    control: Shared,
    thread: Option<JoinHandle<()>>,
}

/// Waits until the frame due at `due` (`None`: at once) may play, holding while paused; the
/// instant it plays at (now, after a pause: the recording's clock starts again), or `None` when
/// stopped.
fn wait_due(control: &(Mutex<Control>, Condvar), due: Option<Instant>) -> Option<Instant> {
    let (state, cv) = control;
    let mut c = lock(state);
    let mut was_held = false;
    loop {
        if c.stopped {
            return None;
        }
        if c.held {
            was_held = true;
            c = wait(cv, c);
            continue;
        }
        let now = Instant::now();
        match due {
            _ if was_held => return Some(now),
            None => return Some(now),
            Some(d) if now >= d => return Some(d),
            Some(d) => c = wait_timeout(cv, c, d - now),
        }
    }
}

/// GStreamer's row stride for a packed raw frame (rows padded to 4 bytes).
fn gst_stride(format: PixelFormat, width: u32, height: u32) -> Option<usize> {
    let info = gst_video::VideoInfo::builder(format.video_format(), width, height)
        .build()
        .ok()?;
    usize::try_from(*info.stride().first()?).ok()
}

/// A buffer of the image bytes of one message (no copy where the rows already have GStreamer's
/// stride: the buffer takes the message).
fn image_buffer(msg: &ImageMessage, data: Vec<u8>) -> Option<gst::Buffer> {
    if let ImageKind::Raw {
        format,
        width,
        height,
        step,
    } = msg.kind
    {
        let row = width as usize * format.channels().unwrap_or(1);
        let stride = gst_stride(format, width, height)?;
        if step as usize != stride {
            // Rows packed (or padded otherwise) in the recording: GStreamer's layout.
            let src = &data[msg.data.clone()];
            let mut out = vec![0u8; stride * height as usize];
            for y in 0..height as usize {
                let from = y * step as usize;
                out[y * stride..y * stride + row].copy_from_slice(&src[from..from + row]);
            }
            return Some(gst::Buffer::from_mut_slice(out));
        }
    }
    let mut buffer = gst::Buffer::from_mut_slice(data);
    buffer.get_mut()?.resize(msg.data.clone()).ok()?;
    Some(buffer)
}

/// Plays the recording's topic once, each frame when it is due; `None` when the thread is to
/// end (stopped, the appsrc gone, the file unreadable), `Some` at the end of the pass.
fn play_once(
    rec: &Recording,
    appsrc: &gst_app::AppSrc,
    control: &(Mutex<Control>, Condvar),
    rate: f64,
    recorded_stamps: bool,
    caps: &mut Option<ImageKind>,
) -> Option<()> {
    let messages = stream(&rec.map).ok()?;
    // (recording time, wall time) of the previous frame played.
    let mut prev: Option<(u64, Instant)> = None;
    for m in messages {
        let Ok(m) = m else {
            gst::warning!(
                crate::CAT,
                "recording {} is cut short; replayed up to there",
                rec.path.display()
            );
            break;
        };
        if m.channel.topic != rec.topic {
            continue;
        }
        let data = m.data.into_owned();
        let Ok(msg) = decode_image(&rec.schema, &data) else {
            continue; // one bad message: skip it, as a camera drops a frame
        };
        let t = if msg.stamp_ns > 0 {
            msg.stamp_ns
        } else {
            m.log_time
        };
        let due = prev.map(|(pt, pw)| {
            pw + Duration::from_nanos(t.saturating_sub(pt))
                .div_f64(rate)
                .min(MAX_GAP)
        });
        let played = wait_due(control, due)?;
        prev = Some((t, played));
        if caps.as_ref() != Some(&msg.kind) {
            appsrc.set_caps(Some(&msg.kind.caps()));
            *caps = Some(msg.kind.clone());
        }
        let stamp = msg.stamp_ns;
        let Some(mut buffer) = image_buffer(&msg, data) else {
            continue;
        };
        if recorded_stamps && stamp > 0 {
            if let Some(b) = buffer.get_mut() {
                add_capture_time(b, stamp);
            }
        }
        match appsrc.push_buffer(buffer) {
            Ok(_) | Err(gst::FlowError::Flushing) => {}
            Err(_) => return None,
        }
    }
    Some(())
}

impl McapPusher {
    pub(crate) fn start(
        appsrc: gst_app::AppSrc,
        rec: Recording,
        rate: f64,
        looping: bool,
        recorded_stamps: bool,
        held: bool,
    ) -> Result<McapPusher> {
        let control: Shared = Arc::new((
            Mutex::new(Control {
                stopped: false,
                held,
            }),
            Condvar::new(),
        ));
        let control2 = control.clone();
        let thread = std::thread::Builder::new()
            .name("openral-replay".into())
            .spawn(move || {
                let mut caps: Option<ImageKind> = None;
                let pass = |caps: &mut Option<ImageKind>| {
                    play_once(&rec, &appsrc, &control2, rate, recorded_stamps, caps)
                };
                while pass(&mut caps).is_some() {
                    if !looping {
                        let _ = appsrc.end_of_stream();
                        return;
                    }
                }
            })
            .map_err(|e| Error::Gst(format!("cannot start the replay thread: {e}")))?;
        Ok(McapPusher {
            control,
            thread: Some(thread),
        })
    }

    /// Holds the replay before its next frame (`true`) or lets it go on (`false`).
    pub(crate) fn set_held(&self, held: bool) {
        let (state, cv) = &*self.control;
        lock(state).held = held;
        cv.notify_all();
    }

    pub(crate) fn stop(&mut self) {
        let (state, cv) = &*self.control;
        lock(state).stopped = true;
        cv.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for McapPusher {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cdr_string(out: &mut Vec<u8>, s: &str) {
        while !(out.len() - 4).is_multiple_of(4) {
            out.push(0);
        }
        out.extend_from_slice(&((s.len() + 1) as u32).to_le_bytes());
        out.extend_from_slice(s.as_bytes());
        out.push(0);
    }

    fn cdr_u32(out: &mut Vec<u8>, v: u32) {
        while !(out.len() - 4).is_multiple_of(4) {
            out.push(0);
        }
        out.extend_from_slice(&v.to_le_bytes());
    }

    fn header(out: &mut Vec<u8>) {
        out.extend_from_slice(&[0, 1, 0, 0]);
        cdr_u32(out, 12);
        cdr_u32(out, 345);
        cdr_string(out, "cam");
    }

    #[test]
    fn compressed_image_decodes() {
        let mut m = Vec::new();
        header(&mut m);
        cdr_string(&mut m, "jpeg");
        cdr_u32(&mut m, 3);
        m.extend_from_slice(&[0xff, 0xd8, 0xff]);
        let got = decode_image(COMPRESSED_IMAGE, &m).expect("decodes");
        assert_eq!(got.stamp_ns, 12_000_000_345);
        assert_eq!(got.kind, ImageKind::Jpeg);
        assert_eq!(&m[got.data], &[0xff, 0xd8, 0xff]);
    }

    #[test]
    fn raw_image_decodes_and_bad_ones_say_why() {
        gst::init().expect("GStreamer");
        let mut m = Vec::new();
        header(&mut m);
        cdr_u32(&mut m, 2); // height
        cdr_u32(&mut m, 3); // width
        cdr_string(&mut m, "mono8");
        m.push(0);
        cdr_u32(&mut m, 4); // step: rows padded by one byte
        cdr_u32(&mut m, 8);
        m.extend_from_slice(&[1, 2, 3, 0, 4, 5, 6, 0]);
        let got = decode_image(IMAGE, &m).expect("decodes");
        let ImageKind::Raw { format, step, .. } = got.kind else {
            panic!("raw expected")
        };
        assert_eq!((format, step), (PixelFormat::Gray8, 4));
        // GStreamer's GRAY8 rows of 3 pixels are 4 bytes: the recorded padding is kept as is.
        let buffer = image_buffer(&got, m.clone()).expect("buffer");
        assert_eq!(
            buffer.map_readable().expect("map").as_slice(),
            &[1, 2, 3, 0, 4, 5, 6, 0]
        );
        // Packed rows (step 3) are laid out with GStreamer's stride.
        let mut packed = got.clone();
        packed.kind = ImageKind::Raw {
            format: PixelFormat::Gray8,
            width: 3,
            height: 2,
            step: 3,
        };
        let start = packed.data.start;
        let mut bytes = m.clone();
        bytes[start..start + 6].copy_from_slice(&[1, 2, 3, 4, 5, 6]);
        let buffer = image_buffer(&packed, bytes).expect("buffer");
        assert_eq!(
            buffer.map_readable().expect("map").as_slice(),
            &[1, 2, 3, 0, 4, 5, 6, 0]
        );

        let cut = &m[..m.len() - 3];
        let err = |m: &[u8]| decode_image(IMAGE, m).expect_err("must not decode");
        assert!(err(cut).contains("truncated"));
        assert!(err(b"\x07\x07\0\0").contains("not CDR"));
        let mut yuv = Vec::new();
        header(&mut yuv);
        cdr_u32(&mut yuv, 2);
        cdr_u32(&mut yuv, 2);
        cdr_string(&mut yuv, "yuv422");
        yuv.push(0);
        cdr_u32(&mut yuv, 4);
        cdr_u32(&mut yuv, 8);
        yuv.extend_from_slice(&[0; 8]);
        assert!(err(&yuv).contains("yuv422"));
    }
}
