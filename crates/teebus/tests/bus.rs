//! Real pipelines: attach/detach under load, isolation, leaks, sources and faults.

use std::sync::Arc;
use std::time::{Duration, Instant};
use teebus::{
    BranchSpec, BusState, CameraPipeline, Error, EventKind, PipelineOptions, PixelFormat,
    SourceSpec, BRANCH_PREFIX,
};

mod common;

fn pattern(width: u32, height: u32, fps: f64) -> SourceSpec {
    SourceSpec::TestPattern {
        width,
        height,
        fps,
        pattern: "ball".into(),
        format: PixelFormat::Rgba,
    }
}

fn started(spec: SourceSpec) -> CameraPipeline {
    let bus = CameraPipeline::new(spec, PipelineOptions::default()).expect("pipeline");
    bus.start().expect("start");
    bus
}

fn det(name: &str, w: u32, h: u32) -> BranchSpec {
    let mut s = BranchSpec::new(name, PixelFormat::Rgb);
    s.width = Some(w);
    s.height = Some(h);
    s
}

/// Waits for the policy leg to receive `n` more frames after now.
#[track_caller]
fn wait_policy_frames(bus: &CameraPipeline, n: u64) {
    let start = bus.policy().stats().received;
    let deadline = Instant::now() + Duration::from_secs(20);
    while bus.policy().stats().received < start + n {
        assert!(
            Instant::now() < deadline,
            "policy leg stalled: {:?}",
            bus.policy().stats()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn branch_bins(bus: &CameraPipeline) -> usize {
    use gst::prelude::*;
    bus.gst_pipeline()
        .children()
        .iter()
        .filter(|e| e.name().starts_with(BRANCH_PREFIX))
        .count()
}

fn tee_src_pads(bus: &CameraPipeline) -> usize {
    use gst::prelude::*;
    bus.tee().src_pads().len()
}

#[test]
fn branch_delivers_scaled_frames_with_identity() {
    let bus = started(pattern(640, 480, 60.0));
    let b = bus.attach(det("det", 320, 320)).expect("attach");
    let f = b
        .pull(Duration::from_secs(5))
        .expect("pull")
        .expect("a frame");
    assert_eq!((f.width, f.height, f.format), (320, 320, PixelFormat::Rgb));
    assert_eq!((f.source_width, f.source_height), (640, 480));
    assert!(f.data().len() >= 320 * 3);
    assert!(f.capture_ns > 1_600_000_000_000_000_000);
    let p = bus
        .policy()
        .latest(Duration::from_secs(2))
        .expect("latest")
        .expect("policy frame");
    assert_eq!((p.width, p.height, p.format), (640, 480, PixelFormat::Rgb));
    bus.detach(&b).expect("detach");
    assert!(matches!(bus.detach(&b), Err(Error::BranchNotAttached(_))));
    assert!(matches!(
        b.pull(Duration::from_millis(1)),
        Err(Error::BranchNotAttached(_))
    ));
    assert_eq!(bus.policy().stats().gaps, 0);
}

#[test]
fn thousand_cycles_zero_gaps_and_no_leaks() {
    let bus = started(pattern(320, 240, 60.0));
    wait_policy_frames(&bus, 5);
    bus.policy().reset_stats();
    let base_pads = tee_src_pads(&bus);
    for i in 0..1000 {
        let b = bus
            .attach(det(&format!("c{}", i % 3), 64, 64))
            .expect("attach");
        if i % 100 == 0 {
            assert!(
                b.pull(Duration::from_secs(5)).expect("pull").is_some(),
                "cycle {i}: no frame"
            );
        }
        bus.detach(&b).expect("detach");
    }
    wait_policy_frames(&bus, 5);
    let s = bus.policy().stats();
    assert_eq!(s.gaps, 0, "{s:?}");
    assert!(s.received > 10);
    assert!(bus.settle(Duration::from_secs(5)));
    assert_eq!(branch_bins(&bus), 0);
    assert_eq!(tee_src_pads(&bus), base_pads);
}

#[test]
fn concurrent_attach_detach_from_four_threads() {
    let bus = Arc::new(started(pattern(320, 240, 60.0)));
    wait_policy_frames(&bus, 3);
    bus.policy().reset_stats();
    let threads: Vec<_> = (0..4)
        .map(|t| {
            let bus = bus.clone();
            std::thread::spawn(move || {
                for i in 0..100 {
                    let b = bus
                        .attach(det(&format!("t{t}_{}", i % 2), 32, 32))
                        .expect("attach");
                    bus.detach(&b).expect("detach");
                }
            })
        })
        .collect();
    for t in threads {
        t.join().expect("thread");
    }
    wait_policy_frames(&bus, 3);
    assert_eq!(bus.policy().stats().gaps, 0);
    assert!(bus.settle(Duration::from_secs(5)));
    assert_eq!(branch_bins(&bus), 0);
    assert!(bus.branches().is_empty());
}

#[test]
fn a_branch_nobody_reads_and_a_slow_one_cost_the_policy_nothing() {
    let bus = started(pattern(320, 240, 60.0));
    wait_policy_frames(&bus, 3);
    let idle = bus.attach(det("idle", 64, 64)).expect("attach");
    let slow = bus.attach(det("slow", 64, 64)).expect("attach");
    bus.policy().reset_stats();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(2) {
        let _ = slow.pull(Duration::from_millis(1)).expect("pull");
        std::thread::sleep(Duration::from_millis(160));
    }
    let s = bus.policy().stats();
    assert_eq!(s.gaps, 0, "{s:?}");
    assert!(s.received >= 60, "{s:?}");
    let is = idle.stats();
    assert!(
        is.received >= 60 && is.dropped > 0 && is.delivered == 0,
        "{is:?}"
    );
    let ss = slow.stats();
    assert!(ss.delivered >= 5 && ss.dropped > 0, "{ss:?}");
    bus.stop().expect("stop");
    assert!(!idle.is_attached() && !slow.is_attached());
    assert!(matches!(
        bus.detach(&idle),
        Err(Error::BranchNotAttached(_))
    ));
    assert_eq!(bus.state(), BusState::Stopped);
}

/// A rate-limited branch drops frames without a word from GStreamer (see the CUDA tests'
/// queueless branch for the case that once logged a CRITICAL on every skipped frame).
#[test]
fn max_fps_limits_delivery() {
    let complaints = common::GstComplaints::collect();
    let bus = started(pattern(160, 120, 60.0));
    let mut spec = det("limited", 32, 32);
    spec.max_fps = Some(5.0);
    let b = bus.attach(spec).expect("attach");
    let t0 = Instant::now();
    let mut n = 0;
    while t0.elapsed() < Duration::from_secs(2) {
        if b.pull(Duration::from_millis(50)).expect("pull").is_some() {
            n += 1;
        }
    }
    assert!((8..=13).contains(&n), "got {n} frames in 2 s at max 5 fps");
    assert!(b.stats().rate_limited > 50);
    bus.stop().expect("stop");
    complaints.assert_none();
}

/// Eight pulls of `b`, one every 250 ms: how many frames each was behind the policy leg's
/// newest (the first two left out: the branch fills), and the last frame's size.
fn pull_every_quarter_second(bus: &CameraPipeline, b: &teebus::Branch) -> (Vec<u64>, (u32, u32)) {
    let mut behind = Vec::new();
    let mut size = (0, 0);
    for i in 0..8 {
        std::thread::sleep(Duration::from_millis(250));
        let f = b
            .pull(Duration::from_secs(1))
            .expect("pull")
            .expect("a frame");
        size = (f.width, f.height);
        let newest = bus.policy().stats().last_seq.expect("policy frames");
        if i > 1 {
            behind.push(newest.saturating_sub(f.seq));
        }
    }
    (behind, size)
}

/// A consumer slower than its branch's `max_fps` (a detector that cannot keep its rate) gets
/// the newest frame the limit admitted, not one that waited in the branch behind another: at
/// 60 fps with a 10 fps limit, at most one admitted period (6 frames) plus the pull's own
/// moment behind the policy leg. Before, the converter held one frame more, blocked, and a
/// consumer pulling every 250 ms got frames ≈ 30 behind (two of its pulls old).
#[test]
fn a_slow_consumer_of_a_rate_limited_branch_gets_the_newest_admitted_frame() {
    let bus = started(pattern(160, 120, 60.0));
    let mut spec = det("fresh", 32, 32);
    spec.max_fps = Some(10.0);
    spec.queue_depth = 1;
    let b = bus.attach(spec).expect("attach");
    let (behind, _) = pull_every_quarter_second(&bus, &b);
    let s = b.stats();
    assert!(
        behind.iter().all(|&n| n <= 12),
        "frames behind the newest: {behind:?}"
    );
    assert!(s.dropped > 0 && s.rate_limited > 0, "{s:?}");
    let held = s.received - s.delivered - s.dropped - s.rate_limited;
    assert!(held <= 2, "every frame accounted for: {s:?}");
}

/// A branch without a rate limit converts on demand: a consumer four times slower than a
/// 60 fps camera gets the newest frame, converted when it pulls (a queued branch's frame had
/// left its queue at the pull before: 15 frames behind here), and every other frame is
/// counted dropped. With `Convert::OnArrival` it converts behind its queue, as before.
#[test]
fn a_slow_consumer_of_a_branch_gets_the_newest_frame_converted_on_its_pull() {
    let bus = started(pattern(160, 120, 60.0));
    let mut spec = det("newest", 32, 32);
    spec.queue_depth = 1;
    let b = bus.attach(spec).expect("attach");
    let (behind, size) = pull_every_quarter_second(&bus, &b);
    assert_eq!(size, (32, 32), "converted to the branch's size");
    assert!(
        behind.iter().all(|&n| n <= 3),
        "frames behind the newest: {behind:?}"
    );
    let s = b.stats();
    assert!(s.dropped > 0, "{s:?}");
    let held = s.received - s.delivered - s.dropped;
    assert!(held <= 2, "every frame accounted for: {s:?}");
    bus.detach(&b).expect("detach");
    // Converted on arrival instead, behind its queue: the frame a pull gets left the queue at
    // the pull before.
    let mut spec = det("arrival", 32, 32);
    spec.queue_depth = 1;
    spec.convert = teebus::Convert::OnArrival;
    let b = bus.attach(spec).expect("attach");
    let (behind, _) = pull_every_quarter_second(&bus, &b);
    assert!(
        behind.iter().all(|&n| n > 3),
        "frames behind the newest: {behind:?}"
    );
}

#[test]
fn duplicate_name_is_an_error_and_bad_specs_are_rejected() {
    let bus = started(pattern(160, 120, 30.0));
    let b = bus.attach(det("x", 32, 32)).expect("attach");
    assert!(matches!(
        bus.attach(det("x", 32, 32)),
        Err(Error::BranchExists(_))
    ));
    assert!(matches!(bus.attach(det("y", 0, 32)), Err(Error::Spec(_))));
    bus.detach(&b).expect("detach");
    assert!(bus.attach(det("x", 32, 32)).is_ok());
}

#[test]
fn a_device_policy_leg_needs_a_cuda_bus_and_a_host_leg_refuses_device_reads() {
    let opts = PipelineOptions {
        policy_memory: teebus::Memory::Cuda,
        ..PipelineOptions::default()
    };
    match CameraPipeline::new(pattern(160, 120, 30.0), opts) {
        Err(Error::Spec(m)) => {
            assert!(m.contains("policy_memory") && m.contains("CUDA bus"), "{m}")
        }
        Err(e) => panic!("expected a spec error, got {e:?}"),
        Ok(_) => panic!("a device policy leg was built on a system-memory bus"),
    }
    let bus = started(pattern(160, 120, 30.0));
    assert_eq!(bus.policy().memory(), teebus::Memory::System);
    {
        use gst::prelude::*;
        let p = bus.gst_pipeline();
        for sink in [teebus::POLICY_SINK, teebus::OBSERVE_SINK] {
            assert!(p.by_name(sink).is_some(), "no element named {sink}");
        }
    }
    match bus.policy().latest_cuda(Duration::from_millis(10)) {
        Err(Error::Spec(m)) => assert!(
            m.contains("the policy leg delivers system memory")
                && m.ends_with("read it with latest"),
            "{m}"
        ),
        other => panic!("a device read of a host leg: {other:?}"),
    }
    assert!(bus
        .policy()
        .latest(Duration::from_secs(5))
        .expect("latest")
        .is_some());
}

#[test]
fn images_source_eos_then_detach() {
    let dir = std::env::temp_dir().join(format!("teebus-imgs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    // Make two PNGs with GStreamer itself.
    for (i, pat) in ["smpte", "ball"].iter().enumerate() {
        encode_one(
            &format!("videotestsrc num-buffers=1 pattern={pat} ! video/x-raw,width=96,height=64 ! pngenc"),
            &dir.join(format!("{i}.png")),
        );
    }
    let spec = SourceSpec::Images {
        paths: SourceSpec::expand_images(std::slice::from_ref(&dir)).expect("expand"),
        fps: 20.0,
        width: None,
        height: None,
        looping: false,
    };
    let bus = started(spec);
    let b = bus.attach(det("d", 48, 32)).expect("attach");
    let deadline = Instant::now() + Duration::from_secs(5);
    while bus.state() != BusState::Eos {
        assert!(Instant::now() < deadline, "no EOS; state {:?}", bus.state());
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(bus.source_frames(), 2);
    let ev: Vec<_> = std::iter::from_fn(|| bus.next_event(Duration::from_millis(10))).collect();
    assert!(ev.iter().any(|e| e.kind == EventKind::Eos), "{ev:?}");
    // After EOS a pull waits out its timeout (a consumer loop sleeps, it does not spin) and
    // the policy leg's latest too; first what was queued before the end.
    while b.pull(Duration::from_millis(10)).expect("drain").is_some() {}
    while bus
        .policy()
        .latest(Duration::from_millis(10))
        .expect("drain")
        .is_some()
    {}
    for wait in [Duration::from_millis(150), Duration::from_millis(300)] {
        let t0 = Instant::now();
        assert!(b.pull(wait).expect("pull at EOS").is_none());
        assert!(
            t0.elapsed() >= wait,
            "pull returned after {:?}",
            t0.elapsed()
        );
        let t0 = Instant::now();
        assert!(bus.policy().latest(wait).expect("latest at EOS").is_none());
        assert!(
            t0.elapsed() >= wait,
            "latest returned after {:?}",
            t0.elapsed()
        );
    }
    assert!(b.pull(Duration::ZERO).expect("poll").is_none()); // a poll stays a poll
    bus.detach(&b).expect("detach at EOS");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_failed_branch_says_so_on_pull_and_the_bus_goes_on() {
    use gst::prelude::*;
    let bus = started(pattern(320, 240, 30.0));
    let b = bus.attach(det("broken", 64, 48)).expect("attach");
    let other = bus.attach(det("fine", 64, 48)).expect("attach");
    assert!(b.pull(Duration::from_secs(5)).expect("pull").is_some());
    // One of the branch's elements fails, as a converter or encoder can.
    let bin = bus
        .gst_pipeline()
        .children()
        .into_iter()
        .find(|e| e.name().starts_with(BRANCH_PREFIX) && e.name().contains("broken"))
        .expect("the branch's bin");
    let element = bin
        .downcast_ref::<gst::Bin>()
        .expect("a bin")
        .children()
        .into_iter()
        .next()
        .expect("an element");
    element.post_error_message(gst::error_msg!(
        gst::CoreError::Failed,
        ["injected failure"]
    ));
    let deadline = Instant::now() + Duration::from_secs(5);
    let err = loop {
        match b.pull(Duration::from_millis(50)) {
            Err(e) => break e,
            Ok(_) => assert!(Instant::now() < deadline, "the failure never reached pull"),
        }
    };
    assert!(
        matches!(&err, Error::BranchFailed { name, reason } if name == "broken" && reason.contains("injected")),
        "{err:?}"
    );
    assert!(b.last_error().is_some_and(|e| e.contains("injected")));
    let ev: Vec<_> = std::iter::from_fn(|| bus.next_event(Duration::from_millis(10))).collect();
    assert!(
        ev.iter()
            .any(|e| e.kind == EventKind::BranchError && e.branch.as_deref() == Some("broken")),
        "{ev:?}"
    );
    // The bus and the other branch go on.
    wait_policy_frames(&bus, 10);
    assert!(other.pull(Duration::from_secs(2)).expect("other").is_some());
    assert_eq!(bus.policy().stats().gaps, 0);
    assert_eq!(bus.state(), BusState::Playing);
    bus.detach(&b).expect("a failed branch detaches");
    bus.detach(&other).expect("detach");
}

#[test]
fn missing_file_and_bad_uri_are_source_errors() {
    assert!(
        matches!(SourceSpec::file("/nonexistent/x.mp4", false), Err(Error::SourceNotFound(m)) if m.contains("/nonexistent/x.mp4"))
    );
    let spec = SourceSpec::Uri {
        uri: "rtsp://127.0.0.1:9/none".into(),
        looping: false,
        live: None,
    };
    let bus = CameraPipeline::new(
        spec,
        PipelineOptions {
            start_timeout: Duration::from_secs(10),
            ..Default::default()
        },
    )
    .expect("build");
    let err = bus.start().expect_err("unreachable");
    assert!(
        matches!(&err, Error::Source(m) if m.contains("rtsp://127.0.0.1:9/none")),
        "{err}"
    );
}

#[test]
fn a_queue_that_would_hold_gigabytes_is_refused_with_the_numbers() {
    // 4K RGBA: 33 MB a frame. 1024 of them would be 34 GB.
    let bus = started(pattern(3840, 2160, 2.0));
    wait_policy_frames(&bus, 1);
    let mut deep = det("deep", 64, 64);
    deep.queue_depth = 1024;
    let err = bus.attach(deep).expect_err("a 34 GB queue");
    assert!(
        matches!(&err, Error::Spec(m) if m.contains("3840x2160") && m.contains("queue_depth <= 8")),
        "{err:?}"
    );
    let mut fits = det("fits", 64, 64);
    fits.queue_depth = 8;
    let b = bus.attach(fits).expect("8 x 33 MB fits the budget");
    assert!(b.pull(Duration::from_secs(5)).expect("pull").is_some());
    bus.detach(&b).expect("detach");
}

#[test]
fn a_jpeg_branch_delivers_compressed_frames() {
    let bus = started(pattern(640, 480, 30.0));
    let mut spec = BranchSpec::new("jpeg", PixelFormat::Jpeg);
    spec.width = Some(320);
    spec.height = Some(240);
    spec.jpeg_quality = 70;
    let b = bus.attach(spec).expect("attach");
    let f = b
        .pull(Duration::from_secs(5))
        .expect("pull")
        .expect("a frame");
    assert_eq!((f.format, f.width, f.height), (PixelFormat::Jpeg, 320, 240));
    let data = f.data();
    assert_eq!(&data[..2], &[0xFF, 0xD8], "JPEG start of image");
    assert_eq!(&data[data.len() - 2..], &[0xFF, 0xD9], "JPEG end of image");
    assert!(data.len() < 320 * 240 * 3 / 4, "{} bytes", data.len());
    assert!(f.seq > 0 || f.capture_ns > 0);
    bus.detach(&b).expect("detach");
    let mut bad = BranchSpec::new("bad", PixelFormat::Jpeg);
    bad.jpeg_quality = 0;
    assert!(matches!(bus.attach(bad), Err(Error::Spec(m)) if m.contains("jpeg_quality")));
}

/// Runs `desc ! filesink location=path` to its end; the file's bytes.
fn encode_one(desc: &str, path: &std::path::Path) -> Vec<u8> {
    use gst::prelude::*;
    teebus::init().expect("init");
    let p = gst::parse::launch(&format!("{desc} ! filesink location={}", path.display()))
        .expect("launch");
    p.set_state(gst::State::Playing).expect("play");
    let bus = p.bus().expect("bus");
    let _ = bus.timed_pop_filtered(
        gst::ClockTime::from_seconds(5),
        &[gst::MessageType::Eos, gst::MessageType::Error],
    );
    p.set_state(gst::State::Null).expect("null");
    std::fs::read(path).expect("encoded")
}

/// A `sensor_msgs/msg/CompressedImage` in CDR.
fn compressed_image(stamp_ns: u64, jpeg: &[u8]) -> Vec<u8> {
    fn align(m: &mut Vec<u8>) {
        while !(m.len() - 4).is_multiple_of(4) {
            m.push(0);
        }
    }
    fn string(m: &mut Vec<u8>, s: &str) {
        align(m);
        m.extend_from_slice(&(s.len() as u32 + 1).to_le_bytes());
        m.extend_from_slice(s.as_bytes());
        m.push(0);
    }
    let mut m = vec![0, 1, 0, 0];
    m.extend_from_slice(&((stamp_ns / 1_000_000_000) as i32).to_le_bytes());
    m.extend_from_slice(&((stamp_ns % 1_000_000_000) as u32).to_le_bytes());
    string(&mut m, "cam");
    string(&mut m, "jpeg");
    align(&mut m);
    m.extend_from_slice(&(jpeg.len() as u32).to_le_bytes());
    m.extend_from_slice(jpeg);
    m
}

/// A replayed recording whose picture size changes renegotiates its JPEG decoder, and the
/// decoder's allocation query goes down every leg. A branch whose consumer never pulls would
/// hold that query behind its full queue, and the source with it, unless the branch answers it
/// at its door: the policy leg must not wait for a consumer that never reads.
#[test]
fn a_size_change_does_not_wait_for_a_branch_nobody_reads() {
    let dir = std::env::temp_dir().join(format!("teebus-sizes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let jpegs: Vec<Vec<u8>> = [(96, 64), (64, 48), (80, 60)]
        .iter()
        .enumerate()
        .map(|(i, (w, h))| {
            encode_one(
                &format!("videotestsrc num-buffers=1 ! video/x-raw,width={w},height={h} ! jpegenc"),
                &dir.join(format!("{i}.jpg")),
            )
        })
        .collect();
    let path = dir.join("sizes.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&path).expect("create"));
        let mut w = mcap::Writer::new(file).expect("writer");
        let schema = w
            .add_schema("sensor_msgs/msg/CompressedImage", "ros2msg", b"")
            .expect("schema");
        let channel = w
            .add_channel(schema, "/cam/compressed", "cdr", &Default::default())
            .expect("channel");
        for i in 0..90u64 {
            let t = 1_000_000_000 + i * 20_000_000;
            let header = mcap::records::MessageHeader {
                channel_id: channel,
                sequence: i as u32,
                log_time: t,
                publish_time: t,
            };
            let data = compressed_image(t, &jpegs[i as usize % 3]);
            w.write_to_known_channel(&header, &data).expect("message");
        }
        w.finish().expect("finish");
    }
    let bus = started(SourceSpec::Mcap {
        path: path.clone(),
        topic: None,
        looping: true,
        rate: 1.0,
        recorded_stamps: false,
        start_paused: false,
    });
    // Native size (no scaling): the branch sees every size change.
    let mut spec = BranchSpec::new("never_read", PixelFormat::Rgb);
    spec.queue_depth = 2;
    let idle = bus.attach(spec).expect("attach");
    // Ten rounds of three sizes, each change a renegotiation.
    wait_policy_frames(&bus, 30);
    let s = bus.policy().stats();
    assert_eq!(s.gaps, 0, "{s:?}");
    let is = idle.stats();
    assert!(is.delivered == 0 && is.received >= 2, "{is:?}");
    bus.stop().expect("stop");
    let _ = std::fs::remove_dir_all(&dir);
}
