//! Unit tests of the private resize paths (the public behaviour is tested in `tests/preprocess.rs`).
use super::*;

#[test]
fn taps_identity_and_halving() {
    // Same size: every output pixel sits exactly on its source pixel.
    for (d, t) in taps(4, 4).iter().enumerate() {
        assert_eq!((t.i0, t.f), (d, 0.0));
    }
    // 4 -> 2: centres at 0.5 and 2.5.
    let t = taps(4, 2);
    assert_eq!((t[0].i0, t[0].i1, t[0].f), (0, 1, 0.5));
    assert_eq!((t[1].i0, t[1].i1, t[1].f), (2, 3, 0.5));
    // 2 -> 4: clamped at both edges.
    let t = taps(2, 4);
    assert_eq!((t[0].i0, t[0].f), (0, 0.0));
    assert_eq!((t[1].i0, t[1].f), (0, 0.25));
    assert_eq!((t[2].i0, t[2].f), (0, 0.75));
    assert_eq!((t[3].i0, t[3].i1, t[3].f), (1, 1, 0.0));
}

#[test]
fn avx2_and_baseline_paths_are_bit_identical() {
    let (w, h) = (53, 31);
    let data: Vec<u8> = (0..w * h * 4).map(|i| (i * 7919 % 253) as u8).collect();
    for (format, resize) in [
        (PixelFormat::Rgb, Resize::Stretch),
        (PixelFormat::Bgrx, Resize::Letterbox),
    ] {
        let bpp = format.channels().unwrap();
        let view = ImageView::packed(&data[..w * h * bpp], w, h, format).unwrap();
        let mut cfg = PreprocessConfig::nanodet_416();
        (cfg.width, cfg.height, cfg.resize) = (40, 24, resize);
        let plan = Plan::new(&view, &cfg).unwrap();
        let mut row = vec![0.0; (w + 1) * bpp];
        let (mut a, mut b) = (vec![0.0; cfg.tensor_len()], vec![1.0; cfg.tensor_len()]);
        if bpp == 3 {
            dispatch::<3>(&view, &plan, &cfg, &mut row, &mut a);
            resize_normalize::<3>(&view, &plan, &cfg, &mut row, &mut b);
        } else {
            dispatch::<4>(&view, &plan, &cfg, &mut row, &mut a);
            resize_normalize::<4>(&view, &plan, &cfg, &mut row, &mut b);
        }
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}

#[test]
fn letterbox_content_box() {
    let mut cfg = PreprocessConfig::nanodet_416();
    cfg.resize = Resize::Letterbox;
    let cb = ContentBox::new(1280, 720, &cfg);
    assert_eq!(
        cb,
        ContentBox {
            x: 0,
            y: 91,
            w: 416,
            h: 234
        }
    );
    let cb = ContentBox::new(100, 400, &cfg);
    assert_eq!(
        cb,
        ContentBox {
            x: 156,
            y: 0,
            w: 104,
            h: 416
        }
    );
}
