//! What the bus reports: its state, its events, and the bounded log consumers read them from.

use crate::meta::unix_now_ns;
use crate::sync::{lock, wait_timeout};
use std::collections::VecDeque;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// Events kept for [`crate::CameraPipeline::next_event`]; past that the oldest go.
const EVENT_LOG: usize = 512;

/// The application message a source's EOS probe posts when a looping file or a live source
/// ended and must be rebuilt (the EOS itself never reaches the tee).
pub(crate) const RESTART_MESSAGE: &str = "openral-restart";
/// The application message the stamper posts when the source's EOS reaches the tee.
pub(crate) const SOURCE_EOS_MESSAGE: &str = "openral-source-eos";

/// What happened on the bus.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    /// An element reported an error that stopped the pipeline.
    Error,
    /// An element reported a warning.
    Warning,
    /// The source ended and the pipeline reached end of stream.
    Eos,
    /// The source failed (or ended) and will be rebuilt.
    SourceLost,
    /// A rebuild of the source is scheduled.
    Reconnecting,
    /// A rebuilt source is producing frames again.
    Reconnected,
    /// A looping file started again from the beginning.
    Looped,
    /// An element inside a branch failed; only that branch is affected.
    BranchError,
}

impl EventKind {
    /// A stable snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            EventKind::Error => "error",
            EventKind::Warning => "warning",
            EventKind::Eos => "eos",
            EventKind::SourceLost => "source_lost",
            EventKind::Reconnecting => "reconnecting",
            EventKind::Reconnected => "reconnected",
            EventKind::Looped => "looped",
            EventKind::BranchError => "branch_error",
        }
    }
}

/// One event on the bus.
#[derive(Clone, Debug)]
pub struct BusEvent {
    /// What happened.
    pub kind: EventKind,
    /// In words.
    pub message: String,
    /// The element path it came from, if any.
    pub origin: String,
    /// The branch it concerns, for branch errors.
    pub branch: Option<String>,
    /// When, ns since the Unix epoch.
    pub at_ns: u64,
}

/// Where the bus is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BusState {
    /// Built, never started.
    Created,
    /// Frames flow (or a live source is being reconnected).
    Playing,
    /// Paused.
    Paused,
    /// The source ended.
    Eos,
    /// A fatal error stopped the pipeline (see `last_error`).
    Error,
    /// Stopped by the application.
    Stopped,
}

impl BusState {
    /// A stable snake_case name.
    pub fn as_str(self) -> &'static str {
        match self {
            BusState::Created => "created",
            BusState::Playing => "playing",
            BusState::Paused => "paused",
            BusState::Eos => "eos",
            BusState::Error => "error",
            BusState::Stopped => "stopped",
        }
    }
}

/// The bus's events, oldest first, bounded to [`EVENT_LOG`]; readers wait on a condvar.
#[derive(Default)]
pub(crate) struct EventLog {
    events: Mutex<VecDeque<BusEvent>>,
    added: Condvar,
}

impl EventLog {
    /// Records an event (dropping the oldest past [`EVENT_LOG`]) and wakes readers.
    pub(crate) fn push(
        &self,
        kind: EventKind,
        message: String,
        origin: String,
        branch: Option<String>,
    ) {
        let mut ev = lock(&self.events);
        if ev.len() >= EVENT_LOG {
            ev.pop_front();
        }
        ev.push_back(BusEvent {
            kind,
            message,
            origin,
            branch,
            at_ns: unix_now_ns(),
        });
        drop(ev);
        self.added.notify_all();
    }

    /// The oldest event not yet read, waiting up to `timeout`.
    pub(crate) fn next(&self, timeout: Duration) -> Option<BusEvent> {
        let deadline = Instant::now() + timeout;
        let mut ev = lock(&self.events);
        loop {
            if let Some(e) = ev.pop_front() {
                return Some(e);
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            ev = wait_timeout(&self.added, ev, deadline - now);
        }
    }
}
