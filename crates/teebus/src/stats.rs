//! Counters kept in Rust, at the pads, independent of how fast any consumer reads.

use crate::sync::lock;
use openral_base::percentile;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// How many inter-arrival samples a leg keeps for its percentiles (a ring; about 18 min at 60 fps).
const INTERVAL_RING: usize = 1 << 16;

/// What a leg's sink pad has seen.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LegStats {
    /// Buffers that reached the leg's sink pad.
    pub received: u64,
    /// Source sequence numbers that never reached it (sum of the jumps).
    pub gaps: u64,
    /// Sequence number of the last buffer seen.
    pub last_seq: Option<u64>,
    /// Largest time between two consecutive buffers, in ms.
    pub max_interarrival_ms: f64,
    /// Median time between consecutive buffers, in ms (over the kept window).
    pub p50_interarrival_ms: f64,
    /// 99th percentile of the time between consecutive buffers, in ms (over the kept window).
    pub p99_interarrival_ms: f64,
    /// Mean arrival rate over the kept window, frames per second.
    pub fps: f64,
}

#[derive(Default)]
struct ArrivalState {
    received: u64,
    gaps: u64,
    last_seq: Option<u64>,
    last_arrival: Option<Instant>,
    max_ns: u64,
    ring: Vec<u64>,
    next: usize,
}

/// Sequence-gap and inter-arrival accounting for one leg (updated on the streaming thread).
#[derive(Default)]
pub struct ArrivalCounter {
    state: Mutex<ArrivalState>,
}

impl ArrivalCounter {
    /// Records one buffer with the given sequence number (if it carries one).
    pub fn record(&self, seq: Option<u64>) {
        let now = Instant::now();
        let mut s = lock(&self.state);
        s.received += 1;
        if let Some(seq) = seq {
            if let Some(last) = s.last_seq {
                if seq > last + 1 {
                    s.gaps += seq - last - 1;
                }
            }
            s.last_seq = Some(seq);
        }
        if let Some(prev) = s.last_arrival {
            let dt = now.duration_since(prev).as_nanos() as u64;
            s.max_ns = s.max_ns.max(dt);
            if s.ring.len() < INTERVAL_RING {
                s.ring.push(dt);
            } else {
                let i = s.next;
                s.ring[i] = dt;
            }
            s.next = (s.next + 1) % INTERVAL_RING;
        }
        s.last_arrival = Some(now);
    }

    /// Forgets everything (a new measurement window).
    pub fn reset(&self) {
        *lock(&self.state) = ArrivalState::default();
    }

    /// A snapshot with percentiles computed over the kept window.
    pub fn snapshot(&self) -> LegStats {
        let (mut ring, received, gaps, last_seq, max_ns) = {
            let s = lock(&self.state);
            (s.ring.clone(), s.received, s.gaps, s.last_seq, s.max_ns)
        };
        ring.sort_unstable();
        let pct = |p: f64| percentile(&ring, p).map_or(0.0, |ns| ns as f64 / 1e6);
        let total: u64 = ring.iter().sum();
        let fps = if total > 0 {
            ring.len() as f64 * 1e9 / total as f64
        } else {
            0.0
        };
        LegStats {
            received,
            gaps,
            last_seq,
            max_interarrival_ms: max_ns as f64 / 1e6,
            p50_interarrival_ms: pct(0.50),
            p99_interarrival_ms: pct(0.99),
            fps,
        }
    }
}

/// What one tee branch has seen.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct BranchStats {
    /// Buffers the tee handed to the branch.
    pub received: u64,
    /// Buffers dropped, the oldest first, because the consumer side was busy (by its leaky
    /// queue, and by its appsink where that keeps the newest frames: a rate-limited branch, a
    /// CUDA branch on a CUDA bus, a branch that converts on demand).
    pub dropped: u64,
    /// Buffers skipped to respect the branch's `max_fps`.
    pub rate_limited: u64,
    /// Frames the consumer pulled.
    pub delivered: u64,
    /// Age (capture → pull) of the last delivered frame, in µs.
    pub last_lag_us: u64,
}

