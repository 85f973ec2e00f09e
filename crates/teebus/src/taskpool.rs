//! Branch threads run as background threads (see [`openral_base::priority`]): when a branch's
//! queue creates its streaming task, GStreamer posts a `stream-status` message (type `create`,
//! its object the task) on the pipeline's bus, synchronously; the bus's sync handler sees it
//! and gives the task our [`BranchTaskPool`], whose threads lower their own priority before they
//! stream. The source's, the tee's and the permanent legs' tasks keep GStreamer's default pool.
//!
//! ```text
//!  source task ─► tee ─► policy leg task        default pool (normal priority)
//!                    ├─► observability leg task
//!                    └─► branch queue task ...   BranchTaskPool (background_nice steps nicer)
//! ```
//!
//! A pool of our own, not a niceness set on `enter`: GStreamer's default pool hands its threads
//! from one task to the next (GLib keeps idle threads for reuse), so a branch thread made nicer
//! could later run a policy leg, and lowering a priority cannot be undone without privilege.
//! Its threads are kept and reused from one branch task to the next (see [`workers`]), never
//! across a change of the priorities. A CUDA branch on a CUDA bus has no queue, so no task.

use crate::tee::BRANCH_PREFIX;
use gst::glib;
use gst::prelude::*;
use gst::subclass::prelude::*;

mod imp {
    use super::*;
    use gst::subclass::TaskPoolFunction;

    #[derive(Default)]
    pub struct BranchTaskPool;

    #[glib::object_subclass]
    impl ObjectSubclass for BranchTaskPool {
        const NAME: &'static str = "OpenralBranchTaskPool";
        type Type = super::BranchTaskPool;
        type ParentType = gst::TaskPool;
    }

    impl ObjectImpl for BranchTaskPool {}
    impl GstObjectImpl for BranchTaskPool {}

    impl TaskPoolImpl for BranchTaskPool {
        type Handle = super::workers::Running;

        fn push(&self, func: TaskPoolFunction) -> Result<Option<Self::Handle>, glib::Error> {
            super::workers::BRANCH
                .run(move || func.call())
                .map(Some)
                .map_err(|e| {
                    glib::Error::new(
                        gst::CoreError::Failed,
                        &format!("cannot start a branch thread: {e}"),
                    )
                })
        }
    }
}

/// The background threads branch tasks run on, reused from one task to the next (a thread
/// made for each task cost up to 3 ms of an attach's p99 on a 2-core machine,
/// `bench.attach_detach`): a task goes to an idle worker, else to a new one; a worker idle for
/// [`IDLE_EXIT`] ends. Workers never run anything but branch tasks, so their lowered priority
/// stays with branch work.
pub(crate) mod workers {
    use std::sync::mpsc::{channel, RecvTimeoutError, Sender};
    use std::sync::{Arc, Condvar, Mutex};
    use std::time::Duration;

    /// How long an idle worker waits for its next task before it ends.
    pub const IDLE_EXIT: Duration = Duration::from_secs(10);

    /// A task and its completion; `None` tells an idle worker to end.
    type Job = Option<(Box<dyn FnOnce() + Send>, Arc<Done>)>;

    /// A set of workers.
    pub struct Workers {
        /// Idle workers: (id, the priorities' generation it was made under, where to send it
        /// its next task). Tasks are handed over and workers leave under this lock, so no task
        /// is sent to a worker that is ending.
        idle: Mutex<Vec<(u64, u64, Sender<Job>)>>,
        next_id: std::sync::atomic::AtomicU64,
    }

    /// The branch tasks' workers.
    pub static BRANCH: Workers = Workers::new();

    #[derive(Default)]
    pub struct Done {
        finished: Mutex<bool>,
        cv: Condvar,
    }

    impl Done {
        fn finish(&self) {
            *openral_base::sync::lock(&self.finished) = true;
            self.cv.notify_all();
        }
    }

    /// A task that a worker runs; [`gst::TaskHandle::join`] waits for it to return.
    pub struct Running(Arc<Done>);

    impl gst::TaskHandle for Running {
        fn join(self) {
            let mut finished = openral_base::sync::lock(&self.0.finished);
            while !*finished {
                finished = self
                    .0
                    .cv
                    .wait(finished)
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
            }
        }
    }

    impl Workers {
        pub const fn new() -> Workers {
            Workers {
                idle: Mutex::new(Vec::new()),
                next_id: std::sync::atomic::AtomicU64::new(0),
            }
        }

        /// Runs `f` on an idle worker, or on a new background thread.
        pub fn run(&'static self, f: impl FnOnce() + Send + 'static) -> std::io::Result<Running> {
            let done = Arc::new(Done::default());
            let mut job: Job = Some((Box::new(f), done.clone()));
            {
                let mut idle = openral_base::sync::lock(&self.idle);
                let now = openral_base::priority::generation();
                while let Some((_, made, tx)) = idle.pop() {
                    if made != now {
                        // Idle since before the priorities changed: it ends, a new one runs it.
                        let _ = tx.send(None);
                        continue;
                    }
                    match tx.send(job) {
                        Ok(()) => return Ok(Running(done)),
                        Err(back) => job = back.0, // that worker is gone: the next one
                    }
                }
            }
            let id = self
                .next_id
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            // Read before the thread takes its priorities: a change in between makes this
            // worker look older than it is (retired early, harmless), never newer.
            let made = openral_base::priority::generation();
            openral_base::priority::spawn_background("openral-branch", move || {
                self.work(id, made, job);
            })?;
            Ok(Running(done))
        }

