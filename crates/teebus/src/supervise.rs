//! Source supervision: installing and removing the source bin, restarting it (a looping file at
//! its end, a live source after a failure, with backoff), noticing it reconnected, and the
//! bus's fatal and ended states. Runs on the caller's thread (start) and the bus thread; never
//! on a streaming thread.

use crate::element::{static_pad, PadProbe};
use crate::events::{BusState, EventKind, RESTART_MESSAGE};
use crate::images::ImagePusher;
use crate::replay::McapPusher;
use crate::source::build_source;
use crate::state::{Inner, SourceState};
use crate::sync::lock;
use crate::{Error, Result, SourceSpec};
use gst::prelude::*;
use std::time::{Duration, Instant};

impl Inner {
    /// Records an event in the bus's log.
    pub(crate) fn push_event(
        &self,
        kind: EventKind,
        message: String,
        origin: String,
        branch: Option<String>,
    ) {
        self.events.push(kind, message, origin, branch);
    }

    /// The bus's device format on a CUDA bus (what its source is built for), else `None`.
    pub(crate) fn device_format(&self) -> Option<crate::PixelFormat> {
        (self.opts.memory == crate::Memory::Cuda).then_some(self.opts.device_format)
    }

    /// Whether a failed or ended source is rebuilt (live sources, unless the options say no).
    pub(crate) fn reconnects(&self) -> bool {
        self.opts.reconnect.unwrap_or_else(|| self.spec.is_live())
            && !matches!(
                self.spec,
                SourceSpec::AppSrc { .. } | SourceSpec::Images { .. } | SourceSpec::Mcap { .. }
            )
    }

    /// Whether a started bus rebuilds its source after an error whatever the source is: on a
    /// CUDA bus every frame passes device calls (the upload, the policy leg's download) that
    /// fail with the device, not the camera, e.g. while another thread of the process records
    /// a CUDA graph in CUDA's global capture mode (ONNX Runtime does); the element that fails
    /// returns an error to the source's streaming thread, so the error names the source. Not
    /// for an app source (its frames come from the caller), nor where the options say no.
    pub(crate) fn recovers_device_errors(&self) -> bool {
        self.opts.memory == crate::Memory::Cuda
            && self.opts.reconnect != Some(false)
            && !matches!(self.spec, SourceSpec::AppSrc { .. })
    }

    /// The text of the first error message waiting on the bus, if any.
    pub(crate) fn pop_error_text(&self) -> Option<String> {
        let bus = self.pipeline.bus()?;
        while let Some(msg) = bus.pop_filtered(&[gst::MessageType::Error]) {
            if let gst::MessageView::Error(e) = msg.view() {
                return Some(e.error().to_string());
            }
        }
        None
    }

    /// Builds the source bin, links it to the tee and syncs its state.
    pub(crate) fn install_source(&self) -> Result<()> {
        let mut built = build_source(&self.spec, self.device_format())?;
        let bin = built.bin.clone();
        self.pipeline.add(&bin)?;
        let src = static_pad(&bin, "src", "source bin")?;
        src.link(&self.head)
            .map_err(|e| Error::Gst(format!("cannot link source: {e:?}")))?;
        let restart_on_eos =
            self.spec.loops() && matches!(self.spec, SourceSpec::Uri { .. }) || self.reconnects();
        if restart_on_eos {
            let weak = self.pipeline.downgrade();
            // Kept in the built source: removed when the bin is (remove_source).
            built.eos_probe =
                PadProbe::add(&src, gst::PadProbeType::EVENT_DOWNSTREAM, move |_, info| {
                    let is_eos =
                        matches!(info.event().map(|e| e.type_()), Some(gst::EventType::Eos));
                    if !is_eos {
                        return gst::PadProbeReturn::Ok;
                    }
                    if let Some(p) = weak.upgrade() {
                        let s = gst::Structure::new_empty(RESTART_MESSAGE);
                        let _ =
                            p.post_message(gst::message::Application::builder(s).src(&p).build());
                    }
                    // Consume the EOS (HANDLED): the tee must never see it, or every leg would end.
                    // (Returning DROP for an event makes GStreamer 1.22 unref a NULL pointer here.)
                    drop(info.take_event());
                    gst::PadProbeReturn::Handled
                });
        }
        // The source bin runs its own state: the pipeline (tee, legs, branches: all
        // synchronous) never waits on a decoder's preroll, and rebuilding the source while it
        // plays never makes the rest of the pipeline lose its state.
        bin.set_locked_state(true);
        let running = self.pipeline.current_state() == gst::State::Playing;
        if running {
            if let (Some(pad), Some(clock), Some(base)) = (
                &built.offset_pad,
                self.pipeline.clock(),
                self.pipeline.base_time(),
            ) {
                // A rebuilt file source starts at running time 0: shift it to now.
                let rt = clock.time().saturating_sub(base);
                pad.set_offset(rt.nseconds() as i64);
            }
        }
        let mut st = lock(&self.source);
        st.built = Some(built);
        if running {
            self.set_source_state(&bin, gst::State::Playing)?;
            self.start_pusher(&mut st)?;
        }
        Ok(())
    }

