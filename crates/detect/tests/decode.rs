//! Decoders on hand-built outputs.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::assert_close;
use detect::{
    decode_nanodet, decode_rtdetr, nms_per_class, Detection, Error, NanoDetParams, Transform,
};

/// A 32x32 input with 3 classes: grids 4x4 (stride 8), 2x2 (16), 1x1 (32).
fn tiny_params() -> NanoDetParams {
    NanoDetParams {
        input_width: 32,
        input_height: 32,
        strides: vec![8, 16, 32],
        num_classes: 3,
        reg_max: 10,
        score_threshold: 0.35,
        nms_iou: 0.5,
    }
}

/// Empty (all-zero score, flat-logit) outputs for `params`.
fn empty_outputs(p: &NanoDetParams) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let points = p.points();
    (
        points
            .iter()
            .map(|n| vec![0.0; n * p.num_classes])
            .collect(),
        points
            .iter()
            .map(|n| vec![0.0; n * p.box_columns()])
            .collect(),
    )
}

/// Sets point `k` of `level` to class `class` with `score`, and its four sides' logits so the
/// DFL expectations are `bins` (a fractional bin spreads over its two neighbours).
fn put(
    scores: &mut [Vec<f32>],
    boxes: &mut [Vec<f32>],
    p: &NanoDetParams,
    (level, k): (usize, usize),
    (class, score): (usize, f32),
    bins: [f32; 4],
) {
    scores[level][k * p.num_classes + class] = score;
    let nb = p.reg_max + 1;
    let row = &mut boxes[level][k * p.box_columns()..(k + 1) * p.box_columns()];
    for (side, &b) in bins.iter().enumerate() {
        let logits = &mut row[side * nb..(side + 1) * nb];
        logits.fill(-50.0);
        let (lo, frac) = (b.floor() as usize, b.fract());
        if frac == 0.0 {
            logits[lo] = 50.0;
        } else {
            // Equal logits on both neighbours: expectation lo + 0.5.
            assert_eq!(frac, 0.5);
            logits[lo] = 50.0;
            logits[lo + 1] = 50.0;
        }
    }
}

fn slices(v: &[Vec<f32>]) -> Vec<&[f32]> {
    v.iter().map(Vec::as_slice).collect()
}

/// A model-to-frame transform: scales, then pads.
fn transform(scale_x: f32, scale_y: f32, pad_x: f32, pad_y: f32) -> Transform {
    Transform {
        scale_x,
        scale_y,
        pad_x,
        pad_y,
    }
}

/// `decode_nanodet` of whole outputs, which must succeed.
fn nanodet(
    s: &[Vec<f32>],
    b: &[Vec<f32>],
    p: &NanoDetParams,
    t: &Transform,
    frame: (usize, usize),
) -> Vec<Detection> {
    decode_nanodet(&slices(s), &slices(b), p, t, frame).unwrap()
}

#[test]
fn a_known_box_decodes_to_the_right_pixels() {
    let p = tiny_params();
    let (mut s, mut b) = empty_outputs(&p);
    // Stride 8, point 5 = col 1, row 1: centre (12, 12). Distances 1, 1, 2, 1.5 bins x 8 px.
    put(&mut s, &mut b, &p, (0, 5), (2, 0.9), [1.0, 1.0, 2.0, 1.5]);
    // Model box (4, 4, 28, 24). The frame is 64x32 stretched to 32x32: x scales by 2.
    let t = transform(0.5, 1.0, 0.0, 0.0);
    let dets = nanodet(&s, &b, &p, &t, (64, 32));
    assert_eq!(dets.len(), 1);
    let d = dets[0];
    assert_eq!((d.class_id, d.score), (2, 0.9));
    for (got, want, what) in [
        (d.x1, 8.0, "x1"),
        (d.y1, 4.0, "y1"),
        (d.x2, 56.0, "x2"),
        (d.y2, 24.0, "y2"),
    ] {
        assert_close(got, want, 1e-3, what);
    }
}

#[test]
fn points_map_row_major_per_stride_and_through_letterbox() {
    let p = tiny_params();
    let (mut s, mut b) = empty_outputs(&p);
    // Stride 16, point 1 = col 1, row 0: centre (24, 8); stride 32 point 0: centre (16, 16).
    put(&mut s, &mut b, &p, (1, 1), (0, 0.8), [0.5, 0.5, 0.5, 0.5]);
    put(&mut s, &mut b, &p, (2, 0), (1, 0.7), [0.0, 0.0, 0.0, 0.0]);
    // The second box is empty (all distances 0): dropped. Letterbox: content starts at y = 4.
    let t = transform(0.5, 0.5, 0.0, 4.0);
    let dets = nanodet(&s, &b, &p, &t, (64, 48));
    assert_eq!(dets.len(), 1);
    let d = dets[0];
    // Model box (16, 0, 32, 16) -> frame ((16)/0.5, (0-4)/0.5 clipped to 0, 64, 24).
    assert_eq!(d.class_id, 0);
    for (got, want) in [(d.x1, 32.0), (d.y1, 0.0), (d.x2, 64.0), (d.y2, 24.0)] {
        assert_close(got, want, 1e-3, "box");
    }
}

