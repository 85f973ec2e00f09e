//! Writing frames to a fragmented MP4 in the process: the annotated preview of `openral run`.
//!
//! ```text
//! appsrc (RGB, PTS = capture time − first capture time) ! videoconvert ! I420 ! x264enc
//!        ! h264parse ! mp4mux fragment-duration=N ! filesink
//! ```
//!
//! The file is fragmented (the `moov` comes first, then a `moof`/`mdat` pair every
//! `fragment_ms`), so a run that is killed leaves a file that plays up to its last fragment.
//! Frames keep their real timing: a camera that delivered at uneven intervals plays back the same.

use crate::element::PadProbe;
use crate::format::GstFormat;
use crate::{Error, PixelFormat, Result};
use gst::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long [`VideoWriter::finish`] waits for the muxer to write its end.
const FINISH_WAIT: Duration = Duration::from_secs(10);
/// Frames queued for the encoder before the oldest are dropped (a second at 30 fps).
const QUEUED_FRAMES: u64 = 30;

/// A buffer of one packed frame in GStreamer's layout (rows padded to its stride): `data` holds
/// `height` rows of `row_bytes` bytes (at least `width × channels`).
pub(crate) fn packed_buffer(
    format: PixelFormat,
    width: u32,
    height: u32,
    data: &[u8],
    row_bytes: usize,
) -> Result<gst::Buffer> {
    let channels = format
        .channels()
        .ok_or_else(|| Error::Frame(format!("{format} is not a packed format")))?;
    let (w, h) = (width as usize, height as usize);
    let row = w * channels;
    if h == 0 || row_bytes < row || data.len() < row_bytes * (h - 1) + row {
        return Err(Error::Frame(format!(
            "frame data of {} bytes is too small for {h} rows of {row_bytes} bytes",
            data.len()
        )));
    }
    let info = gst_video::VideoInfo::builder(format.video_format(), width, height)
        .build()
        .map_err(|e| Error::Gst(e.to_string()))?;
    let mut buffer = gst::Buffer::with_size(info.size()).map_err(|e| Error::Gst(e.to_string()))?;
    {
        let b = buffer
            .get_mut()
            .ok_or_else(|| Error::Gst("new buffer not writable".into()))?;
        let mut map = b.map_writable().map_err(|e| Error::Gst(e.to_string()))?;
        let dst_stride = info.stride()[0] as usize;
        for y in 0..h {
            map[y * dst_stride..y * dst_stride + row]
                .copy_from_slice(&data[y * row_bytes..y * row_bytes + row]);
        }
    }
    Ok(buffer)
}

/// An H.264 MP4 written from frames pushed one by one, with their capture times.
pub struct VideoWriter {
    pipeline: gst::Pipeline,
    appsrc: gst_app::AppSrc,
    path: PathBuf,
    format: PixelFormat,
    width: u32,
    height: u32,
    first_ns: Option<u64>,
    last_pts: Option<u64>,
    frames: u64,
    /// Frames that reached the encoder.
    encoded: Arc<AtomicU64>,
    /// The probe counting them, on the appsrc's pad (removed with the writer).
    _encoded_probe: Option<PadProbe>,
    /// The last frame and its length, repeated at its end by `finish` (see there).
    last: Option<(gst::Buffer, u64)>,
    /// Frames `finish` pushed itself (the repeat), which reach the encoder too.
    repeated: u64,
    finished: bool,
}

/// A writer's own checks: a packed format, an even size of at most 8192, a sane fragment.
fn check_writer(width: u32, height: u32, format: PixelFormat, fragment_ms: u32) -> Result<()> {
    if format.channels().is_none() {
        return Err(Error::Spec(format!(
            "video writer: {format} is not a packed format (RGB, BGR, RGBA, BGRA, GRAY8, ...)"
        )));
    }
    if width == 0 || height == 0 || width > 8192 || height > 8192 || width % 2 + height % 2 > 0 {
        return Err(Error::Spec(format!(
            "video writer: size {width}x{height} is invalid (even sides, at most 8192)"
        )));
    }
    if !(100..=60_000).contains(&fragment_ms) {
        return Err(Error::Spec(format!(
            "video writer: fragment of {fragment_ms} ms is invalid (100..=60000)"
        )));
    }
    Ok(())
}

