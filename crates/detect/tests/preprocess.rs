//! Preprocessing against hand-computed values and against the numpy reference
//! (`tests/reference_decoders.py`, via `tests/fixtures/detect/preprocess_expected.json`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::assert_close;
use detect::{
    preprocess, ColorOrder, Error, ImageView, PixelFormat, PreprocessConfig, Preprocessor, Resize,
    Transform,
};

const ALL_FORMATS: [PixelFormat; 6] = PixelFormat::PACKED_COLOR;

/// Raw values out: scale 1, mean 0, std 1, RGB planes.
fn raw(width: usize, height: usize, resize: Resize) -> PreprocessConfig {
    PreprocessConfig::raw(width, height, resize)
}

/// Packs `rgb` (w x h x 3) into `format` with `extra` junk bytes at the end of each row.
fn pack(rgb: &[[u8; 3]], w: usize, format: PixelFormat, extra: usize) -> (Vec<u8>, usize) {
    let bpp = format.channels().unwrap();
    let stride = w * bpp + extra;
    let h = rgb.len() / w;
    let mut data = vec![0xAB; stride * h];
    for (i, px) in rgb.iter().enumerate() {
        let (x, y) = (i % w, i / w);
        let o = y * stride + x * bpp;
        let [r, g, b] = *px;
        let bytes: &[u8] = match format {
            PixelFormat::Rgb => &[r, g, b],
            PixelFormat::Bgr => &[b, g, r],
            PixelFormat::Rgba => &[r, g, b, 0x11],
            PixelFormat::Bgra => &[b, g, r, 0x22],
            PixelFormat::Rgbx => &[r, g, b, 0x33],
            PixelFormat::Bgrx => &[b, g, r, 0x44],
            other => panic!("{other} is not a packed colour format"),
        };
        data[o..o + bpp].copy_from_slice(bytes);
    }
    (data, stride)
}

fn run(rgb: &[[u8; 3]], w: usize, h: usize, cfg: &PreprocessConfig) -> (Vec<f32>, Transform) {
    let (data, stride) = pack(rgb, w, PixelFormat::Rgb, 0);
    let view = ImageView::new(&data, w, h, stride, PixelFormat::Rgb).unwrap();
    let mut out = vec![f32::NAN; cfg.tensor_len()];
    let t = preprocess(&view, cfg, &mut out).unwrap();
    (out, t)
}

/// Plane `c` of an NCHW output as rows.
fn plane(out: &[f32], cfg: &PreprocessConfig, c: usize) -> Vec<Vec<f32>> {
    let n = cfg.width * cfg.height;
    out[c * n..(c + 1) * n]
        .chunks(cfg.width)
        .map(<[f32]>::to_vec)
        .collect()
}

#[track_caller]
fn assert_rows(got: &[Vec<f32>], want: &[&[f32]]) {
    assert_eq!(got.len(), want.len(), "rows");
    for (y, (g, w)) in got.iter().zip(want).enumerate() {
        assert_eq!(g.len(), w.len(), "row {y} length");
        for (x, (a, b)) in g.iter().zip(w.iter()).enumerate() {
            assert_close(*a, *b, 1e-4, &format!("pixel ({x}, {y})"));
        }
    }
}

fn gray_row(values: &[u8]) -> Vec<[u8; 3]> {
    values.iter().map(|&v| [v, v / 2, 255 - v]).collect()
}

#[test]
fn same_size_is_a_copy_in_every_format_and_stride() {
    let (w, h) = (3, 2);
    let rgb: Vec<[u8; 3]> = (0..w * h)
        .map(|i| [(10 * i) as u8, (100 + i) as u8, (200 + i) as u8])
        .collect();
    let cfg = raw(w, h, Resize::Stretch);
    for format in ALL_FORMATS {
        for extra in [0, 1, 5] {
            let (data, stride) = pack(&rgb, w, format, extra);
            let view = ImageView::new(&data, w, h, stride, format).unwrap();
            let mut out = vec![0.0; cfg.tensor_len()];
            let t = preprocess(&view, &cfg, &mut out).unwrap();
            assert_eq!(t, Transform::identity());
            for (i, px) in rgb.iter().enumerate() {
                for c in 0..3 {
                    assert_eq!(out[c * w * h + i], f32::from(px[c]), "{format:?} +{extra}");
                }
            }
        }
    }
}

