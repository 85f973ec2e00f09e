//! Conversion on demand: a system-memory branch without a rate limit on a system-memory bus,
//! converting [`crate::Convert::OnPull`] (the default), keeps the tee's frames as they are
//! (its appsink holds the newest `queue_depth`, evicting the oldest, as a queueless CUDA
//! branch's does) and converts only the frame a consumer takes, on the consumer's thread, when
//! it takes it.
//!
//! ```text
//! tee src pad ─► appsink (newest N raw frames, evicting)
//!                  │ pull
//!                  ▼
//! our src pad ─► convert/scale ─► capsfilter ─► [jpegenc] ─► appsink   (a private pipeline,
//!                                                                      pushed on the puller's thread)
//! ```
//!
//! The converter is the same chain of GStreamer elements a queued branch links behind its
//! queue ([`crate::leg`]), so the pixels are the same; it runs in a pipeline of its own that
//! nothing schedules: a pull pushes the frame into it through a pad of ours and takes the
//! result from its appsink, all on the pulling thread. Built at the first pull (an attach
//! stays as cheap as before), torn down when the branch is detached.
//!
//! What it buys: a consumer slower than the camera gets the newest frame (a queued branch's
//! frame had left its queue a pull earlier, behind the converter's own), and a frame nobody
//! takes is never converted (an observation ring's frames convert when a policy reads them).
//!
//! Locks: the converter's mutex is a *leaf*, taken by a pull (or an observation's hand-out)
//! after the appsink gave its sample.

use crate::convert::{push_converter, LegMemory};
use crate::element::static_pad;
use crate::format::GstFormat;
use crate::sync::lock;
use crate::{Error, Memory, PixelFormat, Resize, Result};
use gst::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// What a branch converts to: the spec's part that the converter reads.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Target {
    pub format: PixelFormat,
    pub size: Option<(u32, u32)>,
    pub resize: Resize,
    pub jpeg_quality: u8,
}

/// A branch's converter, built at its first use.
pub(crate) struct OnDemand {
    target: Target,
    chain: Mutex<Option<Chain>>,
    /// Set (under `chain`'s lock) when the branch is detached.
    released: AtomicBool,
}

/// The private pipeline: our src pad, the converter's elements, its appsink, and the caps last
/// sent (a new source's caps are sent again before its first frame).
struct Chain {
    pipeline: gst::Pipeline,
    src: gst::Pad,
    sink: gst_app::AppSink,
    caps: Option<gst::Caps>,
    /// The last error an element of the converter posted (its bus keeps no other message).
    error: Arc<Mutex<Option<String>>>,
}