/// `videoconvert ! I420 ! x264enc ! h264parse ! mp4mux ! filesink` writing `path`.
fn encoder_chain(path: &Path, fragment_ms: u32) -> Result<[gst::Element; 6]> {
    let make = |f: &str| crate::element::make(f, None);
    let convert = make("videoconvert")?;
    // 4:2:0, what every player and browser decodes (from RGB x264 would pick 4:4:4).
    let i420 = make("capsfilter")?;
    i420.set_property(
        "caps",
        gst::Caps::builder("video/x-raw")
            .field("format", "I420")
            .build(),
    );
    let encode = make("x264enc")?;
    encode.set_property_from_str("speed-preset", "ultrafast");
    encode.set_property_from_str("tune", "zerolatency");
    // A keyframe at least every fragment's worth of frames at 30 fps: each fragment decodes
    // on its own.
    encode.set_property("key-int-max", (fragment_ms / 33).max(1));
    let parse = make("h264parse")?;
    let mux = make("mp4mux")?;
    mux.set_property("fragment-duration", fragment_ms);
    let sink = make("filesink")?;
    sink.set_property("location", path.to_string_lossy().as_ref());
    sink.set_property("async", false);
    Ok([convert, i420, encode, parse, mux, sink])
}

impl VideoWriter {
    /// Starts writing `path` (replaced if it exists) for frames of `width`×`height` in `format`
    /// (a packed format), a fragment every `fragment_ms`.
    pub fn create(
        path: &Path,
        width: u32,
        height: u32,
        format: PixelFormat,
        fragment_ms: u32,
    ) -> Result<VideoWriter> {
        crate::init()?;
        check_writer(width, height, format, fragment_ms)?;
        let pipeline = gst::Pipeline::with_name("openral_video_writer");
        let appsrc = gst_app::AppSrc::builder()
            .format(gst::Format::Time)
            .caps(
                &gst::Caps::builder("video/x-raw")
                    .field("format", format.as_str())
                    .field("width", width as i32)
                    .field("height", height as i32)
                    .field("framerate", gst::Fraction::new(0, 1))
                    .build(),
            )
            // Never blocks the caller (a detector's sink): past a second of queued frames the
            // oldest go, counted in `dropped`.
            .block(false)
            .max_buffers(QUEUED_FRAMES)
            .leaky_type(gst_app::AppLeakyType::Downstream)
            .build();
        let encoded = Arc::new(AtomicU64::new(0));
        let encoded_probe = appsrc.static_pad("src").and_then(|pad| {
            let n = Arc::downgrade(&encoded);
            PadProbe::add(&pad, gst::PadProbeType::BUFFER, move |_, _| {
                if let Some(n) = n.upgrade() {
                    n.fetch_add(1, Ordering::Relaxed);
                }
                gst::PadProbeReturn::Ok
            })
        });
        let [convert, i420, encode, parse, mux, sink] = encoder_chain(path, fragment_ms)?;
        let chain = [
            appsrc.upcast_ref(),
            &convert,
            &i420,
            &encode,
            &parse,
            &mux,
            &sink,
        ];
        pipeline.add_many(chain)?;
        gst::Element::link_many(chain)?;
        if pipeline.set_state(gst::State::Playing).is_err() {
            let _ = pipeline.set_state(gst::State::Null);
            return Err(Error::Source(format!(
                "cannot start writing {}: {}",
                path.display(),
                bus_error(&pipeline).unwrap_or_else(|| "the encoder refused to start".into())
            )));
        }
        Ok(VideoWriter {
            pipeline,
            appsrc,
            path: path.to_path_buf(),
            format,
            width,
            height,
            first_ns: None,
            last_pts: None,
            frames: 0,
            encoded,
            _encoded_probe: encoded_probe,
            last: None,
            repeated: 0,
            finished: false,
        })
    }

