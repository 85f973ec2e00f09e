//! Live tee branches: attach a consumer to the camera's tee while it plays, detach it when done.
//!
//! ```text
//!                          ┌─► (permanent legs: policy, observability)
//! source ─► tee ───────────┤
//!  openral_cam_tee         └─► request pad ─► [ queue leaky=downstream max-size-buffers=N
//!  allow-not-linked=true                         ─► (rate limit probe) ─► convert/scale
//!                                                ─► capsfilter ─► appsink ]  openral_branch_<name>
//! ```
//!
//! Attach: build the branch bin, add it, request a tee src pad, block it with a pad probe, link,
//! sync the bin's state with the pipeline, unblock. Detach: block the tee pad with an IDLE probe
//! and unlink inside it, release the request pad, then (on the reaper thread, since it waits
//! for the branch's streaming thread) set the bin to NULL and remove it; `settle` waits for that.
//!
//! Isolation: the queue is leaky, so whatever the consumer does (never pulls, pulls slowly,
//! dies), the tee's streaming thread never waits on a branch; the queue answers serialized
//! queries (a renegotiation's ALLOCATION, DRAIN) itself rather than queueing them behind unread
//! frames. The appsink does not drop: when the consumer is behind, the branch thread waits in
//! the appsink and the queue leaks the oldest frames, so every drop is counted in one place.
//! A CUDA branch on a CUDA bus has no queue and no thread: its capsfilter answers those queries,
//! and its appsink keeps the newest `queue_depth` frames, the oldest evicted and counted before
//! each push (see `leg.rs`), so the tee's thread never waits there either.
//!
//! Locks: `TeeManager::topology`, `TeeManager::branches`, a branch's `pads` and the reaper's;
//! their order is the crate's (see `# Lock order` in lib.rs).

use crate::branch::{Branch, BranchInner, BranchPads, BranchSpec};
use crate::convert::LegMemory;
use crate::defaults::BRANCH_QUEUE_BYTES;
use crate::element::{static_pad, PadProbe};
use crate::format::Memory;
use crate::leg::{build_leg, LegSpec};
use crate::stats::BranchCounters;
use crate::sync::{lock, read, wait_timeout, write};
use crate::{Error, PixelFormat, Result};
use gst::prelude::*;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Condvar, Mutex, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::{Duration, Instant};

/// Prefix of every branch bin's name.
pub const BRANCH_PREFIX: &str = "openral_branch_";

const MIB: f64 = 1024.0 * 1024.0;

/// Finishes detached branches off the caller's thread: setting a bin to NULL waits for its
/// streaming thread, which may be in the middle of converting a frame (milliseconds at 1080p).
/// By then the branch is already unlinked and its tee pad released, so nothing reaches it.
struct Reaper {
    topology: Arc<RwLock<()>>,
    tx: Mutex<Option<mpsc::Sender<Reaped>>>,
    pending: Arc<(Mutex<usize>, Condvar)>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

/// A detached branch's bin and the probes on its pads, removed once the bin is at NULL.
struct Reaped {
    bin: gst::Bin,
    probes: Vec<PadProbe>,
}

impl Reaper {
    fn new(pipeline: &gst::Pipeline, topology: Arc<RwLock<()>>) -> Reaper {
        let (tx, rx) = mpsc::channel::<Reaped>();
        let topo = topology.clone();
        let pending = Arc::new((Mutex::new(0usize), Condvar::new()));
        let p2 = pending.clone();
        let weak = pipeline.downgrade();
        let thread = std::thread::Builder::new()
            .name("openral-reaper".into())
            .spawn(move || {
                for reaped in rx {
                    {
                        let _t = read(&topo);
                        finish_bin(reaped, weak.upgrade().as_ref());
                    }
                    let (count, cv) = &*p2;
                    let mut n = lock(count);
                    *n = n.saturating_sub(1);
                    cv.notify_all();
                }
            })
            .ok();
        Reaper {
            topology,
            tx: Mutex::new(thread.as_ref().map(|_| tx)),
            pending,
            thread: Mutex::new(thread),
        }
    }

    fn reap(&self, reaped: Reaped, pipeline: &gst::Pipeline) {
        let tx = lock(&self.tx).clone();
        if let Some(tx) = tx {
            let (count, _) = &*self.pending;
            *lock(count) += 1;
            if let Err(mpsc::SendError(reaped)) = tx.send(reaped) {
                *lock(count) -= 1;
                let _t = read(&self.topology);
                finish_bin(reaped, Some(pipeline));
            }
        } else {
            let _t = read(&self.topology);
            finish_bin(reaped, Some(pipeline));
        }
    }

