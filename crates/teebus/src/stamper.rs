//! The stamper: gives every source buffer its sequence number and capture time at the tee's
//! sink pad, and accounts the source streaming thread's CPU time per frame.

use crate::element::PadProbe;
use crate::events::SOURCE_EOS_MESSAGE;
use crate::meta::{add_capture_time, add_seq, has_capture_time, seq_reference, unix_now_ns};
use crate::sync::lock;
use gst::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

#[derive(Default)]
struct StamperState {
    reference: Option<gst::Caps>,
    segment: Option<gst::FormattedSegment<gst::ClockTime>>,
}

/// CPU time the calling thread has used, in ns (`CLOCK_THREAD_CPUTIME_ID`).
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes the timespec we pass.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// CPU time of the source's streaming thread between consecutive buffers: everything that
/// thread does per frame, including the tee's fan-out to every leg and branch.
#[derive(Default)]
struct SourceCpu {
    last: Option<(std::thread::ThreadId, u64)>,
    total_ns: u64,
    frames: u64,
}

/// Gives every source buffer its sequence number and capture time (tee sink pad probe).
pub(crate) struct Stamper {
    next_seq: AtomicU64,
    cpu: Mutex<SourceCpu>,
    state: Mutex<StamperState>,
    live: bool,
    pipeline: gst::glib::WeakRef<gst::Pipeline>,
}

impl Stamper {
    /// A stamper for `pipeline`'s source (`live`: capture times from the running time).
    pub(crate) fn new(pipeline: &gst::Pipeline, live: bool) -> Arc<Stamper> {
        Arc::new(Stamper {
            next_seq: AtomicU64::new(0),
            cpu: Mutex::new(SourceCpu::default()),
            state: Mutex::new(StamperState::default()),
            live,
            pipeline: pipeline.downgrade(),
        })
    }

    fn capture_ns(
        &self,
        pts: Option<gst::ClockTime>,
        seg: Option<&gst::FormattedSegment<gst::ClockTime>>,
    ) -> u64 {
        let now = unix_now_ns();
        if !self.live {
            return now;
        }
        let (Some(pts), Some(seg), Some(pipeline)) = (pts, seg, self.pipeline.upgrade()) else {
            return now;
        };
        let (Some(rt), Some(base), Some(clock)) = (
            seg.to_running_time(pts),
            pipeline.base_time(),
            pipeline.clock(),
        ) else {
            return now;
        };
        let captured_at = base + rt;
        let clock_now = clock.time();
        // Live sources stamp buffers with the running time of capture: age = clock now - that.
        let age = clock_now.saturating_sub(captured_at).nseconds();
        if age > 10_000_000_000 {
            return now;
        }
        now.saturating_sub(age)
    }

    fn account_cpu(&self) {
        let now = thread_cpu_ns();
        let me = std::thread::current().id();
        let mut c = lock(&self.cpu);
        if let Some((tid, prev)) = c.last {
            if tid == me && now >= prev {
                c.total_ns += now - prev;
                c.frames += 1;
            }
        }
        c.last = Some((me, now));
    }

    fn stamp(&self, buffer: &mut gst::BufferRef, st: &StamperState) {
        self.account_cpu();
        let seq = self.next_seq.fetch_add(1, Ordering::AcqRel);
        if let Some(reference) = &st.reference {
            add_seq(buffer, reference, seq);
        } else {
            add_seq(buffer, &seq_reference(0, 0), seq);
        }
        if !has_capture_time(buffer) {
            let c = self.capture_ns(buffer.pts(), st.segment.as_ref());
            add_capture_time(buffer, c);
        }
    }

    /// Installs the stamping probe on `pad` (the tee's sink). The probe captures the stamper
    /// weakly; the returned [`PadProbe`] removes it when the pipeline is torn down.
    pub(crate) fn install(self: &Arc<Self>, pad: &gst::Pad) -> Option<PadProbe> {
        let me = Arc::downgrade(self);
        PadProbe::add(
            pad,
            gst::PadProbeType::BUFFER
                | gst::PadProbeType::BUFFER_LIST
                | gst::PadProbeType::EVENT_DOWNSTREAM,
            move |_, info| {
                let Some(me) = me.upgrade() else {
                    return gst::PadProbeReturn::Ok;
                };
                let mut st = lock(&me.state);
                match &mut info.data {
                    Some(gst::PadProbeData::Buffer(buffer)) => {
                        me.stamp(buffer.make_mut(), &st);
                    }
                    Some(gst::PadProbeData::BufferList(list)) => {
                        list.make_mut().foreach_mut(|mut b, _| {
                            me.stamp(b.make_mut(), &st);
                            std::ops::ControlFlow::Continue(Some(b))
                        });
                    }
                    Some(gst::PadProbeData::Event(ev)) => match ev.view() {
                        gst::EventView::Caps(c) => {
                            let s = c.caps().structure(0);
                            let w = s.and_then(|s| s.get::<i32>("width").ok()).unwrap_or(0);
                            let h = s.and_then(|s| s.get::<i32>("height").ok()).unwrap_or(0);
                            st.reference = Some(seq_reference(w.max(0) as u32, h.max(0) as u32));
                        }
                        gst::EventView::Segment(s) => {
                            st.segment = s.segment().downcast_ref::<gst::ClockTime>().cloned();
                        }
                        gst::EventView::Eos(_) => {
                            // Reported from here, not from the pipeline's EOS message: that one
                            // waits for every sink, and a branch nobody reads never gets there.
                            if let Some(p) = me.pipeline.upgrade() {
                                let s = gst::Structure::new_empty(SOURCE_EOS_MESSAGE);
                                let _ = p.post_message(
                                    gst::message::Application::builder(s).src(&p).build(),
                                );
                            }
                        }
                        _ => {}
                    },
                    _ => {}
                }
                gst::PadProbeReturn::Ok
            },
        )
    }

    /// Buffers stamped so far (the next sequence number).
    pub(crate) fn frames(&self) -> u64 {
        self.next_seq.load(Ordering::Acquire)
    }

    /// Mean CPU time (µs) of the source's streaming thread per frame since the last reset.
    pub(crate) fn cpu_per_frame_us(&self) -> f64 {
        let c = lock(&self.cpu);
        if c.frames == 0 {
            0.0
        } else {
            c.total_ns as f64 / c.frames as f64 / 1e3
        }
    }

    /// Starts a new window for [`Stamper::cpu_per_frame_us`].
    pub(crate) fn reset_cpu(&self) {
        *lock(&self.cpu) = SourceCpu::default();
    }
}