#[test]
fn downscale_averages_neighbours() {
    // 4 -> 2: sample centres at 0.5 and 2.5.
    let rgb = gray_row(&[0, 10, 20, 30]);
    let cfg = raw(2, 1, Resize::Stretch);
    let (out, t) = run(&rgb, 4, 1, &cfg);
    assert_rows(&plane(&out, &cfg, 0), &[&[5.0, 25.0]]);
    assert_eq!((t.scale_x, t.scale_y), (0.5, 1.0));
}

#[test]
fn upscale_interpolates_and_clamps_edges() {
    // 2 -> 4: centres at -0.25 (clamped to 0), 0.25, 0.75, 1.25 (clamped to 1).
    let rgb = gray_row(&[0, 100]);
    let cfg = raw(4, 1, Resize::Stretch);
    let (out, _) = run(&rgb, 2, 1, &cfg);
    assert_rows(&plane(&out, &cfg, 0), &[&[0.0, 25.0, 75.0, 100.0]]);
    // Green is v / 2 = [0, 50], blue 255 - v = [255, 155].
    assert_rows(&plane(&out, &cfg, 1), &[&[0.0, 12.5, 37.5, 50.0]]);
    assert_rows(&plane(&out, &cfg, 2), &[&[255.0, 230.0, 180.0, 155.0]]);
}

#[test]
fn two_by_two_to_three_by_three() {
    // Centres at -1/6 (-> 0), 1/2, 7/6 (-> 1) on both axes.
    let rgb = gray_row(&[0, 60, 120, 180]);
    let cfg = raw(3, 3, Resize::Stretch);
    let (out, _) = run(&rgb, 2, 2, &cfg);
    assert_rows(
        &plane(&out, &cfg, 0),
        &[
            &[0.0, 30.0, 60.0],
            &[60.0, 90.0, 120.0],
            &[120.0, 150.0, 180.0],
        ],
    );
}

#[test]
fn letterbox_wide_frame_pads_top_and_bottom() {
    let rgb = gray_row(&[1, 2, 3, 4, 5, 6, 7, 8]);
    let mut cfg = raw(4, 4, Resize::Letterbox);
    cfg.pad_value = 7;
    let (out, t) = run(&rgb, 4, 2, &cfg);
    assert_eq!(
        t,
        Transform {
            scale_x: 1.0,
            scale_y: 1.0,
            pad_x: 0.0,
            pad_y: 1.0
        }
    );
    assert_rows(
        &plane(&out, &cfg, 0),
        &[
            &[7.0; 4],
            &[1.0, 2.0, 3.0, 4.0],
            &[5.0, 6.0, 7.0, 8.0],
            &[7.0; 4],
        ],
    );
}

#[test]
fn letterbox_tall_frame_pads_left_and_right() {
    let rgb = gray_row(&[1, 2, 3, 4, 5, 6, 7, 8]);
    let mut cfg = raw(4, 4, Resize::Letterbox);
    cfg.pad_value = 9;
    let (out, t) = run(&rgb, 2, 4, &cfg);
    assert_eq!((t.pad_x, t.pad_y, t.scale_x), (1.0, 0.0, 1.0));
    assert_rows(
        &plane(&out, &cfg, 0),
        &[
            &[9.0, 1.0, 2.0, 9.0],
            &[9.0, 3.0, 4.0, 9.0],
            &[9.0, 5.0, 6.0, 9.0],
            &[9.0, 7.0, 8.0, 9.0],
        ],
    );
}

#[test]
fn letterbox_downscale_maps_back_to_frame() {
    // 8x4 into 4x4: s = 0.5, content 4x2 at rows 1..3; each sample averages a 2x2 block.
    let values: Vec<u8> = (0..32).map(|i| i * 4).collect();
    let rgb = gray_row(&values);
    let cfg = raw(4, 4, Resize::Letterbox);
    let (out, t) = run(&rgb, 8, 4, &cfg);
    let block = |bx: usize, by: usize| {
        let v = |x: usize, y: usize| f32::from(values[y * 8 + x]);
        let (x, y) = (2 * bx, 2 * by);
        (v(x, y) + v(x + 1, y) + v(x, y + 1) + v(x + 1, y + 1)) / 4.0
    };
    let p = plane(&out, &cfg, 0);
    assert_rows(&p[0..1], &[&[0.0; 4]]);
    for by in 0..2 {
        let want: Vec<f32> = (0..4).map(|bx| block(bx, by)).collect();
        assert_rows(&p[1 + by..2 + by], &[&want]);
    }
    assert_eq!((t.scale_x, t.scale_y, t.pad_y), (0.5, 0.5, 1.0));
    // Model (4, 3) is the content's bottom-right corner: frame (8, 4).
    assert_eq!((t.x_to_frame(4.0), t.y_to_frame(3.0)), (8.0, 4.0));
}

