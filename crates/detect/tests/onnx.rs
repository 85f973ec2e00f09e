//! End-to-end through ONNX Runtime: the bundled NanoDet on real photos, the project's tiny
//! RT-DETR fixture, and the typed errors of loading. Each test skips (with a printed reason)
//! when `ORT_DYLIB_PATH` does not name an ONNX Runtime library.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};

use detect::{
    DetectorConfig, Engine, Error, ImageView, OnnxDetector, PixelFormat, Resize, TensorData,
};

fn coco_names() -> Vec<String> {
    let p =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../rskills/nanodet-coco/coco80.names");
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect()
}

fn class(name: &str) -> u32 {
    coco_names().iter().position(|n| n == name).unwrap() as u32
}

fn iou(a: [f32; 4], b: [f32; 4]) -> f32 {
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)
}

/// Each detection against the fixture's `[class, score, x1, y1, x2, y2]` rows, the score
/// within `score_tol` and each side within `box_tol` pixels.
#[track_caller]
fn assert_detections(
    what: &str,
    got: &[detect::Detection],
    want: &[serde_json::Value],
    score_tol: f64,
    box_tol: f64,
) {
    for (g, w) in got.iter().zip(want) {
        let w: Vec<f64> = w
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert_eq!(f64::from(g.class_id), w[0], "{what}: class {g:?} vs {w:?}");
        assert!(
            (f64::from(g.score) - w[1]).abs() < score_tol,
            "{what}: score {g:?} vs {w:?}"
        );
        for (a, b) in [g.x1, g.y1, g.x2, g.y2].iter().zip(&w[2..]) {
            assert!(
                (f64::from(*a) - b).abs() < box_tol,
                "{what}: box {g:?} vs {w:?}"
            );
        }
    }
}

fn nanodet(resize: Resize) -> OnnxDetector {
    let mut cfg = DetectorConfig::nanodet_coco_416();
    cfg.preprocess.resize = resize;
    OnnxDetector::load(common::nanodet_model(), cfg).unwrap()
}

/// Boxes labelled by hand on the fixture photos (frame pixels, x1 y1 x2 y2), and whether the
/// model also finds them letterboxed (NanoDet was trained on stretched inputs: letterboxed,
/// `coffee` becomes a full-frame dining table).
const LABELS: &[(&str, &str, [f32; 4], bool)] = &[
    ("grace_hopper", "person", [10.0, 20.0, 512.0, 600.0], true),
    ("grace_hopper", "tie", [220.0, 415.0, 295.0, 530.0], true),
    ("astronaut", "person", [20.0, 12.0, 365.0, 512.0], true),
    ("coffee", "cup", [170.0, 15.0, 415.0, 310.0], false),
];

#[test]
fn runtime_reports_version_and_providers() {
    let Some(info) = common::runtime("runtime_reports_version_and_providers") else {
        return;
    };
    assert!(info.path.is_absolute());
    assert!(info.version.starts_with("1."), "{}", info.version);
    assert!(
        info.providers.iter().any(|p| p == "CPUExecutionProvider"),
        "{:?}",
        info.providers
    );
    // Loading again is idempotent; another file is a conflict, not a second runtime.
    assert_eq!(detect::runtime::init(Some(&info.path)).unwrap(), info);
    assert!(matches!(
        detect::runtime::init(Some(Path::new("/elsewhere/libonnxruntime.so.1.30.0"))),
        Err(Error::RuntimeConflict { .. })
    ));
}

#[test]
fn nanodet_finds_the_labelled_objects() {
    if common::runtime("nanodet_finds_the_labelled_objects").is_none() {
        return;
    }
    for resize in [Resize::Stretch, Resize::Letterbox] {
        let mut det = nanodet(resize);
        for &(photo, label, truth, letterbox_ok) in LABELS {
            if resize == Resize::Letterbox && !letterbox_ok {
                continue;
            }
            let (rgb, w, h) = common::photo(photo);
            let view = ImageView::packed(&rgb, w, h, PixelFormat::Rgb).unwrap();
            let out = det.detect(&view).unwrap();
            let best = out
                .detections
                .iter()
                .filter(|d| d.class_id == class(label))
                .map(|d| iou([d.x1, d.y1, d.x2, d.y2], truth))
                .fold(0.0f32, f32::max);
            assert!(
                best >= 0.5,
                "{photo} {resize:?}: no {label} with IoU >= 0.5 (best {best}); got {:?}",
                out.detections
            );
        }
    }
}