    fn settle(&self, timeout: Duration) -> bool {
        let (count, cv) = &*self.pending;
        let deadline = Instant::now() + timeout;
        let mut n = lock(count);
        while *n > 0 {
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            n = wait_timeout(cv, n, deadline - now);
        }
        true
    }

    fn pending(&self) -> usize {
        *lock(&self.pending.0)
    }
}

impl Drop for Reaper {
    fn drop(&mut self) {
        lock(&self.tx).take();
        if let Some(t) = lock(&self.thread).take() {
            let _ = t.join();
        }
    }
}

/// Sets a detached bin to NULL, removes it from the pipeline, then removes its probes (nothing
/// flows through its pads any more).
fn finish_bin(reaped: Reaped, pipeline: Option<&gst::Pipeline>) {
    let Reaped { bin, probes } = reaped;
    let _ = bin.set_state(gst::State::Null);
    if let (Some(p), Some(_)) = (pipeline, bin.parent()) {
        let _ = p.remove(&bin);
    }
    drop(probes);
}

/// Attaches and detaches branches on the camera tee.
pub struct TeeManager {
    pipeline: gst::Pipeline,
    tee: gst::Element,
    sensor_id: Arc<str>,
    branches: Mutex<HashMap<String, Branch>>,
    next_id: AtomicU64,
    topology: Arc<RwLock<()>>,
    reaper: Reaper,
    /// What the tee carries.
    memory: Memory,
    /// The tee's pixel format when it carries CUDA memory.
    device_format: PixelFormat,
    /// Whether the pipeline has a CUDA context to give CUDA elements.
    cuda_ready: bool,
}

impl TeeManager {
    pub(crate) fn new(
        pipeline: gst::Pipeline,
        tee: gst::Element,
        sensor_id: Arc<str>,
        memory: Memory,
        device_format: PixelFormat,
        cuda_ready: bool,
    ) -> Self {
        let topology = Arc::new(RwLock::new(()));
        TeeManager {
            reaper: Reaper::new(&pipeline, topology.clone()),
            topology,
            pipeline,
            tee,
            sensor_id,
            branches: Mutex::new(HashMap::new()),
            next_id: AtomicU64::new(0),
            memory,
            device_format,
            cuda_ready,
        }
    }

    /// What the tee carries.
    pub fn memory(&self) -> Memory {
        self.memory
    }

    /// The topology lock, shared: held while a bin of the pipeline is added, removed or changes
    /// state (branches attaching, the reaper finishing one, the source being rebuilt). These may
    /// run concurrently; what must not run beside them is a state change of the whole pipeline
    /// (that can deadlock on GStreamer's state locks), which takes the lock exclusively.
    /// Never held on a streaming thread.
    pub(crate) fn topology(&self) -> RwLockReadGuard<'_, ()> {
        read(&self.topology)
    }

