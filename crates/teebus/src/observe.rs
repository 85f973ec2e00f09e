//! Observations across cameras: what a policy reads from a robot with several cameras.
//!
//! ```text
//! camera A bus ─► tee ─► observe branch ─► appsink ─(new-sample)─► FrameRing A ─┐
//! camera B bus ─► tee ─► observe branch ─► appsink ─(new-sample)─► FrameRing B ─┼─► Observer::observe
//! camera C bus ─► tee ─► observe branch ─► appsink ─(new-sample)─► FrameRing C ─┘   one frame per camera
//! ```
//!
//! Each camera's observation branch keeps its last few samples in a [`FrameRing`]: the samples
//! themselves (buffer references, nothing copied), so a frame handed out later is the buffer the
//! branch delivered; for a branch that converts on demand (a system branch without a rate limit
//! on a system bus) that is the tee's frame, which [`Branch::frame`] converts when it is handed
//! out. [`Observer::observe`] picks one frame per camera by capture time
//! ([`match_times`]) and says, for every camera it leaves out, why ([`Absence`]); it waits only
//! when asked to and never past its timeout.
//!
//! Locks: a ring's `frames` and the observer's `cameras` are *leaves*; the shared [`Signal`]'s
//! mutex is taken after a ring's lock is let go. The appsink callback that fills a ring runs on
//! the branch's streaming thread (the tee's, for a branch without a queue: a CUDA branch on a
//! CUDA bus, a branch that converts on demand), never blocks, and takes only its ring's lock, then the signal's.

use crate::sync::lock;
use crate::{Branch, Error, Result};
use std::collections::VecDeque;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex, Weak};
use std::time::{Duration, Instant};

/// How many recent frames a camera's ring keeps unless told otherwise: enough to pair frames
/// a few periods apart, few enough that a decoder's fixed pool is never held up by it.
pub const DEFAULT_RING_DEPTH: usize = 4;

/// Wakes observers waiting for frames: a generation counter every ring bumps on a new frame.
#[derive(Default)]
pub(crate) struct Signal {
    generation: Mutex<u64>,
    cv: Condvar,
}

impl Signal {
    fn bump(&self) {
        *lock(&self.generation) += 1;
        self.cv.notify_all();
    }

    fn generation(&self) -> u64 {
        *lock(&self.generation)
    }

    /// Waits until the generation moves past `seen` or `until` passes.
    fn wait_past(&self, seen: u64, until: Instant) {
        let mut g = lock(&self.generation);
        while *g == seen {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return;
            }
            g = match self.cv.wait_timeout(g, left) {
                Ok((g, _)) => g,
                Err(poisoned) => poisoned.into_inner().0,
            };
        }
    }
}

/// One recent frame of a ring: the sample as the branch delivered it and its identity.
#[derive(Clone)]
pub struct Recent {
    /// The sample (buffer and caps), shared, not copied: as the tee carries it where the branch
    /// converts on demand (make it the branch's frame with [`Branch::frame`]).
    pub sample: gst::Sample,
    /// Capture time, ns since the Unix epoch.
    pub capture_ns: u64,
    /// Per-source sequence number.
    pub seq: u64,
}

/// A camera's last few frames, filled by its observation branch's appsink.
pub struct FrameRing {
    frames: Mutex<VecDeque<Recent>>,
    depth: usize,
    branch: Branch,
    signal: Arc<Signal>,
}

impl FrameRing {
    /// Takes over `branch`'s appsink: every sample goes into the ring (the oldest out past
    /// `depth`), and nothing is left to pull from the branch. The branch still counts what it
    /// delivers. Frames keep coming as long as the branch is attached.
    fn tap(branch: &Branch, depth: usize, signal: Arc<Signal>) -> Arc<FrameRing> {
        let ring = Arc::new(FrameRing {
            frames: Mutex::new(VecDeque::with_capacity(depth + 1)),
            depth: depth.max(1),
            branch: branch.clone(),
            signal,
        });
        let weak: Weak<FrameRing> = Arc::downgrade(&ring);
        let counters = Arc::downgrade(&branch.inner);
        branch.inner.appsink.set_callbacks(
            gst_app::AppSinkCallbacks::builder()
                .new_sample(move |sink| {
                    // Every sample waiting, without blocking: on a CUDA bus this runs on the
                    // tee's thread, and a pull of the same branch may have taken one first.
                    while let Some(sample) = sink.try_pull_sample(gst::ClockTime::ZERO) {
                        let branch = counters.upgrade();
                        if let Some(b) = &branch {
                            b.counters.taken.fetch_add(1, Ordering::AcqRel);
                        }
                        if let Some(ring) = weak.upgrade() {
                            let recent = ring.push(sample);
                            if let Some(b) = branch {
                                let age = crate::meta::unix_now_ns().saturating_sub(recent);
                                Branch { inner: b }.delivered(age / 1000);
                            }
                        }
                    }
                    Ok(gst::FlowSuccess::Ok)
                })
                .build(),
        );
        ring
    }

