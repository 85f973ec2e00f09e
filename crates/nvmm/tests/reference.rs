//! The CPU reference against hand-computed values (every format, both resize modes), against
//! the CPU tier's preprocessing (`detect`), and against the numpy reference's expectations.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::{detect_format, max_abs_diff, param_sets, Packed};
use nvmm::reference::{preprocess, preprocess_f16, HostFrame};
use nvmm::{ColorOrder, DType, PixelFormat, PreprocessConfig, PreprocessParams, Resize};

/// Raw values out: scale 1, mean 0, std 1, RGB planes.
fn raw(width: usize, height: usize, resize: Resize) -> PreprocessParams {
    PreprocessParams::from_config(&PreprocessConfig::raw(width, height, resize), DType::F32)
}

/// The 2x2 test image: R = 40x + 80y, G = R + 10, B = R + 20 (linear, so bilinear
/// interpolation is exact and easy to compute by hand).
fn tiny_rgb() -> Vec<u8> {
    let mut v = Vec::new();
    for y in 0..2u8 {
        for x in 0..2u8 {
            let r = 40 * x + 80 * y;
            v.extend_from_slice(&[r, r + 10, r + 20]);
        }
    }
    v
}

fn planes(t: &[f32], n: usize) -> [&[f32]; 3] {
    [&t[..n], &t[n..2 * n], &t[2 * n..]]
}

const PACKED: [PixelFormat; 6] = PixelFormat::PACKED_COLOR;

#[test]
fn stretch_upscale_by_hand_every_packed_format() {
    // 2 -> 4: sx = (j + 0.5) / 2 - 0.5 = -0.25, 0.25, 0.75, 1.25 -> clamped 0, .25, .75, 1.
    #[rustfmt::skip]
    let red = [
        0.0, 10.0, 30.0, 40.0,
        20.0, 30.0, 50.0, 60.0,
        60.0, 70.0, 90.0, 100.0,
        80.0, 90.0, 110.0, 120.0,
    ];
    for format in PACKED {
        for extra in [0, 5] {
            let p = Packed::new(&tiny_rgb(), 2, 2, format, extra);
            let t = preprocess(&p.host_frame(), &raw(4, 4, Resize::Stretch)).unwrap();
            let [r, g, b] = planes(&t, 16);
            assert_eq!(r, red, "{format:?} R");
            let plus = |k: f32| red.map(|v| v + k);
            assert_eq!(g, plus(10.0), "{format:?} G");
            assert_eq!(b, plus(20.0), "{format:?} B");
        }
    }
}

#[test]
fn stretch_downscale_and_bgr_normalisation_by_hand() {
    // 2x2 -> 1x1: sx = 0.5 * 2 - 0.5 = 0.5 -> the mean of the four pixels: R 60, G 70, B 80.
    let p = Packed::new(&tiny_rgb(), 2, 2, PixelFormat::Rgba, 0);
    let mut params = raw(1, 1, Resize::Stretch);
    params.color_order = ColorOrder::Bgr;
    params.mean = [10.0, 20.0, 30.0]; // model order: B, G, R
    params.std = [2.0, 4.0, 8.0];
    let t = preprocess(&p.host_frame(), &params).unwrap();
    assert_eq!(
        t,
        vec![
            (80.0 - 10.0) / 2.0,
            (70.0 - 20.0) / 4.0,
            (60.0 - 30.0) / 8.0
        ]
    );
    let mut params = raw(1, 1, Resize::Stretch);
    params.scale = 0.5;
    let t = preprocess(&p.host_frame(), &params).unwrap();
    assert_eq!(t, vec![30.0, 35.0, 40.0]);
}

