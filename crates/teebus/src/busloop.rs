//! The bus loop: the `openral-bus` thread reads the pipeline's bus and attributes each message
//! (an error to a branch, the source or the rest; a missing decoder; the source's end; a
//! restart its EOS probe asked for), then runs the restart that is due. Before that, on the
//! posting thread, the sync handler answers CUDA `need-context` queries and puts branch
//! streaming tasks on background threads ([`crate::taskpool`]).

use crate::events::{EventKind, RESTART_MESSAGE, SOURCE_EOS_MESSAGE};
use crate::state::Inner;
use crate::sync::lock;
use gst::prelude::*;
use std::sync::Weak;

/// The pipeline's one sync handler (GStreamer keeps one per bus): runs on the thread that
/// posts, so it only answers `need-context` with `cuda` (a CUDA bus's context) and places
/// branch tasks; everything else passes to [`bus_loop`].
pub(crate) fn install_sync_handler(pipeline: &gst::Pipeline, cuda: Option<gst::Context>) {
    let Some(bus) = pipeline.bus() else { return };
    let pool = crate::taskpool::BranchTaskPool::default();
    bus.set_sync_handler(move |_, msg| {
        if let Some(context) = &cuda {
            if crate::cuda::answer_need_context(msg, context) {
                return gst::BusSyncReply::Drop;
            }
        }
        crate::taskpool::place_task(msg, &pool);
        gst::BusSyncReply::Pass
    });
}

/// The bus thread's body: ends when the pipeline is gone or stopping.
pub(crate) fn bus_loop(weak: Weak<Inner>, bus: gst::Bus) {
    loop {
        let Some(inner) = weak.upgrade() else { return };
        if inner.stopping.is_set() {
            return;
        }
        if let Some(msg) = bus.timed_pop(gst::ClockTime::from_mseconds(20)) {
            inner.handle(&msg);
        }
        inner.run_due_restart();
        inner.check_reconnected();
    }
}

impl Inner {
    /// Acts on one message of the pipeline's bus (on the bus thread).
    pub(crate) fn handle(&self, msg: &gst::Message) {
        let origin_obj = msg.src();
        let origin = origin_obj
            .map(|o| o.path_string().to_string())
            .unwrap_or_default();
        match msg.view() {
            gst::MessageView::Error(e) => self.source_or_branch_error(e, origin_obj, origin),
            gst::MessageView::Element(_) => {
                let Some(missing) = crate::MissingPlugin::from_message(msg) else {
                    return;
                };
                if !missing.is_visual() {
                    return; // an audio track nobody decodes stops nothing
                }
                self.push_event(EventKind::Warning, missing.explain(), origin, None);
                let mut st = lock(&self.status);
                if !st.missing.contains(&missing) && st.missing.len() < 8 {
                    st.missing.push(missing);
                }
            }
            gst::MessageView::Warning(w) => {
                self.push_event(EventKind::Warning, w.error().to_string(), origin, None);
            }
            gst::MessageView::Eos(_) => self.source_ended(origin),
            gst::MessageView::Application(a)
                if a.structure()
                    .is_some_and(|s| s.name() == SOURCE_EOS_MESSAGE) =>
            {
                self.source_ended(origin)
            }
            gst::MessageView::Application(a)
                if a.structure().is_some_and(|s| s.name() == RESTART_MESSAGE)
                    && !self.stopping.is_set() =>
            {
                self.restart_asked(origin)
            }
            _ => {}
        }
    }
    /// An error message: a branch's goes to that branch; a started live source's (or its CUDA
    /// feed's) has it rebuilt; any other stops the bus.
    fn source_or_branch_error(
        &self,
        e: &gst::message::Error,
        origin_obj: Option<&gst::Object>,
        origin: String,
    ) {
        let text = match e.debug() {
            Some(d) => format!("{} ({d})", e.error()),
            None => e.error().to_string(),
        };
        let Some(obj) = origin_obj else {
            self.fatal(text, origin);
            return;
        };
        if obj != self.pipeline.upcast_ref::<gst::Object>() && !obj.has_as_ancestor(&self.pipeline)
        {
            // From a source bin or branch that was already removed.
            return;
        }
        if let Some(branch) = self.tees.branch_of(obj) {
            branch.set_error(text.clone());
            self.push_event(
                EventKind::BranchError,
                text,
                origin,
                Some(branch.name().to_string()),
            );
            return;
        }
        let text = self.with_missing_plugins(text);
        let feed = self.is_feed_object(obj);
        if feed || self.is_source_object(obj) {
            let started = lock(&self.status).started;
            let cuda = self.recovers_device_errors();
            if started && (self.reconnects() || cuda) && !self.stopping.is_set() {
                if cuda {
                    lock(&self.source).cycle_feed = true;
                }
                let text = if feed {
                    format!("the CUDA feed failed: {text}")
                } else {
                    text
                };
                self.push_event(EventKind::SourceLost, text, origin, None);
                self.schedule_restart(false);
                return;
            }
        }
        self.fatal(text, origin);
    }

    /// The source's EOS probe asked for a restart: from the start where it loops, as a
    /// reconnect where it is live.
    fn restart_asked(&self, origin: String) {
        if self.spec.loops() {
            self.push_event(
                EventKind::Looped,
                "playing again from the start".into(),
                origin,
                None,
            );
            self.schedule_restart(true);
        } else {
            self.push_event(
                EventKind::SourceLost,
                "the live source ended".into(),
                origin,
                None,
            );
            self.schedule_restart(false);
        }
    }
}
