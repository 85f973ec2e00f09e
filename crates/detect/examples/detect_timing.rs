//! Prints the cost of each detector stage on this machine: preprocessing of common frame sizes
//! into the NanoDet input, and a full NanoDet `detect` (needs `ORT_DYLIB_PATH`).
//!
//! ```text
//! ORT_DYLIB_PATH=.../onnxruntime/capi/libonnxruntime.so.1.32.0 \
//!     cargo run --release -p detect --example detect_timing
//! ```
//! Comparisons against numpy / OpenCV belong to the project's benchmark (`bench/`); this
//! is the Rust side alone.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use detect::{
    DetectorConfig, ImageView, OnnxDetector, PixelFormat, PreprocessConfig, Preprocessor, Resize,
};

/// (median, minimum) wall time of `f` in µs.
fn time_us(mut f: impl FnMut(), iters: usize) -> (f64, f64) {
    let mut t: Vec<f64> = (0..iters)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    t.sort_by(f64::total_cmp);
    (t[t.len() / 2], t[0])
}

fn frame(w: usize, h: usize, bpp: usize) -> Vec<u8> {
    (0..w * h * bpp).map(|i| (i * 31 % 251) as u8).collect()
}

fn main() {
    println!("{:<34} {:>10} {:>10}", "stage", "median µs", "min µs");
    for (w, h, format) in [
        (1280, 720, PixelFormat::Rgb),
        (1280, 720, PixelFormat::Bgrx),
        (1920, 1080, PixelFormat::Rgb),
        (640, 480, PixelFormat::Rgb),
    ] {
        for resize in [Resize::Stretch, Resize::Letterbox] {
            let mut cfg = PreprocessConfig::nanodet_416();
            cfg.resize = resize;
            let data = frame(w, h, format.channels().unwrap());
            let view = ImageView::packed(&data, w, h, format).unwrap();
            let mut pre = Preprocessor::new(cfg.clone()).unwrap();
            let mut out = vec![0.0; cfg.tensor_len()];
            let (med, min) = time_us(
                || {
                    pre.run(&view, &mut out).unwrap();
                },
                300,
            );
            let name = format!("preprocess {w}x{h} {format:?} {resize:?}");
            println!("{name:<34} {med:>10.0} {min:>10.0}");
        }
    }
    if std::env::var("ORT_DYLIB_PATH").map_or(true, |v| v.is_empty()) {
        println!("(set ORT_DYLIB_PATH to time the NanoDet session)");
        return;
    }
    let model = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../rskills/nanodet-coco/nanodet-g-416-coco.onnx"
    );
    let mut det = OnnxDetector::load(model, DetectorConfig::nanodet_coco_416()).unwrap();
    let data = frame(1280, 720, 3);
    let view = ImageView::packed(&data, 1280, 720, PixelFormat::Rgb).unwrap();
    let mut stages = Vec::new();
    for _ in 0..5 {
        det.detect(&view).unwrap();
    }
    for _ in 0..50 {
        stages.push(det.detect(&view).unwrap().timings);
    }
    let stat = |f: fn(&detect::Timings) -> u64| {
        let mut v: Vec<u64> = stages.iter().map(f).collect();
        v.sort_unstable();
        (v[v.len() / 2], v[0])
    };
    for (name, f) in [
        (
            "nanodet preprocess 1280x720",
            (|t| t.preprocess_us) as fn(&detect::Timings) -> u64,
        ),
        ("nanodet Session::run", |t| t.infer_us),
        ("nanodet decode + NMS", |t| t.decode_us),
    ] {
        let (med, min) = stat(f);
        println!("{name:<34} {med:>10} {min:>10}");
    }
}
