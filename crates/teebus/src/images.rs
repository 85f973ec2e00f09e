//! Still images as a live stream: each file decoded once with GStreamer, then pushed into the
//! source's appsrc at a fixed rate by the `openral-images` thread.
//!
//! ```text
//! decode : filesrc ! decodebin ! videoconvert ! videoscale ! capsfilter F ! appsink (preroll)
//!          (F: RGB, or a CUDA bus's device format)
//! play   : ImagePusher thread ─(push_buffer at fps)─► appsrc (the source bin's)
//! ```

use crate::element::make;
use crate::format::raw_caps_sized;
use crate::sync::{lock, wait_timeout};
use crate::{Error, PixelFormat, Result};
use gst::prelude::*;
use std::path::Path;
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A decoded still image, ready to be pushed again and again without copying.
#[derive(Clone)]
pub(crate) struct StillImage {
    caps: gst::Caps,
    buffer: gst::Buffer,
}

/// Decodes one image file with GStreamer into a buffer of `format` (scaled if asked).
pub(crate) fn decode_image(
    path: &Path,
    size: Option<(u32, u32)>,
    format: PixelFormat,
) -> Result<StillImage> {
    let fail =
        |why: String| Error::Source(format!("cannot decode image {}: {why}", path.display()));
    let pipeline = gst::Pipeline::new();
    let src = make("filesrc", None)?;
    src.set_property("location", path.to_string_lossy().as_ref());
    let decode = make("decodebin", None)?;
    let convert = make("videoconvert", None)?;
    let scale = make("videoscale", None)?;
    let filter = make("capsfilter", None)?;
    if size.is_some() {
        scale.set_property("add-borders", false);
    }
    filter.set_property("caps", raw_caps_sized(format, size));
    let sink = gst_app::AppSink::builder()
        .sync(false)
        .max_buffers(1)
        .build();
    pipeline.add_many([&src, &decode, &convert, &scale, &filter, sink.upcast_ref()])?;
    src.link(&decode)?;
    gst::Element::link_many([&convert, &scale, &filter, sink.upcast_ref()])?;
    let convert_sink = convert
        .static_pad("sink")
        .ok_or_else(|| fail("no sink pad".into()))?;
    let weak = convert_sink.downgrade();
    decode.connect_pad_added(move |_, pad| {
        if let Some(sinkpad) = weak.upgrade() {
            if !sinkpad.is_linked() {
                let _ = pad.link(&sinkpad);
            }
        }
    });
    let result = (|| {
        pipeline
            .set_state(gst::State::Paused)
            .map_err(|_| fail("the decoder refused the file".into()))?;
        let bus = pipeline.bus().ok_or_else(|| fail("no bus".into()))?;
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(sample) = sink.try_pull_preroll(gst::ClockTime::from_mseconds(20)) {
                let caps = sample.caps_owned().ok_or_else(|| fail("no caps".into()))?;
                let mut buffer = sample
                    .buffer_owned()
                    .ok_or_else(|| fail("no buffer".into()))?;
                // The decoder stamped it 0; the live appsrc must stamp each push with "now".
                {
                    let b = buffer.make_mut();
                    b.set_pts(gst::ClockTime::NONE);
                    b.set_dts(gst::ClockTime::NONE);
                    b.set_duration(gst::ClockTime::NONE);
                }
                return Ok(StillImage { caps, buffer });
            }
            while let Some(msg) = bus.pop_filtered(&[gst::MessageType::Error]) {
                if let gst::MessageView::Error(e) = msg.view() {
                    return Err(fail(e.error().to_string()));
                }
            }
            if Instant::now() > deadline {
                return Err(fail("timed out".into()));
            }
        }
    })();
    let _ = pipeline.set_state(gst::State::Null);
    result
}

/// Plays decoded still images into an appsrc at a fixed rate, on its own thread.
pub(crate) struct ImagePusher {
    stop: Arc<(Mutex<bool>, Condvar)>,
    thread: Option<JoinHandle<()>>,
}

impl ImagePusher {
    pub(crate) fn start(
        appsrc: gst_app::AppSrc,
        images: Arc<Vec<StillImage>>,
        fps: f64,
        looping: bool,
    ) -> Result<ImagePusher> {
        let stop = Arc::new((Mutex::new(false), Condvar::new()));
        let stop2 = stop.clone();
        let period = Duration::from_secs_f64(1.0 / fps);
        let thread = std::thread::Builder::new()
            .name("openral-images".into())
            .spawn(move || {
                let mut next = Instant::now();
                let mut current_caps: Option<gst::Caps> = None;
                let mut i = 0usize;
                loop {
                    {
                        let (flag, cv) = &*stop2;
                        let mut stopped = lock(flag);
                        loop {
                            if *stopped {
                                return;
                            }
                            let now = Instant::now();
                            if now >= next {
                                break;
                            }
                            stopped = wait_timeout(cv, stopped, next - now);
                        }
                    }
                    if i >= images.len() {
                        if !looping {
                            let _ = appsrc.end_of_stream();
                            return;
                        }
                        i = 0;
                    }
                    let img = &images[i];
                    if current_caps.as_ref() != Some(&img.caps) {
                        appsrc.set_caps(Some(&img.caps));
                        current_caps = Some(img.caps.clone());
                    }
                    // A new buffer sharing the decoded memory: basesrc writes each push's
                    // timestamp into the buffer, so it must not be the stored one.
                    match appsrc.push_buffer(img.buffer.copy()) {
                        Ok(_) | Err(gst::FlowError::Flushing) => {}
                        Err(_) => return,
                    }
                    i += 1;
                    next += period;
                    // After a stall (e.g. PAUSED) don't burst to catch up.
                    let now = Instant::now();
                    if now > next + period * 4 {
                        next = now;
                    }
                }
            })
            .map_err(|e| Error::Gst(format!("cannot start image thread: {e}")))?;
        Ok(ImagePusher {
            stop,
            thread: Some(thread),
        })
    }

    pub(crate) fn stop(&mut self) {
        let (flag, cv) = &*self.stop;
        *lock(flag) = true;
        cv.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ImagePusher {
    fn drop(&mut self) {
        self.stop();
    }
}