#[test]
fn nanodet_matches_the_numpy_reference_pipeline() {
    if common::runtime("nanodet_matches_the_numpy_reference_pipeline").is_none() {
        return;
    }
    let expected = common::json("nanodet_expected.json");
    let mut stretch = nanodet(Resize::Stretch);
    let mut letterbox = nanodet(Resize::Letterbox);
    for (case, e) in expected["cases"].as_object().unwrap() {
        let (rgb, w, h) = common::photo(e["photo"].as_str().unwrap());
        let det = match e["resize"].as_str().unwrap() {
            "letterbox" => &mut letterbox,
            _ => &mut stretch,
        };
        // Feed BGRx with a padded stride: the format path must not change the result.
        let stride = w * 4 + 12;
        let mut bgrx = vec![0u8; stride * h];
        for y in 0..h {
            for x in 0..w {
                let s = (y * w + x) * 3;
                let d = y * stride + x * 4;
                bgrx[d..d + 4].copy_from_slice(&[rgb[s + 2], rgb[s + 1], rgb[s], 0]);
            }
        }
        let view = ImageView::new(&bgrx, w, h, stride, PixelFormat::Bgrx).unwrap();
        let got = det.detect(&view).unwrap().detections;
        let want = e["detections"].as_array().unwrap();
        assert_eq!(got.len(), want.len(), "{case}: {got:?} vs {want:?}");
        assert_detections(&case.to_string(), &got, want, 2e-3, 1.0);
    }
}

#[test]
fn detector_is_reusable_and_send() {
    if common::runtime("detector_is_reusable_and_send").is_none() {
        return;
    }
    let mut det = nanodet(Resize::Stretch);
    let (rgb, w, h) = common::photo("astronaut");
    let view = ImageView::packed(&rgb, w, h, PixelFormat::Rgb).unwrap();
    let first = det.detect(&view).unwrap();
    let handle = std::thread::spawn(move || {
        let view = ImageView::packed(&rgb, w, h, PixelFormat::Rgb).unwrap();
        let again = det.detect(&view).unwrap();
        (det, again)
    });
    let (mut det, again) = handle.join().unwrap();
    assert_eq!(first.detections, again.detections);
    assert!(first.timings.infer_us > 0);
    // A frame of another size reuses the same detector.
    let small: Vec<u8> = vec![128; 64 * 48 * 3];
    det.detect(&ImageView::packed(&small, 64, 48, PixelFormat::Rgb).unwrap())
        .unwrap();
}

#[test]
fn run_raw_returns_the_six_nanodet_outputs() {
    if common::runtime("run_raw_returns_the_six_nanodet_outputs").is_none() {
        return;
    }
    let mut det = nanodet(Resize::Stretch);
    assert_eq!(det.input_name(), "input_1:0");
    let raw = det.run_raw(&vec![0.0; 3 * 416 * 416]).unwrap();
    let mut shapes: Vec<Vec<i64>> = raw.iter().map(|r| r.shape.clone()).collect();
    shapes.sort();
    let mut want: Vec<Vec<i64>> = [2704, 676, 169]
        .iter()
        .flat_map(|&n| [vec![1, n, 44], vec![1, n, 80]])
        .collect();
    want.sort();
    assert_eq!(shapes, want);
    assert!(raw.iter().all(|r| matches!(r.data, TensorData::F32(_))));
    assert!(matches!(
        det.run_raw(&[0.0; 10]),
        Err(Error::BadConfig { .. })
    ));
}