/// Lock-free counters behind [`BranchStats`].
#[derive(Default)]
pub struct BranchCounters {
    /// See [`BranchStats::received`].
    pub received: AtomicU64,
    /// Buffers that left the queue (to compute queue drops).
    pub dequeued: AtomicU64,
    /// Buffers that reached the appsink.
    pub passed: AtomicU64,
    /// Samples taken from the appsink (by a pull or the branch's own callback).
    pub taken: AtomicU64,
    /// Buffers a queueless branch dropped from its appsink to make room for a newer one.
    pub evicted: AtomicU64,
    /// Buffers counted as passed that the appsink turned out not to hold (it discarded them
    /// itself: flushing, outside its segment): found when an eviction finds it empty.
    pub vanished: AtomicU64,
    /// Frames taken from an on-demand branch's appsink that its converter dropped.
    pub skipped: AtomicU64,
    /// See [`BranchStats::rate_limited`].
    pub rate_limited: AtomicU64,
    /// See [`BranchStats::delivered`].
    pub delivered: AtomicU64,
    /// See [`BranchStats::last_lag_us`].
    pub last_lag_us: AtomicU64,
}

impl BranchCounters {
    /// A snapshot; `queued` is the queue's current fill level, needed to tell drops from backlog
    /// (0 for a branch without a queue, whose drops are its evictions).
    pub fn snapshot(&self, queued: u64) -> BranchStats {
        let received = self.received.load(Ordering::Acquire);
        let dequeued = self.dequeued.load(Ordering::Acquire);
        BranchStats {
            received,
            dropped: received.saturating_sub(dequeued).saturating_sub(queued)
                + self.evicted.load(Ordering::Acquire)
                + self.skipped.load(Ordering::Acquire),
            rate_limited: self.rate_limited.load(Ordering::Acquire),
            delivered: self.delivered.load(Ordering::Acquire),
            last_lag_us: self.last_lag_us.load(Ordering::Acquire),
        }
    }

    /// Frames a queueless (or rate-limited) branch's appsink holds, as its counters know it:
    /// never fewer than it holds (a sample is counted taken just after it is taken, a push just
    /// before).
    pub fn held(&self) -> u64 {
        self.passed
            .load(Ordering::Acquire)
            .saturating_sub(self.taken.load(Ordering::Acquire))
            .saturating_sub(self.evicted.load(Ordering::Acquire))
            .saturating_sub(self.vanished.load(Ordering::Acquire))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_are_the_sum_of_sequence_jumps() {
        let c = ArrivalCounter::default();
        for seq in [0, 1, 2, 5, 6, 10] {
            c.record(Some(seq));
        }
        let s = c.snapshot();
        assert_eq!(s.received, 6);
        assert_eq!(s.gaps, 2 + 3);
        assert_eq!(s.last_seq, Some(10));
        assert!(s.p99_interarrival_ms >= s.p50_interarrival_ms);
        c.reset();
        assert_eq!(c.snapshot().received, 0);
    }

    #[test]
    fn branch_drops_exclude_backlog() {
        let c = BranchCounters::default();
        c.received.store(10, Ordering::Release);
        c.dequeued.store(6, Ordering::Release);
        assert_eq!(c.snapshot(2).dropped, 2);
        assert_eq!(c.snapshot(9).dropped, 0);
        c.evicted.store(3, Ordering::Release);
        assert_eq!(c.snapshot(9).dropped, 3);
    }

    #[test]
    fn held_counts_what_reached_the_appsink_less_what_left_it() {
        let c = BranchCounters::default();
        c.passed.store(10, Ordering::Release);
        c.taken.store(6, Ordering::Release);
        c.evicted.store(3, Ordering::Release);
        assert_eq!(c.held(), 1);
        c.taken.store(8, Ordering::Release);
        assert_eq!(c.held(), 0, "saturates, never wraps");
    }
}