    /// The topology lock, exclusive: for state changes of the whole pipeline.
    pub(crate) fn topology_exclusive(&self) -> RwLockWriteGuard<'_, ()> {
        write(&self.topology)
    }

    /// Waits until every detached branch has been set to NULL and removed from the pipeline;
    /// false if some were still pending after `timeout`.
    pub fn settle(&self, timeout: Duration) -> bool {
        self.reaper.settle(timeout)
    }

    /// Detached branch bins not torn down yet.
    pub fn pending(&self) -> usize {
        self.reaper.pending()
    }

    /// The branches attached now.
    pub fn branches(&self) -> Vec<Branch> {
        let mut v: Vec<Branch> = lock(&self.branches).values().cloned().collect();
        v.sort_by(|a, b| a.name().cmp(b.name()));
        v
    }

    /// The attached branch that contains this object, if any.
    pub fn branch_of(&self, obj: &gst::Object) -> Option<Branch> {
        lock(&self.branches)
            .values()
            .find(|b| {
                obj.has_as_ancestor(&b.inner.bin) || obj == b.inner.bin.upcast_ref::<gst::Object>()
            })
            .cloned()
    }

    /// Bytes of one frame as the tee carries it, once its caps are negotiated.
    fn tee_frame_bytes(&self) -> Option<(u64, String)> {
        let caps = self.tee.static_pad("sink")?.current_caps()?;
        let info = gst_video::VideoInfo::from_caps(&caps).ok()?;
        let what = format!("{}x{} {}", info.width(), info.height(), info.format());
        Some((info.size() as u64, what))
    }

    /// Attaches a branch while the pipeline runs (or before it starts).
    pub fn attach(&self, spec: BranchSpec) -> Result<Branch> {
        spec.validate()?;
        self.check_budget(&spec)?;
        let id = self.next_id.fetch_add(1, Ordering::AcqRel);
        let bin = gst::Bin::with_name(&format!("{BRANCH_PREFIX}{}_{id}", spec.name));
        let size = spec.width.zip(spec.height);
        self.check_memory(&spec, size)?;
        let counters = Arc::new(BranchCounters::default());
        let leg = build_leg(
            &bin,
            &LegSpec {
                format: spec.format,
                jpeg_quality: spec.jpeg_quality,
                size,
                resize: spec.resize,
                queue_depth: spec.queue_depth,
                appsink_drops: false,
                memory: LegMemory {
                    bus: self.memory,
                    out: spec.memory,
                },
                max_fps: spec.max_fps,
                counters: Some(Arc::downgrade(&counters)),
                arrivals: None,
                sink_name: None,
                convert_on_pull: spec.convert == crate::Convert::OnPull,
            },
        )?;
        let branch = Branch {
            inner: Arc::new(BranchInner {
                spec,
                bin,
                queue: leg.queue,
                appsink: leg.appsink,
                pads: Mutex::new(BranchPads {
                    teepad: None,
                    probes: leg.probes,
                }),
                counters,
                attached: AtomicBool::new(false),
                error: Mutex::new(None),
                sensor_id: self.sensor_id.clone(),
                pace: Mutex::default(),
                convert: leg.convert,
            }),
        };
        {
            let mut map = lock(&self.branches);
            if map.contains_key(branch.name()) {
                return Err(Error::BranchExists(branch.name().to_string()));
            }
            map.insert(branch.name().to_string(), branch.clone());
        }
        if let Err(e) = self.link(&branch) {
            lock(&self.branches).remove(branch.name());
            self.teardown(&branch);
            return Err(e);
        }
        branch.inner.attached.store(true, Ordering::Release);
        gst::debug!(
            crate::CAT,
            obj = &self.tee,
            "attached branch {}",
            branch.name()
        );
        Ok(branch)
    }

    /// A branch's queue of `queue_depth` frames the tee carries must fit the branch budget.
    fn check_budget(&self, spec: &BranchSpec) -> Result<()> {
        if let Some((frame, what)) = self.tee_frame_bytes() {
            let need = frame.saturating_mul(u64::from(spec.queue_depth));
            if need > BRANCH_QUEUE_BYTES {
                return Err(Error::Spec(format!(
                    "branch '{}': queue_depth {} of {what} frames ({:.1} MiB each) would hold \
                     {:.1} MiB, over the branch budget of {} MiB; use queue_depth <= {}",
                    spec.name,
                    spec.queue_depth,
                    frame as f64 / MIB,
                    need as f64 / MIB,
                    BRANCH_QUEUE_BYTES >> 20,
                    (BRANCH_QUEUE_BYTES / frame.max(1)).max(1)
                )));
            }
        }
        Ok(())
    }

    /// A CUDA branch needs a CUDA device, and on a CUDA bus takes the device frame as it is.
    fn check_memory(&self, spec: &BranchSpec, size: Option<(u32, u32)>) -> Result<()> {
        if spec.memory == Memory::Cuda
            && self.memory == Memory::Cuda
            && (spec.format != self.device_format || size.is_some())
        {
            return Err(Error::Spec(format!(
                "branch '{}': a CUDA branch on a CUDA bus shares the device frame as the bus carries it ({}, the source size); ask for format {} with no size and resize on the GPU (nvmm)",
                spec.name, self.device_format, self.device_format
            )));
        }
        if spec.memory == Memory::Cuda && !self.cuda_ready {
            return Err(Error::Cuda(format!(
                "branch '{}' asks for CUDA memory, but the bus was opened without a CUDA device",
                spec.name
            )));
        }
        Ok(())
    }

    fn link(&self, branch: &Branch) -> Result<()> {
        let _topology = self.topology();
        let bin = &branch.inner.bin;
        self.pipeline.add(bin)?;
        let sink = static_pad(bin, "sink", "branch bin")?;
        let teepad = self
            .tee
            .request_pad_simple("src_%u")
            .ok_or_else(|| Error::Gst("the tee refused a new src pad".into()))?;
        lock(&branch.inner.pads).teepad = Some(teepad.clone());
        // Hold data back on the new pad until the branch is linked and playing. The link sends
        // no reconfigure event upstream: the branch converts whatever the tee carries, so the
        // source must not renegotiate (and stall the policy leg) because a consumer arrived.
        // The block lasts only this call: it is removed below, success or not.
        let block = teepad.add_probe(gst::PadProbeType::BLOCK_DOWNSTREAM, |_, _| {
            gst::PadProbeReturn::Ok
        });
        let linked = teepad
            .link_full(&sink, gst::PadLinkCheck::NO_RECONFIGURE)
            .map_err(|e| Error::Gst(format!("cannot link branch: {e:?}")))
            .and_then(|_| bin.sync_state_with_parent().map_err(Error::from));
        if let Some(id) = block {
            teepad.remove_probe(id);
        }
        linked
    }

    /// Detaches a branch; a second detach of the same handle is [`Error::BranchNotAttached`].
    pub fn detach(&self, branch: &Branch) -> Result<()> {
        {
            let mut map = lock(&self.branches);
            match map.get(branch.name()) {
                Some(b) if b.same(branch) => {
                    map.remove(branch.name());
                }
                _ => return Err(Error::BranchNotAttached(branch.name().to_string())),
            }
        }
        branch.inner.attached.store(false, Ordering::Release);
        self.teardown(branch);
        gst::debug!(
            crate::CAT,
            obj = &self.tee,
            "detached branch {}",
            branch.name()
        );
        Ok(())
    }

    /// Detaches every branch; returns how many there were.
    pub fn detach_all(&self) -> usize {
        let all: Vec<Branch> = lock(&self.branches).drain().map(|(_, b)| b).collect();
        for b in &all {
            b.inner.attached.store(false, Ordering::Release);
            self.teardown(b);
        }
        all.len()
    }

    fn teardown(&self, branch: &Branch) {
        if let Some(c) = &branch.inner.convert {
            c.release();
        }
        let bin = &branch.inner.bin;
        let pads = std::mem::take(&mut *lock(&branch.inner.pads));
        if let Some(teepad) = pads.teepad {
            let sink = bin.static_pad("sink");
            let (tx, rx) = mpsc::sync_channel::<()>(1);
            let weak_sink = sink.as_ref().map(|p| p.downgrade());
            // IDLE: runs now if no buffer is in flight on the pad, else right after it. The probe
            // removes itself (Remove); only when it never ran is it removed here.
            let id = teepad.add_probe(gst::PadProbeType::IDLE, move |pad, _| {
                if let Some(sink) = weak_sink.as_ref().and_then(|w| w.upgrade()) {
                    let _ = pad.unlink(&sink);
                }
                let _ = tx.try_send(());
                gst::PadProbeReturn::Remove
            });
            if rx.recv_timeout(Duration::from_secs(2)).is_err() {
                gst::warning!(
                    crate::CAT,
                    obj = &teepad,
                    "tee pad never idle; unlinking anyway"
                );
                if let Some(id) = id {
                    teepad.remove_probe(id);
                }
                if let Some(sink) = &sink {
                    let _ = teepad.unlink(sink);
                }
            }
            self.tee.release_request_pad(&teepad);
        }
        let reaped = Reaped {
            bin: bin.clone(),
            probes: pads.probes,
        };
        self.reaper.reap(reaped, &self.pipeline);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// A CUDA bus's tee manager, as far as attach's checks go (no CUDA element is made before
    /// them, so this runs without a GPU).
    fn cuda_tees(device_format: PixelFormat) -> TeeManager {
        crate::init().unwrap();
        let pipeline = gst::Pipeline::new();
        let tee = crate::element::make("tee", None).unwrap();
        pipeline.add(&tee).unwrap();
        TeeManager::new(
            pipeline,
            tee,
            Arc::from("cam0"),
            Memory::Cuda,
            device_format,
            true,
        )
    }

    #[test]
    fn a_cuda_branch_on_a_cuda_bus_must_ask_for_the_device_format_at_source_size() {
        let tees = cuda_tees(PixelFormat::Nv12);
        let mut spec = BranchSpec::new("gpu", PixelFormat::Rgba);
        spec.memory = Memory::Cuda;
        let Err(Error::Spec(m)) = tees.attach(spec.clone()) else {
            panic!("an RGBA CUDA branch on an NV12 bus was accepted");
        };
        assert!(
            m.contains("(NV12, the source size)") && m.contains("format NV12"),
            "{m}"
        );
        spec.format = PixelFormat::Nv12;
        (spec.width, spec.height) = (Some(640), Some(640));
        let Err(Error::Spec(m)) = tees.attach(spec) else {
            panic!("a resized CUDA branch on a CUDA bus was accepted");
        };
        assert!(m.contains("no size") && m.contains("nvmm"), "{m}");
        assert!(tees.branches().is_empty());
    }
}