#[test]
fn normalisation_and_channel_order() {
    let rgb = [[10u8, 20, 30]];
    let cfg = PreprocessConfig {
        width: 2,
        height: 1,
        color_order: ColorOrder::Bgr,
        scale: 2.0,
        mean: [1.0, 2.0, 3.0],
        std: [2.0, 4.0, 8.0],
        resize: Resize::Letterbox,
        pad_value: 5,
    };
    let (out, t) = run(&rgb, 1, 1, &cfg);
    // Column 0 is the pixel, column 1 the padding; planes are B, G, R.
    assert_eq!(t.pad_x, 0.0);
    let want = [
        (30.0 * 2.0 - 1.0) / 2.0,
        (5.0 * 2.0 - 1.0) / 2.0,
        (20.0 * 2.0 - 2.0) / 4.0,
        (5.0 * 2.0 - 2.0) / 4.0,
        (10.0 * 2.0 - 3.0) / 8.0,
        (5.0 * 2.0 - 3.0) / 8.0,
    ];
    for (i, (a, b)) in out.iter().zip(want).enumerate() {
        assert_close(*a, b, 1e-6, &format!("element {i}"));
    }
}

#[test]
fn every_format_and_stride_gives_identical_tensors() {
    let (w, h) = (37, 23);
    let rgb: Vec<[u8; 3]> = (0..w * h)
        .map(|i| {
            let v = (i * 2_654_435_761usize) >> 7;
            [v as u8, (v >> 8) as u8, (v >> 16) as u8]
        })
        .collect();
    for resize in [Resize::Stretch, Resize::Letterbox] {
        for order in [ColorOrder::Rgb, ColorOrder::Bgr] {
            let mut cfg = PreprocessConfig::nanodet_416();
            (
                cfg.width,
                cfg.height,
                cfg.resize,
                cfg.color_order,
                cfg.pad_value,
            ) = (16, 12, resize, order, 114);
            let (reference, _) = run(&rgb, w, h, &cfg);
            for format in ALL_FORMATS {
                for extra in [0, 3, 64] {
                    let (data, stride) = pack(&rgb, w, format, extra);
                    let view = ImageView::new(&data, w, h, stride, format).unwrap();
                    let mut out = vec![0.0; cfg.tensor_len()];
                    preprocess(&view, &cfg, &mut out).unwrap();
                    assert_eq!(out, reference, "{format:?} +{extra} {resize:?} {order:?}");
                }
            }
        }
    }
}

#[test]
fn preprocessor_reuses_and_rebuilds_its_plan() {
    let cfg = raw(5, 4, Resize::Letterbox);
    let mut pre = Preprocessor::new(cfg.clone()).unwrap();
    let mut out = vec![0.0; cfg.tensor_len()];
    for (w, h) in [(7, 3), (7, 3), (3, 9), (7, 3)] {
        let rgb = gray_row(&(0..w * h).map(|i| (i * 7) as u8).collect::<Vec<_>>());
        let (fresh, t_fresh) = run(&rgb, w, h, &cfg);
        let (data, stride) = pack(&rgb, w, PixelFormat::Rgb, 0);
        let view = ImageView::new(&data, w, h, stride, PixelFormat::Rgb).unwrap();
        let t = pre.run(&view, &mut out).unwrap();
        assert_eq!((out.as_slice(), t), (fresh.as_slice(), t_fresh), "{w}x{h}");
    }
}