    /// Keeps `sample` (dropping the oldest past the depth) and wakes observers; returns its
    /// capture time.
    fn push(&self, sample: gst::Sample) -> u64 {
        let id = sample
            .buffer()
            .and_then(crate::meta::read_identity)
            .unwrap_or_default();
        let capture_ns = if id.capture_ns > 0 {
            id.capture_ns
        } else {
            crate::meta::unix_now_ns()
        };
        {
            let mut frames = lock(&self.frames);
            frames.push_back(Recent {
                sample,
                capture_ns,
                seq: id.seq,
            });
            while frames.len() > self.depth {
                frames.pop_front();
            }
        }
        self.signal.bump();
        capture_ns
    }

    /// The frames kept now, oldest first.
    pub fn recent(&self) -> Vec<Recent> {
        lock(&self.frames).iter().cloned().collect()
    }

    /// The branch the ring reads.
    pub fn branch(&self) -> &Branch {
        &self.branch
    }

    /// Why the ring gets no more frames, if it does not: its branch was detached, failed or
    /// reached the end of the stream.
    pub fn ended(&self) -> Option<String> {
        if !self.branch.is_attached() {
            return Some("its observation branch is detached (the bus stopped)".into());
        }
        if let Some(e) = self.branch.last_error() {
            return Some(format!("its observation branch failed: {e}"));
        }
        self.branch.is_eos().then(|| "its stream ended".to_string())
    }
}

/// Why a camera is left out of an observation.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Absence {
    /// The camera has no observation branch (its bus is not running).
    NotRunning,
    /// No frame has arrived yet.
    NoFrame,
    /// Its newest frame is older than the observation's `max_age`.
    Stale {
        /// How old its newest frame is, ns.
        age_ns: u64,
    },
    /// None of its recent frames is within `max_skew` of the other cameras' frames.
    Unmatched {
        /// How far its nearest frame is from the set's reference time, ns.
        off_ns: u64,
    },
    /// It gets no more frames (why, in words).
    Ended(String),
}

impl Absence {
    /// In words, for a log line or a policy's report.
    pub fn describe(&self) -> String {
        let ms = |ns: &u64| *ns as f64 / 1e6;
        match self {
            Absence::NotRunning => "not running (no observation branch)".into(),
            Absence::NoFrame => "no frame yet".into(),
            Absence::Stale { age_ns } => {
                format!("stale: its newest frame is {:.1} ms old", ms(age_ns))
            }
            Absence::Unmatched { off_ns } => format!(
                "unmatched: its nearest frame is {:.1} ms from the set",
                ms(off_ns)
            ),
            Absence::Ended(why) => format!("ended: {why}"),
        }
    }

    /// A stable name of the variant: `not_running`, `no_frame`, `stale`, `unmatched`, `ended`.
    pub fn kind(&self) -> &'static str {
        match self {
            Absence::NotRunning => "not_running",
            Absence::NoFrame => "no_frame",
            Absence::Stale { .. } => "stale",
            Absence::Unmatched { .. } => "unmatched",
            Absence::Ended(_) => "ended",
        }
    }
}