#[test]
fn nms_removes_a_duplicate_and_keeps_other_classes() {
    let p = tiny_params();
    let (mut s, mut b) = empty_outputs(&p);
    // Class 1: (4, 4, 20, 20) at 0.9 and (4, 4, 20, 24) at 0.6 (IoU 0.8); class 2:
    // (4, 4, 20, 20) at 0.5, from three neighbouring points.
    put(&mut s, &mut b, &p, (0, 5), (1, 0.9), [1.0, 1.0, 1.0, 1.0]);
    put(&mut s, &mut b, &p, (0, 6), (1, 0.6), [2.0, 1.0, 0.0, 1.5]);
    put(&mut s, &mut b, &p, (0, 9), (2, 0.5), [1.0, 2.0, 1.0, 0.0]);
    let dets = nanodet(&s, &b, &p, &Transform::identity(), (32, 32));
    let classes: Vec<(u32, f32)> = dets.iter().map(|d| (d.class_id, d.score)).collect();
    assert_eq!(classes, vec![(1, 0.9), (2, 0.5)]);
    // An IoU threshold above 0.8 keeps the duplicate.
    let mut loose = p.clone();
    loose.nms_iou = 0.99;
    let dets = nanodet(&s, &b, &loose, &Transform::identity(), (32, 32));
    assert_eq!(dets.len(), 3);
}

#[test]
fn threshold_is_strict_and_argmax_picks_the_class() {
    let p = tiny_params();
    let (mut s, mut b) = empty_outputs(&p);
    put(&mut s, &mut b, &p, (0, 0), (0, 0.35), [1.0; 4]); // == threshold: dropped
    put(&mut s, &mut b, &p, (0, 15), (1, 0.4), [1.0; 4]);
    s[0][15 * 3 + 2] = 0.6; // a better class at the same point
    let dets = nanodet(&s, &b, &p, &Transform::identity(), (32, 32));
    assert_eq!(dets.len(), 1);
    assert_eq!((dets[0].class_id, dets[0].score), (2, 0.6));
}

#[test]
fn wrong_output_lengths_are_typed_errors() {
    let p = tiny_params();
    let (s, b) = empty_outputs(&p);
    let t = Transform::identity();
    let short = &s[0][..s[0].len() - 1];
    let bad = [short, &s[1], &s[2]];
    assert!(matches!(
        decode_nanodet(&bad, &slices(&b), &p, &t, (32, 32)),
        Err(Error::BadOutput { .. })
    ));
    assert!(matches!(
        decode_nanodet(&slices(&s)[..2], &slices(&b), &p, &t, (32, 32)),
        Err(Error::BadOutput { .. })
    ));
    assert!(matches!(
        decode_rtdetr(&[1, 2], &[0.0; 4], &[0.9, 0.9], 0.5, &t, (10, 10)),
        Err(Error::BadOutput { .. })
    ));
}

#[test]
fn coco_416_grid() {
    let p = NanoDetParams::coco_416();
    assert_eq!(p.points(), vec![2704, 676, 169]);
    assert_eq!(p.box_columns(), 44);
}

#[test]
fn rtdetr_filters_clips_and_sorts() {
    let labels = [3, 7, 1, -1, 5, 2];
    #[rustfmt::skip]
    let boxes = [
        10.0, 20.0, 30.0, 40.0,    // kept
        -5.0, -5.0, 700.0, 500.0,  // clipped to the 640x480 frame
        1.0, 1.0, 2.0, 2.0,        // below threshold
        1.0, 1.0, 50.0, 50.0,      // negative label: dropped
        100.0, 100.0, 100.0, 150.0, // zero width: dropped
        650.0, 10.0, 700.0, 20.0,  // entirely outside: empty after clipping
    ];
    let scores = [0.6, 0.9, 0.2, 0.99, 0.8, 0.95];
    let dets = decode_rtdetr(
        &labels,
        &boxes,
        &scores,
        0.5,
        &Transform::identity(),
        (640, 480),
    )
    .unwrap();
    let want = [
        Detection {
            class_id: 7,
            score: 0.9,
            x1: 0.0,
            y1: 0.0,
            x2: 640.0,
            y2: 480.0,
        },
        Detection {
            class_id: 3,
            score: 0.6,
            x1: 10.0,
            y1: 20.0,
            x2: 30.0,
            y2: 40.0,
        },
    ];
    assert_eq!(dets, want);
}

#[test]
fn rtdetr_boxes_in_model_pixels_map_through_the_transform() {
    // orig_target_sizes was the 640x640 model input; the 1280x720 frame was letterboxed.
    let t = transform(0.5, 0.5, 0.0, 140.0);
    let dets = decode_rtdetr(
        &[0],
        &[100.0, 140.0, 200.0, 240.0],
        &[0.7],
        0.5,
        &t,
        (1280, 720),
    )
    .unwrap();
    assert_eq!(
        (dets[0].x1, dets[0].y1, dets[0].x2, dets[0].y2),
        (200.0, 0.0, 400.0, 200.0)
    );
}

