//! What the teebus test files share.

use gst::glib;
use std::sync::{Arc, Mutex};

/// Collects what GStreamer logs at CRITICAL level (its `g_return_if_fail` assertions, a
/// `GStreamer-CRITICAL` on stderr) while it lives, from any thread of the test
/// process: a test that holds one fails on a complaint that would otherwise only reach stderr.
pub struct GstComplaints {
    seen: Arc<Mutex<Vec<String>>>,
    handler: Option<glib::LogHandlerId>,
}

impl GstComplaints {
    pub fn collect() -> Self {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let log = seen.clone();
        let handler = glib::log_set_handler(
            Some("GStreamer"),
            glib::LogLevels::LEVEL_CRITICAL,
            false,
            false,
            move |_, _, message| {
                if let Ok(mut seen) = log.lock() {
                    seen.push(message.to_string());
                }
            },
        );
        GstComplaints {
            seen,
            handler: Some(handler),
        }
    }

    /// Stops collecting and fails the test where GStreamer complained meanwhile.
    pub fn assert_none(self) {
        let seen = std::mem::take(&mut *self.seen.lock().expect("the complaints"));
        drop(self); // the handler goes
        assert!(seen.is_empty(), "GStreamer complained: {seen:?}");
    }
}

impl Drop for GstComplaints {
    fn drop(&mut self) {
        if let Some(h) = self.handler.take() {
            glib::log_remove_handler(Some("GStreamer"), h);
        }
    }
}