        /// Ends every idle worker now (a worker busy with a task is not touched); returns how
        /// many were told. Their threads exit right after.
        pub fn release_idle(&self) -> usize {
            let idle = std::mem::take(&mut *openral_base::sync::lock(&self.idle));
            idle.iter()
                .filter(|(_, _, tx)| tx.send(None).is_ok())
                .count()
        }

        fn work(&self, id: u64, made: u64, first: Job) {
            let (tx, rx) = channel::<Job>();
            let mut job = first;
            while let Some((f, done)) = job.take() {
                // A task that panics must still release whoever joins it.
                let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
                if openral_base::priority::generation() != made {
                    // Made under other priorities: the next branch gets a new worker.
                    done.finish();
                    return;
                }
                // Idle again before the joiner is let go, so a task pushed right after the
                // join finds this worker.
                openral_base::sync::lock(&self.idle).push((id, made, tx.clone()));
                done.finish();
                job = match rx.recv_timeout(IDLE_EXIT) {
                    Ok(next) => next,
                    Err(RecvTimeoutError::Timeout) => {
                        let mut idle = openral_base::sync::lock(&self.idle);
                        idle.retain(|(i, _, _)| *i != id);
                        rx.try_recv().ok().flatten() // handed one just before leaving: run it
                    }
                    Err(RecvTimeoutError::Disconnected) => None,
                };
            }
        }
    }

    #[cfg(test)]
    #[allow(clippy::unwrap_used)]
    mod tests {
        use super::*;
        use gst::TaskHandle;

        static TEST: Workers = Workers::new();

        #[test]
        fn a_worker_runs_task_after_task_and_join_waits_for_each() {
            let (tx, rx) = channel();
            for n in 0..3 {
                let tx = tx.clone();
                let running = TEST
                    .run(move || {
                        std::thread::sleep(Duration::from_millis(20));
                        tx.send((n, std::thread::current().id())).unwrap();
                    })
                    .unwrap();
                running.join();
                assert_eq!(
                    rx.try_recv().map(|(i, _)| i).ok(),
                    Some(n),
                    "joined before it ended"
                );
            }
            // Three tasks one after the other; the idle worker took the next each time.
            let threads: std::collections::HashSet<_> = (0..3)
                .map(|_| {
                    let (t, r) = channel();
                    TEST.run(move || t.send(std::thread::current().id()).unwrap())
                        .unwrap()
                        .join();
                    r.recv().unwrap()
                })
                .collect();
            assert_eq!(threads.len(), 1, "tasks one after another reuse one worker");
        }

        #[test]
        fn released_idle_workers_end() {
            static RELEASED: Workers = Workers::new();
            let (t, r) = channel();
            RELEASED
                .run(move || t.send(std::thread::current().id()).unwrap())
                .unwrap()
                .join();
            let first = r.recv().unwrap();
            assert_eq!(RELEASED.release_idle(), 1);
            assert_eq!(RELEASED.release_idle(), 0);
            let (t, r) = channel();
            RELEASED
                .run(move || t.send(std::thread::current().id()).unwrap())
                .unwrap()
                .join();
            assert_ne!(r.recv().unwrap(), first, "a released worker is not reused");
        }

        #[test]
        fn a_panicking_task_still_lets_its_joiner_go() {
            static PANICS: Workers = Workers::new();
            PANICS.run(|| panic!("a task that panics")).unwrap().join();
            let (t, r) = channel();
            PANICS.run(move || t.send(1).unwrap()).unwrap().join();
            assert_eq!(
                r.recv().ok(),
                Some(1),
                "the worker goes on after a panicking task"
            );
        }
    }
}

glib::wrapper! {
    /// The task pool of branch threads: one background thread per streaming task.
    pub struct BranchTaskPool(ObjectSubclass<imp::BranchTaskPool>)
        @extends gst::TaskPool, gst::Object;
}

impl Default for BranchTaskPool {
    fn default() -> Self {
        glib::Object::new()
    }
}

/// Whether `element` belongs to a tee branch (its own bin or one inside it).
fn in_branch(element: &gst::Element) -> bool {
    let mut obj: Option<gst::Object> = Some(element.clone().upcast());
    while let Some(o) = obj {
        if o.name().starts_with(BRANCH_PREFIX) {
            return true;
        }
        obj = o.parent();
    }
    false
}

/// On the bus's sync handler (the posting thread): a branch's streaming task being created
/// gets `pool`, while background priorities are on. Returns whether it did.
pub(crate) fn place_task(msg: &gst::Message, pool: &BranchTaskPool) -> bool {
    let gst::MessageView::StreamStatus(status) = msg.view() else {
        return false;
    };
    let (kind, owner) = status.get();
    if kind != gst::StreamStatusType::Create || !in_branch(&owner) {
        return false;
    }
    if openral_base::priority::background_nice() == 0 {
        return false;
    }
    let Some(task) = status
        .stream_status_object()
        .and_then(|v| v.get::<gst::Task>().ok())
    else {
        return false;
    };
    task.set_pool(pool);
    true
}
