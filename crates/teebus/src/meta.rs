//! Per-buffer identity: the sequence number and capture time every source buffer carries.
//!
//! Both ride on `GstReferenceTimestampMeta`, which GStreamer copies through every transform
//! (scaling and conversion included), so a frame pulled from any branch still says which source
//! buffer it came from. The sequence meta's reference caps also carry the source frame size, so a
//! consumer of a scaled branch can map its results back to source pixels.
//!
//! | reference caps | timestamp | fields |
//! | --- | --- | --- |
//! | `timestamp/x-openral-seq` | sequence number (as ns) | `width`, `height` of the source frame |
//! | `timestamp/x-unix` | capture time, ns since the Unix epoch | |

/// Caps name of the sequence-number reference.
pub const SEQ_REFERENCE: &str = "timestamp/x-openral-seq";
/// Caps name of the capture-time reference (GStreamer's convention for Unix time).
pub const UNIX_REFERENCE: &str = "timestamp/x-unix";

/// Identity of one source buffer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FrameIdentity {
    /// Per-source sequence number, starting at 0, without gaps at the source.
    pub seq: u64,
    /// Capture time, ns since the Unix epoch.
    pub capture_ns: u64,
    /// Width of the frame as it left the source.
    pub source_width: u32,
    /// Height of the frame as it left the source.
    pub source_height: u32,
}

/// Builds the reference caps for the sequence meta of a source of the given size.
pub fn seq_reference(width: u32, height: u32) -> gst::Caps {
    gst::Caps::builder(SEQ_REFERENCE)
        .field("width", width as i32)
        .field("height", height as i32)
        .build()
}

thread_local! {
    static UNIX_CAPS: gst::Caps = gst::Caps::new_empty_simple(UNIX_REFERENCE);
}

/// Whether the buffer already carries a capture time (an appsrc push may set one).
pub fn has_capture_time(buffer: &gst::BufferRef) -> bool {
    buffer.iter_meta::<gst::ReferenceTimestampMeta>().any(|m| {
        m.reference()
            .structure(0)
            .is_some_and(|s| s.name() == UNIX_REFERENCE)
    })
}

/// Adds the capture-time meta.
pub fn add_capture_time(buffer: &mut gst::BufferRef, capture_ns: u64) {
    UNIX_CAPS.with(|caps| {
        gst::ReferenceTimestampMeta::add(
            buffer,
            caps,
            gst::ClockTime::from_nseconds(capture_ns),
            gst::ClockTime::NONE,
        );
    });
}

/// Adds the sequence meta with a cached reference (see [`seq_reference`]).
pub fn add_seq(buffer: &mut gst::BufferRef, reference: &gst::Caps, seq: u64) {
    gst::ReferenceTimestampMeta::add(
        buffer,
        reference,
        gst::ClockTime::from_nseconds(seq),
        gst::ClockTime::NONE,
    );
}

/// Reads the identity a buffer carries; `None` if it never passed the bus's stamping point.
pub fn read_identity(buffer: &gst::BufferRef) -> Option<FrameIdentity> {
    let mut id = FrameIdentity::default();
    let mut found = false;
    for m in buffer.iter_meta::<gst::ReferenceTimestampMeta>() {
        let Some(s) = m.reference().structure(0) else {
            continue;
        };
        if s.name() == SEQ_REFERENCE {
            id.seq = m.timestamp().nseconds();
            id.source_width = s.get::<i32>("width").unwrap_or(0).max(0) as u32;
            id.source_height = s.get::<i32>("height").unwrap_or(0).max(0) as u32;
            found = true;
        } else if s.name() == UNIX_REFERENCE {
            id.capture_ns = m.timestamp().nseconds();
        }
    }
    found.then_some(id)
}

/// Wall-clock now, ns since the Unix epoch.
pub fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_round_trips_through_a_copy() {
        crate::init().expect("gst init");
        let mut buf = gst::Buffer::with_size(16).expect("alloc");
        {
            let b = buf.get_mut().expect("writable");
            add_seq(b, &seq_reference(640, 480), 41);
            add_capture_time(b, 1_700_000_000_000_000_000);
        }
        assert!(has_capture_time(&buf));
        let copy = buf.copy();
        let id = read_identity(&copy).expect("identity");
        assert_eq!(
            id,
            FrameIdentity {
                seq: 41,
                capture_ns: 1_700_000_000_000_000_000,
                source_width: 640,
                source_height: 480
            }
        );
        let bare = gst::Buffer::with_size(4).expect("alloc");
        assert!(read_identity(&bare).is_none());
    }
}