    /// Moves the (locked) source bin to `state` on the pipeline's clock and base time.
    pub(crate) fn set_source_state(&self, bin: &gst::Bin, state: gst::State) -> Result<()> {
        if state > gst::State::Ready {
            if let Some(clock) = self.pipeline.clock() {
                let _ = bin.set_clock(Some(&clock));
            }
            if let Some(base) = self.pipeline.base_time() {
                bin.set_base_time(base);
            }
            bin.set_start_time(gst::ClockTime::NONE);
        }
        bin.set_state(state).map(|_| ()).map_err(|_| {
            let why = self
                .pop_error_text()
                .unwrap_or_else(|| format!("the source refused state {state:?}"));
            Error::Source(format!("{}: {why}", self.spec.describe()))
        })
    }

    /// The source bin installed now, if any.
    pub(crate) fn current_source_bin(&self) -> Option<gst::Bin> {
        lock(&self.source).built.as_ref().map(|b| b.bin.clone())
    }

    /// Starts the images or replay thread of a built `Images` / `Mcap` source (once).
    pub(crate) fn start_pusher(&self, st: &mut SourceState) -> Result<()> {
        if st.pusher.is_some() {
            return Ok(());
        }
        if let (SourceSpec::Images { fps, looping, .. }, Some(images), Some(appsrc)) = (
            &self.spec,
            st.images.clone(),
            st.built.as_ref().and_then(|b| b.appsrc.clone()),
        ) {
            st.pusher = Some(ImagePusher::start(appsrc, images, *fps, *looping)?);
        }
        if st.replay.is_some() {
            return Ok(());
        }
        if let (
            SourceSpec::Mcap {
                looping,
                rate,
                recorded_stamps,
                ..
            },
            Some(rec),
            Some(appsrc),
        ) = (
            &self.spec,
            st.recording.clone(),
            st.built.as_ref().and_then(|b| b.appsrc.clone()),
        ) {
            st.replay = Some(McapPusher::start(
                appsrc,
                rec,
                *rate,
                *looping,
                *recorded_stamps,
                st.replay_paused,
            )?);
        }
        Ok(())
    }

    /// Stops the source's threads and removes its bin (set to NULL first).
    pub(crate) fn remove_source(&self) {
        let old = {
            let mut st = lock(&self.source);
            if let Some(mut p) = st.pusher.take() {
                p.stop();
            }
            if let Some(mut p) = st.replay.take() {
                p.stop();
            }
            st.built.take()
        };
        if let Some(old) = old {
            let _ = old.bin.set_state(gst::State::Null);
            let _ = self.pipeline.remove(&old.bin);
            drop(old); // and with it the EOS probe on the bin's pad
        }
    }

    /// Schedules a rebuild of the source: now (a loop) or after the next backoff (a failure).
    pub(crate) fn schedule_restart(&self, immediate: bool) {
        let mut st = lock(&self.source);
        if st.restart_at.is_some() {
            return;
        }
        let delay = if immediate {
            Duration::ZERO
        } else {
            let factor = 1u32 << st.attempts.min(16);
            (self.opts.backoff_initial * factor).min(self.opts.backoff_max)
        };
        if !immediate {
            st.attempts += 1;
        }
        st.restart_at = Some(Instant::now() + delay);
        let attempt = st.attempts;
        drop(st);
        if !immediate {
            self.push_event(
                EventKind::Reconnecting,
                format!(
                    "reconnecting in {:.2} s (attempt {attempt})",
                    delay.as_secs_f64()
                ),
                self.spec.describe(),
                None,
            );
        }
    }