#[test]
fn model_errors_are_typed_and_name_the_problem() {
    if common::runtime("model_errors_are_typed_and_name_the_problem").is_none() {
        return;
    }
    let cfg = DetectorConfig::nanodet_coco_416();
    let missing = Path::new("/nonexistent/model.onnx");
    match OnnxDetector::load(missing, cfg.clone()) {
        Err(Error::ModelLoad { path, .. }) => assert_eq!(path, missing),
        other => panic!("{other:?}"),
    }
    let corrupt = std::env::temp_dir().join(format!("detect-corrupt-{}.onnx", std::process::id()));
    std::fs::write(&corrupt, b"this is not a protobuf \x00\x01\x02").unwrap();
    let err = OnnxDetector::load(&corrupt, cfg.clone()).unwrap_err();
    std::fs::remove_file(&corrupt).unwrap();
    assert!(
        matches!(&err, Error::ModelLoad { path, .. } if path == &corrupt),
        "{err:?}"
    );
    assert!(err.to_string().contains("detect-corrupt-"), "{err}");

    let model = common::nanodet_model();
    let mut wrong_size = cfg.clone();
    (wrong_size.preprocess.width, wrong_size.preprocess.height) = (320, 320);
    let err = OnnxDetector::load(&model, wrong_size).unwrap_err();
    match &err {
        Error::ModelMismatch { expected, found } => {
            assert!(expected.contains("[1, 3, 320, 320]"), "{expected}");
            assert!(
                found.contains("input_1:0") && found.contains("416"),
                "{found}"
            );
        }
        other => panic!("{other:?}"),
    }
    let mut wrong_classes = cfg.clone();
    wrong_classes.num_classes = 81;
    assert!(matches!(
        OnnxDetector::load(&model, wrong_classes),
        Err(Error::ModelMismatch { .. })
    ));
    let mut wrong_engine = cfg.clone();
    wrong_engine.engine = Engine::RtDetr;
    let err = OnnxDetector::load(&model, wrong_engine).unwrap_err();
    assert!(
        matches!(&err, Error::ModelMismatch { expected, .. } if expected.contains("orig_target_sizes")),
        "{err:?}"
    );
    let mut bad_threshold = cfg;
    bad_threshold.score_threshold = 1.5;
    assert!(matches!(
        OnnxDetector::load(&model, bad_threshold),
        Err(Error::BadConfig { .. })
    ));
}

fn rtdetr_fixture() -> (PathBuf, serde_json::Value) {
    let dir = common::fixtures();
    (
        dir.join("rtdetr_tiny.onnx"),
        common::json("rtdetr_tiny_expected.json"),
    )
}

fn rtdetr_config(e: &serde_json::Value) -> DetectorConfig {
    let mut cfg = DetectorConfig::rtdetr_640(e["num_classes"].as_u64().unwrap() as usize);
    let size = e["input_size"].as_array().unwrap();
    cfg.preprocess.width = size[0].as_u64().unwrap() as usize;
    cfg.preprocess.height = size[1].as_u64().unwrap() as usize;
    cfg.score_threshold = e["score_threshold"].as_f64().unwrap() as f32;
    cfg
}

#[test]
fn rtdetr_fixture_matches_torch() {
    if common::runtime("rtdetr_fixture_matches_torch").is_none() {
        return;
    }
    let (model, e) = rtdetr_fixture();
    let mut det = OnnxDetector::load(&model, rtdetr_config(&e)).unwrap();
    let (rgb, w, h) = common::photo(e["photo"].as_str().unwrap());
    let view = ImageView::packed(&rgb, w, h, PixelFormat::Rgb).unwrap();
    let got = det.detect(&view).unwrap().detections;
    // Torch's top-k queries above the threshold, as (label, score, x1, y1, x2, y2) in frame
    // pixels (orig_target_sizes = the frame's (w, h)).
    let want = e["detections"].as_array().unwrap();
    assert!(
        !want.is_empty(),
        "fixture has no detection above its threshold"
    );
    assert_eq!(got.len(), want.len(), "{got:?}\nvs {want:?}");
    assert_detections("rtdetr", &got, want, 1e-3, 0.5);
}

#[test]
fn rtdetr_raw_outputs_and_letterbox() {
    if common::runtime("rtdetr_raw_outputs_and_letterbox").is_none() {
        return;
    }
    let (model, e) = rtdetr_fixture();
    let cfg = rtdetr_config(&e);
    let mut det = OnnxDetector::load(&model, cfg.clone()).unwrap();
    let raw = det
        .run_raw(&vec![0.5; cfg.preprocess.tensor_len()])
        .unwrap();
    let names: Vec<&str> = raw.iter().map(|r| r.name.as_str()).collect();
    assert!(names.contains(&"labels") && names.contains(&"boxes") && names.contains(&"scores"));
    for r in &raw {
        match r.name.as_str() {
            "labels" => assert!(matches!(r.data, TensorData::I64(_)) && r.shape.len() == 2),
            "boxes" => assert_eq!(r.shape.len(), 3),
            _ => {}
        }
    }
    // Letterbox: boxes come back in model pixels and are mapped into the frame.
    let mut lb = cfg;
    lb.preprocess.resize = Resize::Letterbox;
    lb.score_threshold = 0.0;
    let mut det = OnnxDetector::load(&model, lb).unwrap();
    let (rgb, w, h) = common::photo("coffee");
    let out = det
        .detect(&ImageView::packed(&rgb, w, h, PixelFormat::Rgb).unwrap())
        .unwrap();
    assert!(!out.detections.is_empty());
    for d in &out.detections {
        assert!(
            d.x1 >= 0.0 && d.y1 >= 0.0 && d.x2 <= w as f32 && d.y2 <= h as f32,
            "{d:?}"
        );
    }
}

