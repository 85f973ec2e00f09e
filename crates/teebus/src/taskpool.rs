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
//! Each push here is a thread of its own, ended with its task.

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
        type Handle = BranchThread;

        fn push(&self, func: TaskPoolFunction) -> Result<Option<BranchThread>, glib::Error> {
            openral_base::priority::spawn_background("openral-branch", move || func.call())
                .map(|t| Some(BranchThread(t)))
                .map_err(|e| {
                    glib::Error::new(
                        gst::CoreError::Failed,
                        &format!("cannot start a branch thread: {e}"),
                    )
                })
        }
    }

    /// A branch task's thread, joined when GStreamer joins the task.
    pub struct BranchThread(pub std::thread::JoinHandle<()>);

    impl gst::TaskHandle for BranchThread {
        fn join(self) {
            let _ = self.0.join();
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