    /// Frames written so far (accepted by [`VideoWriter::write`]).
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Frames written but dropped before the encoder because it fell a second behind (final
    /// after [`VideoWriter::finish`]).
    pub fn dropped(&self) -> u64 {
        let queued = if self.finished {
            0
        } else {
            self.appsrc.current_level_buffers()
        };
        (self.frames + self.repeated).saturating_sub(self.encoded.load(Ordering::Relaxed) + queued)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes one `height`×`width`×`channels` frame (`height` rows of `row_bytes` bytes)
    /// captured at `capture_ns`. A frame whose capture time is not after the previous one's is
    /// skipped (returns `false`).
    pub fn write(
        &mut self,
        data: &[u8],
        (height, width, channels): (usize, usize, usize),
        row_bytes: usize,
        capture_ns: u64,
    ) -> Result<bool> {
        let c = self.format.channels().unwrap_or(0);
        if (height, width, channels) != (self.height as usize, self.width as usize, c) {
            return Err(Error::Frame(format!(
                "expected a {}x{}x{c} uint8 frame ({}), got {height}x{width}x{channels}",
                self.height, self.width, self.format
            )));
        }
        if self.finished {
            return Err(Error::State(format!("{} is finished", self.path.display())));
        }
        if let Some(e) = bus_error(&self.pipeline) {
            return Err(Error::Gst(format!("writing {}: {e}", self.path.display())));
        }
        let first = *self.first_ns.get_or_insert(capture_ns);
        let pts = capture_ns.saturating_sub(first);
        if self.last_pts.is_some_and(|last| pts <= last) {
            return Ok(false);
        }
        let mut buffer = packed_buffer(self.format, self.width, self.height, data, row_bytes)?;
        let interval = self
            .last_pts
            .map_or(33_333_333, |last| pts - last)
            .min(1_000_000_000);
        if let Some(b) = buffer.get_mut() {
            b.set_pts(gst::ClockTime::from_nseconds(pts));
            b.set_duration(gst::ClockTime::from_nseconds(interval));
        }
        self.last = Some((buffer.clone(), interval));
        self.appsrc
            .push_buffer(buffer)
            .map_err(|e| Error::Gst(format!("writing {}: {e:?}", self.path.display())))?;
        self.last_pts = Some(pts);
        self.frames += 1;
        Ok(true)
    }

    /// Ends the stream and waits (up to 10 s) for the muxer to write the file's end. Idempotent.
    pub fn finish(&mut self) -> Result<()> {
        if self.finished {
            return Ok(());
        }
        self.finished = true;
        // The file's duration ends at its last sample's time (the muxer has no length for the
        // last one), and players stop there: the last frame again, one interval later, makes
        // the real last frame play for its interval.
        if let (Some((frame, interval)), Some(pts)) = (self.last.take(), self.last_pts) {
            let mut again = frame.copy();
            if let Some(b) = again.get_mut() {
                b.set_pts(gst::ClockTime::from_nseconds(pts + interval));
            }
            if self.appsrc.push_buffer(again).is_ok() {
                self.repeated = 1;
            }
        }
        let _ = self.appsrc.end_of_stream();
        let result = match self.pipeline.bus() {
            None => Err(Error::Gst("the writer pipeline has no bus".into())),
            Some(bus) => {
                let deadline = Instant::now() + FINISH_WAIT;
                loop {
                    let left = deadline.saturating_duration_since(Instant::now());
                    if left.is_zero() {
                        break Err(Error::Gst(format!(
                            "{}: the muxer did not finish within {FINISH_WAIT:?}",
                            self.path.display()
                        )));
                    }
                    let msg = bus.timed_pop_filtered(
                        gst::ClockTime::from_nseconds(left.as_nanos() as u64),
                        &[gst::MessageType::Eos, gst::MessageType::Error],
                    );
                    match msg.as_ref().map(|m| m.view()) {
                        Some(gst::MessageView::Eos(_)) => break Ok(()),
                        Some(gst::MessageView::Error(e)) => {
                            break Err(Error::Gst(format!(
                                "writing {}: {}",
                                self.path.display(),
                                e.error()
                            )))
                        }
                        _ => {}
                    }
                }
            }
        };
        let _ = self.pipeline.set_state(gst::State::Null);
        result
    }
}

impl Drop for VideoWriter {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

fn bus_error(pipeline: &gst::Pipeline) -> Option<String> {
    let bus = pipeline.bus()?;
    let msg = bus.pop_filtered(&[gst::MessageType::Error])?;
    match msg.view() {
        gst::MessageView::Error(e) => Some(e.error().to_string()),
        _ => None,
    }
}