#[test]
fn nms_helper_is_per_class_and_ordered() {
    let d = |class_id, score, x1| Detection {
        class_id,
        score,
        x1,
        y1: 0.0,
        x2: x1 + 10.0,
        y2: 10.0,
    };
    let kept = nms_per_class(
        vec![
            d(0, 0.5, 1.0),
            d(0, 0.9, 0.0),
            d(1, 0.7, 0.0),
            d(0, 0.8, 50.0),
        ],
        0.5,
    );
    let got: Vec<(u32, f32)> = kept.iter().map(|k| (k.class_id, k.score)).collect();
    assert_eq!(got, vec![(0, 0.9), (0, 0.8), (1, 0.7)]);
    assert_close(
        d(0, 1.0, 0.0).iou(&d(0, 1.0, 5.0)),
        50.0 / 150.0,
        1e-6,
        "iou",
    );
}

#[test]
fn outputs_are_matched_by_shape_not_order() {
    let p = tiny_params();
    let (s, b) = empty_outputs(&p);
    let shapes: Vec<[i64; 3]> = p
        .points()
        .iter()
        .flat_map(|&n| [[1, n as i64, 3], [1, n as i64, 44]])
        .collect();
    // Shuffled: boxes of stride 32, scores of 8, an unrelated output, ...
    let outputs: Vec<(&[i64], &[f32])> = vec![
        (&shapes[5], &b[2]),
        (&shapes[0], &s[0]),
        (&[1, 7], &[0.0; 7]),
        (&shapes[3], &b[1]),
        (&shapes[2], &s[1]),
        (&shapes[1], &b[0]),
        (&shapes[4], &s[2]),
    ];
    let (scores, boxes) = detect::match_nanodet_outputs(&outputs, &p).unwrap();
    for level in 0..3 {
        assert!(
            std::ptr::eq(scores[level], s[level].as_slice()),
            "scores {level}"
        );
        assert!(
            std::ptr::eq(boxes[level], b[level].as_slice()),
            "boxes {level}"
        );
    }
    // A missing level, or two outputs for one, is a mismatch that lists what was found.
    let err = detect::match_nanodet_outputs(&outputs[..4], &p).unwrap_err();
    assert!(
        matches!(&err, Error::ModelMismatch { found, .. } if found.contains("[1, 7]")),
        "{err}"
    );
    let mut twice = outputs.clone();
    twice.push((&shapes[0], &s[0]));
    assert!(matches!(
        detect::match_nanodet_outputs(&twice, &p),
        Err(Error::ModelMismatch { .. })
    ));
}

#[test]
fn the_shapes_alone_say_which_output_is_which() {
    let p = tiny_params();
    let n: Vec<i64> = p.points().iter().map(|&n| n as i64).collect();
    let shapes: Vec<&[i64]> = vec![
        &[1, 1, 44],
        &[1, 16, 3],
        &[1, 7],
        &[1, 4, 44],
        &[1, 4, 3],
        &[1, 16, 44],
        &[1, 1, 3],
    ];
    assert_eq!(n, vec![16, 4, 1]);
    let levels = detect::match_nanodet_shapes(&shapes, &p).unwrap();
    assert_eq!(levels, vec![(1, 5), (4, 3), (6, 0)]);
    assert!(matches!(
        detect::match_nanodet_shapes(&shapes[..3], &p),
        Err(Error::ModelMismatch { .. })
    ));
}

#[test]
fn finishing_candidates_is_the_decoders_last_step() {
    let t = transform(2.0, 2.0, 0.0, 0.0);
    let cands = vec![
        (0, 0.9, [0.0, 0.0, 10.0, 10.0]),
        (0, 0.8, [1.0, 1.0, 10.0, 10.0]), // overlaps the first: suppressed with NMS
        (1, 0.5, [0.0, 0.0, 10.0, 10.0]), // another class: kept
        (-1, 0.99, [0.0, 0.0, 4.0, 4.0]), // a negative class: dropped
        (2, 0.3, [0.0, 0.0, 4.0, 4.0]),   // at the threshold: dropped (strict)
        (2, 0.7, [30.0, 30.0, 40.0, 40.0]), // outside the 10x10 frame once mapped: empty
    ];
    let with = detect::finish_candidates(cands.clone(), 0.3, &t, (10, 10), Some(0.5));
    let got: Vec<(u32, f32)> = with.iter().map(|d| (d.class_id, d.score)).collect();
    assert_eq!(got, vec![(0, 0.9), (1, 0.5)]);
    assert_close(with[0].x2, 5.0, 1e-6, "mapped to the frame");
    let without = detect::finish_candidates(cands, 0.3, &t, (10, 10), None);
    let got: Vec<(u32, f32)> = without.iter().map(|d| (d.class_id, d.score)).collect();
    assert_eq!(got, vec![(0, 0.9), (0, 0.8), (1, 0.5)]);
}