/// Picks one frame per camera by capture time. `times[c]` are camera `c`'s capture times,
/// oldest first; `now_ns` is when the set is taken.
///
/// A camera whose newest frame is older than `max_age_ns` is [`Absence::Stale`]. Among the
/// others, each camera's newest frame that lies within `max_skew_ns` of the newest frame of all
/// is a candidate reference time; for a reference, every camera offers its frame nearest to
/// it, those farther than `max_skew_ns` are left out, and then the farthest are left out until
/// the set's skew (newest minus oldest chosen) is at most `max_skew_ns`. The set kept is the
/// one with the most cameras, then the smallest skew, then the newest reference. The rule that
/// a reference be recent is what keeps a camera that died out of the sets within `max_skew_ns`
/// of its last frame, instead of holding every set back to that frame.
///
/// Returns, per camera, the index of its chosen frame or why it has none, and the reference.
pub fn match_times(
    times: &[&[u64]],
    now_ns: u64,
    max_skew_ns: u64,
    max_age_ns: u64,
) -> (Vec<std::result::Result<usize, Absence>>, Option<u64>) {
    let mut out: Vec<std::result::Result<usize, Absence>> = times
        .iter()
        .map(|t| match t.last() {
            None => Err(Absence::NoFrame),
            Some(&newest) if now_ns.saturating_sub(newest) > max_age_ns => Err(Absence::Stale {
                age_ns: now_ns.saturating_sub(newest),
            }),
            Some(_) => Ok(0),
        })
        .collect();
    let fresh: Vec<usize> = (0..times.len()).filter(|&c| out[c].is_ok()).collect();
    let Some(newest) = fresh.iter().filter_map(|&c| times[c].last()).max().copied() else {
        return (out, None);
    };
    // (cameras kept, skew, reference, choice per fresh camera)
    let mut best: Option<(usize, u64, u64, Vec<Option<usize>>)> = None;
    for &pc in &fresh {
        let p = times[pc][times[pc].len() - 1];
        if newest - p > max_skew_ns {
            continue;
        }
        let (pick, skew) = set_around(times, &fresh, p, max_skew_ns);
        let kept = pick.iter().flatten().count();
        let better = best.as_ref().is_none_or(|(k, s, r, _)| {
            (kept, std::cmp::Reverse(skew), p) > (*k, std::cmp::Reverse(*s), *r)
        });
        if better {
            best = Some((kept, skew, p, pick));
        }
    }
    let Some((_, _, reference, choice)) = best else {
        return (out, None);
    };
    for (&c, k) in fresh.iter().zip(choice) {
        out[c] = match k {
            Some(i) => Ok(i),
            None => Err(Absence::Unmatched {
                off_ns: nearest(times[c], reference).1,
            }),
        };
    }
    (out, Some(reference))
}

/// The index of the frame in `times` nearest to `p`, and how far it is (ties: the newer).
fn nearest(times: &[u64], p: u64) -> (usize, u64) {
    let mut best = (0, u64::MAX);
    for (i, &t) in times.iter().enumerate() {
        let d = t.abs_diff(p);
        if d <= best.1 {
            best = (i, d);
        }
    }
    best
}

/// The set around reference `p`: each of the `fresh` cameras' frame nearest to it, those
/// farther than `max_skew_ns` left out, then the farthest left out until the set's skew is at
/// most `max_skew_ns`. Returns the choice per fresh camera and the set's skew.
fn set_around(
    times: &[&[u64]],
    fresh: &[usize],
    p: u64,
    max_skew_ns: u64,
) -> (Vec<Option<usize>>, u64) {
    let mut pick: Vec<Option<(usize, u64)>> = fresh
        .iter()
        .map(|&c| Some(nearest(times[c], p)).filter(|&(_, d)| d <= max_skew_ns))
        .collect();
    let span = |pick: &[Option<(usize, u64)>]| {
        let chosen = fresh
            .iter()
            .zip(pick)
            .filter_map(|(&c, k)| k.map(|(i, _)| times[c][i]));
        let (lo, hi) = chosen.fold((u64::MAX, 0), |(lo, hi), t| (lo.min(t), hi.max(t)));
        hi.saturating_sub(lo)
    };
    let mut skew = span(&pick);
    while skew > max_skew_ns {
        // Leave out the frame farthest from the reference (never the reference's own).
        if let Some(far) = (0..pick.len()).max_by_key(|&k| pick[k].map_or(0, |(_, d)| d)) {
            pick[far] = None;
        }
        skew = span(&pick);
    }
    (pick.iter().map(|k| k.map(|(i, _)| i)).collect(), skew)
}

/// What an observation asks for.
#[derive(Clone, Copy, Debug)]
pub struct ObserveOptions {
    /// The most the chosen frames' capture times may differ.
    pub max_skew: Duration,
    /// The oldest a camera's newest frame may be.
    pub max_age: Duration,
    /// How long to wait for a complete set (when `wait`).
    pub timeout: Duration,
    /// Wait up to `timeout` for every camera, instead of answering at once.
    pub wait: bool,
}