#[test]
fn letterbox_by_hand() {
    // 2x2 into 4x2: s = min(4/2, 2/2) = 1 -> a 2x2 box at x = 1, pad columns 0 and 3.
    let p = Packed::new(&tiny_rgb(), 2, 2, PixelFormat::Bgrx, 3);
    let mut params = raw(4, 2, Resize::Letterbox);
    params.pad_value = 114;
    let t = preprocess(&p.host_frame(), &params).unwrap();
    let [r, g, b] = planes(&t, 8);
    assert_eq!(r, [114.0, 0.0, 40.0, 114.0, 114.0, 80.0, 120.0, 114.0]);
    assert_eq!(g, [114.0, 10.0, 50.0, 114.0, 114.0, 90.0, 130.0, 114.0]);
    assert_eq!(b, [114.0, 20.0, 60.0, 114.0, 114.0, 100.0, 140.0, 114.0]);

    // 2x2 into 3x5: s = min(1.5, 2.5) = 1.5 -> round(3) x round(3) box, y = (5 - 3) / 2 = 1.
    // In the box: sx = (j + 0.5) * 2/3 - 0.5 = -1/6, 1/2, 7/6 -> 0, 0.5, 1.
    let mut params = raw(3, 5, Resize::Letterbox);
    params.pad_value = 7;
    params.scale = 2.0;
    params.mean = [4.0; 3];
    params.std = [2.0; 3];
    let t = preprocess(
        &HostFrame::packed(&tiny_rgb(), 2, 2, 6, PixelFormat::Rgb).unwrap(),
        &params,
    )
    .unwrap();
    let [r, _, _] = planes(&t, 15);
    let pad = (7.0 * 2.0 - 4.0) / 2.0;
    let n = |v: f32| (v * 2.0 - 4.0) / 2.0;
    let expect = [
        pad,
        pad,
        pad,
        n(0.0),
        n(20.0),
        n(40.0),
        n(40.0),
        n(60.0),
        n(80.0),
        n(80.0),
        n(100.0),
        n(120.0),
        pad,
        pad,
        pad,
    ];
    for (i, (a, e)) in r.iter().zip(expect).enumerate() {
        assert!((a - e).abs() < 1e-5, "R[{i}] = {a}, expected {e}");
    }
}

#[test]
fn letterbox_rounding_follows_the_cpu_tier() {
    // 1280x720 into 416x416: 416 x round(234.0) at y = 91 (as detect's own unit test).
    let params = {
        let mut p = PreprocessParams::nanodet_416();
        p.resize = Resize::Letterbox;
        p
    };
    let cb = nvmm::ContentBox::new(1280, 720, &params);
    assert_eq!((cb.x, cb.y, cb.w, cb.h), (0, 91, 416, 234));
    let t = nvmm::ContentBox::new(1280, 720, &params).transform(1280, 720);
    let d = detect::Transform::for_frame(1280, 720, &params.config).unwrap();
    assert_eq!(
        (t.scale_x, t.scale_y, t.pad_x, t.pad_y),
        (d.scale_x, d.scale_y, d.pad_x, d.pad_y)
    );
}

#[test]
fn nv12_by_hand() {
    // Neutral chroma: grey = 1.164383 * (Y - 16). A 2x2 frame upscaled to 4x4 (taps as above).
    let y = [16u8, 32, 64, 128];
    let uv = [128u8, 128];
    let frame = HostFrame::nv12(&y, 2, &uv, 2, 2, 2).unwrap();
    let t = preprocess(&frame, &raw(4, 4, Resize::Stretch)).unwrap();
    let g = |v: f32| 1.164383f32 * (v - 16.0);
    let (a, b, c, d) = (g(16.0), g(32.0), g(64.0), g(128.0));
    let lerp = |p: f32, q: f32, f: f32| p + (q - p) * f;
    // Output (1, 2): sx = 0.25, sy = 0.75.
    let expect = lerp(lerp(a, c, 0.75), lerp(b, d, 0.75), 0.25);
    for plane in 0..3 {
        let v = t[plane * 16 + 2 * 4 + 1];
        assert!((v - expect).abs() < 1e-4, "plane {plane}: {v} vs {expect}");
    }
    assert_eq!(t[0], 0.0);
    assert!((t[15] - 130.410_9).abs() < 1e-3, "{}", t[15]);

    // One red pixel, Y=81 Cb=90 Cr=240: R = 1.164383*65 + 1.596027*112 = 254.43992;
    // G and B come out slightly negative and clamp to 0.
    let frame = HostFrame::nv12(&[81], 1, &[90, 240], 2, 1, 1).unwrap();
    let t = preprocess(&frame, &raw(2, 1, Resize::Letterbox)).unwrap();
    // 1x1 into 2x1: s = min(2, 1) = 1 -> a 1x1 box at x = 0 (pad 0 at x = 1).
    assert!((t[0] - 254.439_92).abs() < 1e-3, "{}", t[0]);
    assert_eq!(&t[1..], &[0.0, 0.0, 0.0, 0.0, 0.0]);
}