impl Drop for Chain {
    fn drop(&mut self) {
        let _ = self.src.set_active(false);
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

impl OnDemand {
    pub fn new(target: Target) -> OnDemand {
        OnDemand {
            target,
            chain: Mutex::new(None),
            released: AtomicBool::new(false),
        }
    }

    /// Tears the converter down (the branch was detached): its pipeline goes to NULL now, not
    /// when the last handle of the branch goes. A frame converted after it (taken just before
    /// the detach) gets a chain of its own, dropped with the conversion.
    pub fn release(&self) {
        let chain = {
            let mut guard = lock(&self.chain);
            self.released.store(true, Ordering::Release);
            guard.take()
        };
        drop(chain);
    }

    /// Whether every element the converter needs is installed ([`Error::MissingElement`]
    /// naming the first that is not): checked when the branch is attached, as a queued
    /// branch's converter is.
    pub fn check(&self) -> Result<()> {
        crate::convert::check_converter(self.target.format, self.target.size)
    }

    /// `sample` (a frame as the tee carries it) converted to the branch's format and size; the
    /// sample itself where the converter would pass it through (the same format and size);
    /// `None` where the converter dropped the frame (a frame to skip, not a failure).
    pub fn convert(&self, sample: gst::Sample) -> Result<Option<gst::Sample>> {
        let caps = sample
            .caps_owned()
            .ok_or_else(|| Error::Gst("sample without caps".into()))?;
        if self.passes_through(&caps) {
            return Ok(Some(sample));
        }
        let buffer = sample
            .buffer_owned()
            .ok_or_else(|| Error::Gst("sample without buffer".into()))?;
        let mut guard = lock(&self.chain);
        if self.released.load(Ordering::Acquire) {
            // Detached: a frame taken just before converts once, in a chain that goes with it.
            return Chain::build(self.target)?.convert(&caps, buffer);
        }
        if guard.is_none() {
            *guard = Some(Chain::build(self.target)?);
        }
        let Some(chain) = guard.as_mut() else {
            return Err(Error::Gst("the branch's converter is missing".into()));
        };
        chain.convert(&caps, buffer)
    }

    /// Whether frames of `caps` need no conversion: raw video of the target's format, at its
    /// size in square pixels (or any size and pixels where it keeps the source's).
    fn passes_through(&self, caps: &gst::CapsRef) -> bool {
        let Ok(info) = gst_video::VideoInfo::from_caps(caps) else {
            return false;
        };
        let t = self.target;
        // A size asks for square pixels too (`raw_caps_sized`); without one any pass.
        let square = info.par().numer() == info.par().denom();
        let size_ok = t
            .size
            .is_none_or(|(w, h)| info.width() == w && info.height() == h && square);
        !t.format.is_encoded()
            && PixelFormat::from_video_format(info.format()) == Some(t.format)
            && size_ok
    }
}

impl Chain {
    fn build(t: Target) -> Result<Chain> {
        let pipeline = gst::Pipeline::with_name("openral_ondemand");
        // Nothing watches this pipeline's bus (a failure comes back from the push): it keeps
        // no messages, only the text of the last error, for the push's.
        let error = Arc::new(Mutex::new(None));
        if let Some(bus) = pipeline.bus() {
            let last = error.clone();
            bus.set_sync_handler(move |_, msg| {
                if let gst::MessageView::Error(e) = msg.view() {
                    *lock(&last) = Some(e.error().to_string());
                }
                gst::BusSyncReply::Drop
            });
        }
        let mut elements: Vec<gst::Element> = Vec::new();
        let memory = LegMemory {
            bus: Memory::System,
            out: Memory::System,
        };
        push_converter(
            &mut elements,
            memory,
            t.format,
            t.size,
            t.resize,
            t.jpeg_quality,
        )?;
        let sink = gst_app::AppSink::builder()
            .sync(false)
            .async_(false)
            .max_buffers(1)
            .drop(true)
            .enable_last_sample(false)
            .build();
        elements.push(sink.clone().upcast());
        pipeline.add_many(elements.iter())?;
        gst::Element::link_many(elements.iter())?;
        let src = gst::Pad::builder(gst::PadDirection::Src)
            .name("openral_ondemand_src")
            .build();
        let first = static_pad(&elements[0], "sink", "converter")?;
        src.link(&first)
            .map_err(|e| Error::Gst(format!("cannot link the branch's converter: {e:?}")))?;
        // Made before it starts: a chain that fails from here on is set to NULL as it drops.
        let chain = Chain {
            pipeline,
            src,
            sink,
            caps: None,
            error,
        };
        chain.src.set_active(true)?;
        chain.pipeline.set_state(gst::State::Playing).map_err(|e| {
            let why = lock(&chain.error)
                .take()
                .unwrap_or_else(|| format!("{e:?}"));
            Error::Gst(format!("the branch's converter does not start: {why}"))
        })?;
        // Sticky events: stored on the pad whatever its peer says (a peer that cannot take the
        // caps fails the first push, not the event).
        chain
            .src
            .push_event(gst::event::StreamStart::new("openral-ondemand"));
        Ok(chain)
    }

    /// `buffer` (of `caps`) through the converter: the converted sample, `None` where an
    /// element dropped it, the error text an element posted where the push failed.
    fn convert(&mut self, caps: &gst::Caps, buffer: gst::Buffer) -> Result<Option<gst::Sample>> {
        self.send_caps(caps);
        lock(&self.error).take();
        if let Err(flow) = self.src.push(buffer) {
            let why = lock(&self.error)
                .take()
                .unwrap_or_else(|| format!("{flow:?}"));
            return Err(Error::Gst(format!(
                "the branch's converter failed on a frame of {caps}: {why}"
            )));
        }
        Ok(self.sink.try_pull_sample(gst::ClockTime::ZERO))
    }

    /// Sends `caps` (and, the first time, the segment) where they differ from the last sent.
    fn send_caps(&mut self, caps: &gst::Caps) {
        if self.caps.as_ref() == Some(caps) {
            return;
        }
        let first = self.caps.is_none();
        self.src.push_event(gst::event::Caps::new(caps));
        if first {
            let segment = gst::FormattedSegment::<gst::ClockTime>::new();
            self.src.push_event(gst::event::Segment::new(&segment));
        }
        self.caps = Some(caps.clone());
    }
}