/// One frame per camera, matched by capture time.
pub struct Observation {
    /// The cameras asked for, in the order asked.
    pub cameras: Vec<String>,
    /// Per camera: its frame, or why it is left out.
    pub frames: Vec<std::result::Result<Recent, Absence>>,
    /// The capture time the set was matched around, if any frame was chosen.
    pub reference_ns: Option<u64>,
    /// Newest minus oldest capture time of the chosen frames, ns.
    pub skew_ns: u64,
    /// When the set was taken, ns since the Unix epoch (ages are measured to it).
    pub taken_ns: u64,
}

impl Observation {
    /// Whether every camera asked for has a frame.
    pub fn is_complete(&self) -> bool {
        self.frames.iter().all(|f| f.is_ok())
    }
}

/// The rings of a robot's cameras, and observations across them.
pub struct Observer {
    cameras: Mutex<Vec<(String, Option<Arc<FrameRing>>)>>,
    signal: Arc<Signal>,
    depth: usize,
}

impl Observer {
    /// An observer of the cameras `names`, keeping `depth` recent frames of each.
    ///
    /// # Errors
    /// [`Error::Spec`] for no cameras, a repeated or empty name, or a depth of 0.
    pub fn new(names: &[String], depth: usize) -> Result<Observer> {
        if names.is_empty() {
            return Err(Error::Spec("an observer needs at least one camera".into()));
        }
        if depth == 0 || depth > 64 {
            return Err(Error::Spec(format!(
                "ring depth {depth} is invalid (1..=64)"
            )));
        }
        for (i, n) in names.iter().enumerate() {
            if n.is_empty() || names[..i].contains(n) {
                return Err(Error::Spec(format!(
                    "camera name '{n}' is empty or repeated"
                )));
            }
        }
        Ok(Observer {
            cameras: Mutex::new(names.iter().map(|n| (n.clone(), None)).collect()),
            signal: Arc::new(Signal::default()),
            depth,
        })
    }

    /// The cameras, in order.
    pub fn cameras(&self) -> Vec<String> {
        lock(&self.cameras).iter().map(|(n, _)| n.clone()).collect()
    }

    /// Makes `branch` camera `name`'s observation branch (replacing an earlier one, as after a
    /// restart of its bus): its frames fill the camera's ring from now on.
    ///
    /// # Errors
    /// [`Error::Spec`] for a camera the observer does not have.
    pub fn tap(&self, name: &str, branch: &Branch) -> Result<()> {
        let ring = FrameRing::tap(branch, self.depth, self.signal.clone());
        let mut cams = lock(&self.cameras);
        let slot = cams
            .iter_mut()
            .find(|(n, _)| n == name)
            .ok_or_else(|| Error::Spec(format!("no camera named '{name}'")))?;
        slot.1 = Some(ring);
        drop(cams);
        self.signal.bump();
        Ok(())
    }

    /// Forgets camera `name`'s ring (its bus is going away); its frames are let go.
    pub fn untap(&self, name: &str) {
        if let Some(slot) = lock(&self.cameras).iter_mut().find(|(n, _)| n == name) {
            slot.1 = None;
        }
        self.signal.bump();
    }

    /// The ring of camera `name`, if it has one.
    pub fn ring(&self, name: &str) -> Option<Arc<FrameRing>> {
        lock(&self.cameras)
            .iter()
            .find(|(n, _)| n == name)
            .and_then(|(_, r)| r.clone())
    }

    fn rings(&self, names: &[String]) -> Result<Vec<Option<Arc<FrameRing>>>> {
        let cams = lock(&self.cameras);
        names
            .iter()
            .map(|n| {
                cams.iter()
                    .find(|(c, _)| c == n)
                    .map(|(_, r)| r.clone())
                    .ok_or_else(|| Error::Spec(format!("no camera named '{n}'")))
            })
            .collect()
    }

    /// One frame per camera of `names` (every camera when empty), matched by capture time
    /// ([`match_times`]). At once, or with `opts.wait` as soon as every camera has a frame in
    /// the set, and at the latest after `opts.timeout`, with the cameras still missing left
    /// out and marked.
    ///
    /// # Errors
    /// [`Error::Spec`] for a camera the observer does not have.
    pub fn observe(&self, names: &[String], opts: &ObserveOptions) -> Result<Observation> {
        let names: Vec<String> = if names.is_empty() {
            self.cameras()
        } else {
            names.to_vec()
        };
        let deadline = Instant::now() + opts.timeout;
        loop {
            let seen = self.signal.generation();
            let obs = self.take(&names, opts)?;
            if obs.is_complete() || !opts.wait || Instant::now() >= deadline {
                return Ok(obs);
            }
            self.signal.wait_past(seen, deadline);
        }
    }