#[test]
fn nv12_odd_sizes_use_the_last_chroma_pair() {
    // 3x3 luma, 2x2 chroma pairs; the pixel at (2, 2) takes chroma pair (1, 1).
    let y = [100u8; 9];
    let uv = [128u8, 128, 128, 128, 128, 128, 200, 60];
    let frame = HostFrame::nv12(&y, 3, &uv, 4, 3, 3).unwrap();
    assert_eq!(frame.rgb(2, 2), nvmm::reference::nv12_to_rgb(100, 200, 60));
    assert_eq!(frame.rgb(1, 1), nvmm::reference::nv12_to_rgb(100, 128, 128));
}

#[test]
fn fp16_is_the_rounded_fp32() {
    let p = Packed::new(&common::noise(17 * 9 * 3, 3), 17, 9, PixelFormat::Rgb, 2);
    let params = PreprocessParams::nanodet_416();
    let f32s = preprocess(&p.host_frame(), &params).unwrap();
    let f16s = preprocess_f16(&p.host_frame(), &params).unwrap();
    for (a, h) in f32s.iter().zip(&f16s) {
        assert_eq!(nvmm::reference::f32_to_f16_bits(*a), *h);
    }
}

/// The reference and `detect::preprocess` on one packed frame.
fn compare_with_detect(p: &Packed, params: &PreprocessParams, what: &str) -> f32 {
    let ours = preprocess(&p.host_frame(), params).unwrap();
    let view = detect::ImageView::new(
        &p.bytes,
        p.width,
        p.height,
        p.pitch[0],
        detect_format(p.format).unwrap(),
    )
    .unwrap();
    let mut theirs = vec![0f32; params.tensor_len()];
    detect::preprocess(&view, &params.config, &mut theirs).unwrap();
    let d = max_abs_diff(&ours, &theirs);
    assert!(d <= 1e-5, "{what}: max |reference - detect| = {d}");
    d
}

#[test]
fn matches_detect_on_synthetic_frames() {
    let mut worst = 0.0f32;
    for (w, h) in [(37, 23), (5, 61), (640, 480)] {
        let rgb = common::noise(w * h * 3, (w * h) as u64);
        for format in PACKED {
            let p = Packed::new(&rgb, w, h, format, 3);
            for (name, params) in param_sets() {
                let what = format!("noise {w}x{h} {format:?} {name}");
                worst = worst.max(compare_with_detect(&p, &params, &what));
            }
        }
    }
    println!("synthetic: worst |reference - detect| = {worst:e}");
}

#[test]
fn matches_detect_on_real_photos() {
    let mut worst = 0.0f32;
    for (i, name) in common::PHOTOS.iter().enumerate() {
        let (rgb, w, h) = common::photo(name);
        // Every format on one photo, RGB and BGRx on the others (keeps the debug run short).
        let formats: &[PixelFormat] = if i == 0 {
            &PACKED
        } else {
            &[PixelFormat::Rgb, PixelFormat::Bgrx]
        };
        for &format in formats {
            let p = Packed::new(&rgb, w, h, format, 0);
            for (pname, params) in param_sets() {
                let what = format!("{name} {format:?} {pname}");
                worst = worst.max(compare_with_detect(&p, &params, &what));
            }
        }
    }
    println!("photos: worst |reference - detect| = {worst:e}");
}

#[test]
fn matches_the_numpy_reference() {
    let cases = common::json("preprocess_expected.json");
    for (name, case) in cases.as_object().unwrap() {
        let (rgb, w, h) = common::photo(case["photo"].as_str().unwrap());
        let c = &case["config"];
        let f3 = |k: &str| -> [f32; 3] {
            let a = c[k].as_array().unwrap();
            std::array::from_fn(|i| a[i].as_f64().unwrap() as f32)
        };
        let params = PreprocessParams {
            config: PreprocessConfig {
                width: c["width"].as_u64().unwrap() as usize,
                height: c["height"].as_u64().unwrap() as usize,
                color_order: ColorOrder::parse(c["color_order"].as_str().unwrap()).unwrap(),
                scale: c["scale"].as_f64().unwrap() as f32,
                mean: f3("mean"),
                std: f3("std"),
                resize: Resize::parse(c["resize"].as_str().unwrap()).unwrap(),
                pad_value: c["pad_value"].as_u64().unwrap() as u8,
            },
            dtype: DType::F32,
        };
        let frame = HostFrame::packed(&rgb, w, h, w * 3, PixelFormat::Rgb).unwrap();
        let out = preprocess(&frame, &params).unwrap();
        let plane = params.width * params.height;
        common::assert_matches_case(name, &out, case, plane, 1e-4);
    }
}