#[test]
fn inconsistent_frames_and_configs_are_typed_errors() {
    let data = vec![0u8; 4 * 3 * 2];
    let bad_frame = |r: detect::Result<ImageView<'_>>| matches!(r, Err(Error::BadFrame { .. }));
    assert!(bad_frame(ImageView::new(&data, 4, 2, 11, PixelFormat::Rgb)));
    assert!(bad_frame(ImageView::new(&data, 4, 3, 12, PixelFormat::Rgb)));
    assert!(bad_frame(ImageView::new(&data, 0, 2, 12, PixelFormat::Rgb)));
    assert!(bad_frame(ImageView::packed(&data, 4, 2, PixelFormat::Rgba)));
    // A view with public fields edited after construction is checked again.
    let mut view = ImageView::packed(&data, 4, 2, PixelFormat::Rgb).unwrap();
    view.height = 5;
    let cfg = raw(2, 2, Resize::Stretch);
    let mut out = vec![0.0; cfg.tensor_len()];
    assert!(matches!(
        preprocess(&view, &cfg, &mut out),
        Err(Error::BadFrame { .. })
    ));
    view.height = 2;
    let mut short = vec![0.0; cfg.tensor_len() - 1];
    assert!(matches!(
        preprocess(&view, &cfg, &mut short),
        Err(Error::BadConfig { .. })
    ));
    let mut zero_std = cfg.clone();
    zero_std.std[1] = 0.0;
    assert!(matches!(
        preprocess(&view, &zero_std, &mut out),
        Err(Error::BadConfig { .. })
    ));
    let mut empty = cfg.clone();
    empty.width = 0;
    assert!(matches!(
        Preprocessor::new(empty),
        Err(Error::BadConfig { .. })
    ));
    let msg = ImageView::new(&data, 4, 3, 12, PixelFormat::Rgb)
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("24 bytes") && msg.contains("needs 36"),
        "{msg}"
    );
}

fn config_from_json(c: &serde_json::Value) -> PreprocessConfig {
    let f = |k: &str| c[k].as_f64().unwrap() as f32;
    let arr = |k: &str| -> [f32; 3] {
        let v = c[k].as_array().unwrap();
        [0, 1, 2].map(|i| v[i].as_f64().unwrap() as f32)
    };
    PreprocessConfig {
        width: c["width"].as_u64().unwrap() as usize,
        height: c["height"].as_u64().unwrap() as usize,
        color_order: match c["color_order"].as_str().unwrap() {
            "BGR" => ColorOrder::Bgr,
            _ => ColorOrder::Rgb,
        },
        scale: f("scale"),
        mean: arr("mean"),
        std: arr("std"),
        resize: Resize::parse(c["resize"].as_str().unwrap()).unwrap(),
        pad_value: c["pad_value"].as_u64().unwrap() as u8,
    }
}

#[test]
fn matches_the_numpy_reference_on_real_photos() {
    let cases = common::json("preprocess_expected.json");
    let cases = cases.as_object().unwrap();
    assert!(cases.len() >= 4);
    for (name, case) in cases {
        let (rgb, w, h) = common::photo(case["photo"].as_str().unwrap());
        let cfg = config_from_json(&case["config"]);
        let view = ImageView::packed(&rgb, w, h, PixelFormat::Rgb).unwrap();
        let mut out = vec![0.0; cfg.tensor_len()];
        let t = preprocess(&view, &cfg, &mut out).unwrap();
        let tj: Vec<f32> = case["transform"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        for (a, b) in [t.scale_x, t.scale_y, t.pad_x, t.pad_y].iter().zip(&tj) {
            assert_close(*a, *b, 1e-6, &format!("{name} transform"));
        }
        let plane = cfg.width * cfg.height;
        common::assert_matches_case(name, &out, case, plane, 1e-5);
    }
}

#[test]
fn formats_that_are_not_packed_colour_are_refused_by_name() {
    let data = vec![0u8; 64];
    for format in PixelFormat::ALL {
        let r = ImageView::new(&data, 4, 4, 4, format);
        if ALL_FORMATS.contains(&format) {
            continue;
        }
        match r {
            Err(Error::BadFrame { reason }) => {
                assert!(reason.contains(format.as_str()), "{reason}")
            }
            other => panic!("{format}: expected BadFrame, got {other:?}"),
        }
        assert!(ImageView::packed(&data, 4, 4, format).is_err(), "{format}");
    }
}

#[test]
fn names_read_back_through_parse() {
    for order in [ColorOrder::Rgb, ColorOrder::Bgr] {
        assert_eq!(ColorOrder::parse(order.as_str()), Some(order));
    }
    for engine in [detect::Engine::NanoDet, detect::Engine::RtDetr] {
        assert_eq!(detect::Engine::parse(engine.as_str()), Some(engine));
    }
}