#[test]
fn score_threshold_changes_from_the_next_frame() {
    if common::runtime("score_threshold_changes_from_the_next_frame").is_none() {
        return;
    }
    let mut det = nanodet(Resize::Stretch);
    let (rgb, w, h) = common::photo("grace_hopper");
    let view = ImageView::packed(&rgb, w, h, PixelFormat::Rgb).unwrap();
    let default = det.detect(&view).unwrap().detections;
    let low = det.config().score_threshold / 2.0;
    det.set_score_threshold(low).unwrap();
    let more = det.detect(&view).unwrap().detections;
    assert!(more.len() > default.len(), "{more:?} vs {default:?}");
    assert!(more.iter().all(|d| d.score > low), "{more:?}");
    det.set_score_threshold(0.99).unwrap();
    let top = det.detect(&view).unwrap().detections;
    assert!(top.len() < default.len(), "{top:?}");
    for bad in [1.5, -0.1, f32::NAN] {
        assert!(matches!(
            det.set_score_threshold(bad),
            Err(Error::BadConfig { .. })
        ));
        assert_eq!(det.config().score_threshold, 0.99);
    }
}

/// Every detection of `a` equals `b`'s to within float noise of a batched run.
fn assert_same(what: &str, a: &[detect::Detection], b: &[detect::Detection]) {
    assert_eq!(a.len(), b.len(), "{what}: {a:?}\nvs {b:?}");
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x.class_id, y.class_id, "{what}");
        assert!((x.score - y.score).abs() <= 1e-4, "{what}: {x:?} vs {y:?}");
        let iou = iou([x.x1, x.y1, x.x2, x.y2], [y.x1, y.y1, y.x2, y.y2]);
        assert!(iou >= 0.999, "{what}: {x:?} vs {y:?}");
    }
}

#[test]
fn a_batch_of_frames_of_several_sizes_gives_each_its_own_detections() {
    if common::runtime("a_batch_of_frames_of_several_sizes_gives_each_its_own_detections").is_none()
    {
        return;
    }
    let photos: Vec<_> = ["grace_hopper", "astronaut", "coffee"]
        .iter()
        .map(|p| common::photo(p))
        .collect();
    let views: Vec<ImageView<'_>> = photos
        .iter()
        .map(|(rgb, w, h)| ImageView::packed(rgb, *w, *h, PixelFormat::Rgb).unwrap())
        .collect();
    let (rtdetr, e) = rtdetr_fixture();
    for resize in [Resize::Stretch, Resize::Letterbox] {
        let mut rt = rtdetr_config(&e);
        rt.preprocess.resize = resize;
        let detectors = [
            ("nanodet", nanodet(resize)),
            ("rtdetr", OnnxDetector::load(&rtdetr, rt).unwrap()),
        ];
        for (name, mut det) in detectors {
            assert!(det.takes_batch(), "{name}");
            let batch = det.detect_batch(&views).unwrap();
            assert_eq!(batch.len(), views.len());
            let mut found = 0;
            for (k, (view, got)) in views.iter().zip(&batch).enumerate() {
                let alone = det.detect(view).unwrap();
                assert_same(
                    &format!("{name} {resize:?} frame {k}"),
                    &got.detections,
                    &alone.detections,
                );
                found += alone.detections.len();
            }
            assert!(found > 0, "{name} {resize:?}: nothing to compare");
        }
    }
    let mut det = nanodet(Resize::Stretch);
    for n in [0, detect::MAX_BATCH + 1] {
        let many = vec![views[0]; n];
        let err = det.detect_batch(&many).unwrap_err();
        assert!(matches!(err, Error::BadConfig { .. }), "{n}: {err}");
    }
}