    /// Rebuilds the source when its scheduled restart is due (bus thread).
    pub(crate) fn run_due_restart(&self) {
        let due = {
            let st = lock(&self.source);
            st.restart_at.is_some_and(|t| Instant::now() >= t)
        };
        if !due || self.stopping.is_set() {
            return;
        }
        let cycle_feed = {
            let mut st = lock(&self.source);
            st.restart_at = None;
            std::mem::take(&mut st.cycle_feed)
        };
        let _topology = self.tees.topology();
        self.remove_source();
        if cycle_feed {
            self.cycle_feed();
        }
        match self.install_source() {
            Ok(()) => {
                lock(&self.source).frames_at_restart = Some(self.stamper.frames());
            }
            Err(e) => {
                self.push_event(
                    EventKind::SourceLost,
                    e.to_string(),
                    self.spec.describe(),
                    None,
                );
                self.schedule_restart(false);
            }
        }
    }

    /// Reports [`EventKind::Reconnected`] once a rebuilt source produces frames again.
    pub(crate) fn check_reconnected(&self) {
        let mut st = lock(&self.source);
        if let Some(n) = st.frames_at_restart {
            if self.stamper.frames() > n {
                st.frames_at_restart = None;
                let was_reconnect = st.attempts > 0;
                st.attempts = 0;
                drop(st);
                if was_reconnect {
                    self.push_event(
                        EventKind::Reconnected,
                        "source producing frames again".into(),
                        self.spec.describe(),
                        None,
                    );
                }
            }
        }
    }

    /// The CUDA feed (upload bin), if the bus has one.
    fn feed_bin(&self) -> Option<gst::Element> {
        self.pipeline.by_name(crate::state::UPLOAD_BIN)
    }

    /// Whether `obj` is the CUDA feed or inside it.
    pub(crate) fn is_feed_object(&self, obj: &gst::Object) -> bool {
        self.feed_bin()
            .is_some_and(|bin| obj == bin.upcast_ref::<gst::Object>() || obj.has_as_ancestor(&bin))
    }

    /// Takes the CUDA feed through NULL and back to the pipeline's state while no source feeds
    /// it (between removing the failed source and installing the next): its pools and
    /// negotiation start afresh.
    fn cycle_feed(&self) {
        if let Some(bin) = self.feed_bin() {
            let _ = bin.set_state(gst::State::Null);
            let _ = bin.sync_state_with_parent();
        }
    }

    /// Whether `obj` is the source bin or inside it.
    pub(crate) fn is_source_object(&self, obj: &gst::Object) -> bool {
        let st = lock(&self.source);
        st.built.as_ref().is_some_and(|b| {
            obj == b.bin.upcast_ref::<gst::Object>() || obj.has_as_ancestor(&b.bin)
        })
    }

    /// A source error's text, led by what decoder is missing when one is (decodebin's own error
    /// says only "not-linked" or "missing a plug-in").
    pub(crate) fn with_missing_plugins(&self, text: String) -> String {
        let st = lock(&self.status);
        if st.missing.is_empty() {
            return text;
        }
        let why: Vec<String> = st
            .missing
            .iter()
            .map(crate::MissingPlugin::explain)
            .collect();
        format!("{} (GStreamer: {text})", why.join("; "))
    }

    /// The bus stops with an error: state `Error`, `last_error`, an [`EventKind::Error`].
    pub(crate) fn fatal(&self, message: String, origin: String) {
        {
            let mut st = lock(&self.status);
            st.state = BusState::Error;
            st.last_error = Some(message.clone());
        }
        self.push_event(EventKind::Error, message, origin, None);
    }

    /// The source ended for good: state `Eos` (once) and an [`EventKind::Eos`].
    pub(crate) fn source_ended(&self, origin: String) {
        {
            let mut st = lock(&self.status);
            if matches!(
                st.state,
                BusState::Eos | BusState::Stopped | BusState::Error
            ) {
                return;
            }
            st.state = BusState::Eos;
        }
        self.push_event(EventKind::Eos, "end of stream".into(), origin, None);
    }
}