    fn take(&self, names: &[String], opts: &ObserveOptions) -> Result<Observation> {
        let rings = self.rings(names)?;
        let recent: Vec<Vec<Recent>> = rings
            .iter()
            .map(|r| r.as_ref().map(|r| r.recent()).unwrap_or_default())
            .collect();
        let times: Vec<Vec<u64>> = recent
            .iter()
            .map(|v| v.iter().map(|f| f.capture_ns).collect())
            .collect();
        let slices: Vec<&[u64]> = times.iter().map(Vec::as_slice).collect();
        let taken_ns = crate::meta::unix_now_ns();
        let ns = |d: Duration| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        let (picks, reference_ns) =
            match_times(&slices, taken_ns, ns(opts.max_skew), ns(opts.max_age));
        let mut frames = Vec::with_capacity(names.len());
        let (mut lo, mut hi) = (u64::MAX, 0u64);
        for ((pick, ring), mut rec) in picks.into_iter().zip(&rings).zip(recent) {
            let f = match (pick, ring) {
                (_, None) => Err(Absence::NotRunning),
                (Ok(i), _) => {
                    let f = rec.swap_remove(i);
                    lo = lo.min(f.capture_ns);
                    hi = hi.max(f.capture_ns);
                    Ok(f)
                }
                // A camera that gets no more frames says so rather than only "stale".
                (Err(a), Some(r)) => Err(r.ended().map(Absence::Ended).unwrap_or(a)),
            };
            frames.push(f);
        }
        Ok(Observation {
            cameras: names.to_vec(),
            frames,
            reference_ns,
            skew_ns: hi.saturating_sub(lo),
            taken_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn run(
        times: &[&[u64]],
        now: u64,
        skew: u64,
        age: u64,
    ) -> Vec<std::result::Result<usize, Absence>> {
        match_times(times, now, skew * MS, age * MS).0
    }

    #[test]
    fn frames_are_paired_by_capture_time_not_by_arrival() {
        // A at 0, 33, 66; B at 20, 53, 86 (a camera 20 ms out of phase); C at 10, 43, 76.
        let a = [0, 33 * MS, 66 * MS];
        let b = [20 * MS, 53 * MS, 86 * MS];
        let c = [10 * MS, 43 * MS, 76 * MS];
        let got = run(&[&a, &b, &c], 90 * MS, 20, 100);
        // Reference B's 86: A's 66 (20 away) and C's 76: skew 20.
        assert_eq!(got, vec![Ok(2), Ok(2), Ok(2)]);
        // With 12 ms allowed no three frames fit (A and B are 20 ms apart): two do.
        let got = run(&[&a, &b, &c], 90 * MS, 12, 100);
        assert_eq!(got.iter().filter(|r| r.is_ok()).count(), 2, "{got:?}");
    }

    #[test]
    fn a_stale_camera_is_left_out_and_says_how_old() {
        let a = [100 * MS];
        let b = [10 * MS];
        let got = run(&[&a, &b], 110 * MS, 20, 50);
        assert_eq!(got[0], Ok(0));
        assert_eq!(got[1], Err(Absence::Stale { age_ns: 100 * MS }));
        assert_eq!(run(&[&a, &[]], 110 * MS, 20, 50)[1], Err(Absence::NoFrame));
    }

    #[test]
    fn a_camera_that_stopped_is_unmatched_once_the_others_move_on() {
        // B's last frame is at 40; A and C go on at 33 ms. Within max_age, but not current.
        let a = [33 * MS, 66 * MS, 99 * MS];
        let b = [7 * MS, 40 * MS];
        let c = [35 * MS, 68 * MS, 101 * MS];
        let (got, reference) = match_times(&[&a, &b, &c], 105 * MS, 20 * MS, 500 * MS);
        assert_eq!(got[0], Ok(2));
        assert_eq!(got[2], Ok(2));
        assert_eq!(got[1], Err(Absence::Unmatched { off_ns: 61 * MS }));
        assert_eq!(reference, Some(101 * MS));
    }

    #[test]
    fn a_slow_reader_still_gets_frames_of_one_moment() {
        // Rings of four frames each; the reader comes late: the newest matching set is chosen.
        let a = [0, 33 * MS, 66 * MS, 99 * MS];
        let b = [MS, 34 * MS, 67 * MS, 100 * MS];
        let got = run(&[&a, &b], 200 * MS, 5, 500);
        assert_eq!(got, vec![Ok(3), Ok(3)]);
    }
}
