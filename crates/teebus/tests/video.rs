//! The in-process MP4 writer: frames keep their capture timing, bad input is refused.

use std::path::Path;
use teebus::{Error, PixelFormat, VideoWriter};

/// The PTS (ns, sorted) of every video sample of an MP4, read back with qtdemux, and the
/// stream's H.264 profile.
fn samples(path: &Path) -> (Vec<u64>, String) {
    use gst::prelude::*;
    teebus::init().expect("init");
    let p = gst::parse::launch(&format!(
        "filesrc location={} ! qtdemux ! appsink name=out sync=false",
        path.display()
    ))
    .expect("launch")
    .downcast::<gst::Pipeline>()
    .expect("pipeline");
    let sink = p
        .by_name("out")
        .expect("appsink")
        .downcast::<gst_app::AppSink>()
        .expect("appsink");
    p.set_state(gst::State::Playing).expect("play");
    let mut pts = Vec::new();
    let mut profile = String::new();
    while let Some(sample) = sink.try_pull_sample(gst::ClockTime::from_seconds(5)) {
        let b = sample.buffer().expect("buffer");
        pts.push(b.pts().expect("pts").nseconds());
        if let Some(s) = sample.caps().and_then(|c| c.structure(0)) {
            profile = s.get::<String>("profile").unwrap_or_default();
        }
    }
    p.set_state(gst::State::Null).expect("null");
    pts.sort_unstable();
    (pts, profile)
}

fn frame(w: usize, h: usize, v: u8) -> Vec<u8> {
    (0..w * h * 3).map(|i| (i % 251) as u8 ^ v).collect()
}

#[test]
fn frames_play_back_at_their_capture_times() {
    let path = std::env::temp_dir().join(format!("teebus-video-{}.mp4", std::process::id()));
    let mut w = VideoWriter::create(&path, 64, 48, PixelFormat::Rgb, 200).expect("writer");
    // Uneven intervals, as a camera or a detector delivers; one frame out of order.
    let t0 = 1_700_000_000_000_000_000u64;
    let offsets_ms = [0u64, 100, 150, 400, 433, 466, 1000, 1200, 1900, 2000];
    for (i, ms) in offsets_ms.iter().enumerate() {
        let data = frame(64, 48, i as u8);
        assert!(w
            .write(&data, (48, 64, 3), 64 * 3, t0 + ms * 1_000_000)
            .expect("write"));
    }
    assert!(w.dropped() <= w.frames());
    assert!(!w
        .write(&frame(64, 48, 0), (48, 64, 3), 64 * 3, t0 + 1_500_000_000)
        .expect("write"));
    // Rows with padding (a frame with a stride wider than its pixels).
    let mut padded = vec![0u8; 48 * 200];
    for (y, row) in frame(64, 48, 7).chunks(64 * 3).enumerate() {
        padded[y * 200..y * 200 + 64 * 3].copy_from_slice(row);
    }
    assert!(w
        .write(&padded, (48, 64, 3), 200, t0 + 2_100_000_000)
        .expect("write"));
    assert_eq!(w.frames(), 11);
    // Wrong shape, rows too short: refused with the numbers, the file goes on.
    let e = w
        .write(&frame(32, 48, 0), (48, 32, 3), 96, t0 + 3_000_000_000)
        .expect_err("wrong size");
    assert!(
        matches!(e, Error::Frame(ref m) if m.contains("64x3") || m.contains("48x64x3")),
        "{e}"
    );
    let e = w
        .write(&frame(64, 8, 0), (48, 64, 3), 64 * 3, t0 + 3_000_000_000)
        .expect_err("short data");
    assert!(e.to_string().contains("too small"), "{e}");
    w.finish().expect("finish");
    w.finish().expect("idempotent");
    // Eleven frames queue within the writer's second of room: none dropped.
    assert_eq!(w.dropped(), 0);
    let (got, profile) = samples(&path);
    // 4:2:0 (what browsers play), not the 4:4:4 x264 picks for RGB input.
    assert!(!profile.contains("4:4:4"), "{profile}");
    let mut want: Vec<u64> = offsets_ms.iter().map(|ms| ms * 1_000_000).collect();
    want.push(2_100_000_000);
    assert_eq!(got.len(), want.len(), "{got:?}");
    // The file's timeline starts at its first frame.
    for (g, w) in got.iter().zip(&want) {
        assert!(
            (g - got[0]).abs_diff(*w) <= 1_000_000,
            "{got:?} vs {want:?}"
        );
    }
    let _ = std::fs::remove_file(&path);
}

#[test]
fn bad_writer_settings_are_refused() {
    let dir = std::env::temp_dir();
    let p = dir.join(format!("teebus-video-bad-{}.mp4", std::process::id()));
    let spec = |r: teebus::Result<VideoWriter>| match r {
        Err(Error::Spec(m)) => m,
        Err(e) => panic!("a spec error expected, got {e}"),
        Ok(_) => panic!("must be refused"),
    };
    assert!(spec(VideoWriter::create(&p, 63, 48, PixelFormat::Rgb, 1000)).contains("even"));
    assert!(spec(VideoWriter::create(&p, 64, 48, PixelFormat::Nv12, 1000)).contains("packed"));
    assert!(spec(VideoWriter::create(&p, 64, 48, PixelFormat::Rgb, 5)).contains("fragment"));
    let missing = dir.join("no-such-folder-openral").join("x.mp4");
    match VideoWriter::create(&missing, 64, 48, PixelFormat::Rgb, 1000) {
        Err(e) => assert!(e.to_string().contains("x.mp4"), "{e}"),
        Ok(mut w) => {
            // filesink opens the file on the first buffer on some versions: the write says so.
            let r = w.write(&frame(64, 48, 0), (48, 64, 3), 192, 1);
            let f = w.finish();
            assert!(
                r.is_err() || f.is_err(),
                "writing into a missing folder must fail"
            );
        }
    }
}
