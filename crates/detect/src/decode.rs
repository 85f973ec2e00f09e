//! Decoders: raw detector outputs become [`Detection`]s in frame pixels. Pure functions, no
//! ONNX Runtime, so they are tested on hand-built outputs and reused by any engine.
//!
//! Shared rules: a candidate is kept when `score > score_threshold` (strictly); boxes are
//! mapped to the frame through a [`Transform`], clipped to `[0, w] x [0, h]`, and dropped when
//! empty (`x2 <= x1` or `y2 <= y1`, NaN included); results are sorted by score, highest first
//! (ties keep the model's order).

use crate::error::{Error, Result};
use crate::preprocess::Transform;

/// One detected object, in frame pixels (`x1 <= x2`, `y1 <= y2`, inside the frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// Class index in the model's label list.
    pub class_id: u32,
    /// Confidence in 0..1.
    pub score: f32,
    /// Left edge.
    pub x1: f32,
    /// Top edge.
    pub y1: f32,
    /// Right edge.
    pub x2: f32,
    /// Bottom edge.
    pub y2: f32,
}

impl Detection {
    /// Box area (0 for an empty box).
    pub fn area(&self) -> f32 {
        (self.x2 - self.x1).max(0.0) * (self.y2 - self.y1).max(0.0)
    }

    /// Intersection over union with `other` (0 when both are empty).
    pub fn iou(&self, other: &Detection) -> f32 {
        let iw = (self.x2.min(other.x2) - self.x1.max(other.x1)).max(0.0);
        let ih = (self.y2.min(other.y2) - self.y1.max(other.y1)).max(0.0);
        let inter = iw * ih;
        let union = self.area() + other.area() - inter;
        if union > 0.0 {
            inter / union
        } else {
            0.0
        }
    }
}

/// Maps a model-space box to the frame, clips it, and drops it if empty.
fn to_frame(
    class_id: u32,
    score: f32,
    b: [f32; 4],
    t: &Transform,
    frame: (usize, usize),
) -> Option<Detection> {
    let (fw, fh) = (frame.0 as f32, frame.1 as f32);
    let d = Detection {
        class_id,
        score,
        x1: t.x_to_frame(b[0]).clamp(0.0, fw),
        y1: t.y_to_frame(b[1]).clamp(0.0, fh),
        x2: t.x_to_frame(b[2]).clamp(0.0, fw),
        y2: t.y_to_frame(b[3]).clamp(0.0, fh),
    };
    (d.x2 > d.x1 && d.y2 > d.y1).then_some(d)
}

fn sort_by_score(dets: &mut [Detection]) {
    // Stable: equal scores keep the model's order, so results are deterministic.
    dets.sort_by(|a, b| b.score.total_cmp(&a.score));
}

/// Greedy per-class non-maximum suppression: within each class, a box is dropped when its IoU
/// with a higher-scoring kept box is greater than `iou_threshold`. Returns the kept boxes
/// sorted by score, highest first.
pub fn nms_per_class(mut dets: Vec<Detection>, iou_threshold: f32) -> Vec<Detection> {
    sort_by_score(&mut dets);
    let mut kept: Vec<Detection> = Vec::with_capacity(dets.len().min(256));
    for d in dets {
        let suppressed = kept
            .iter()
            .any(|k| k.class_id == d.class_id && k.iou(&d) > iou_threshold);
        if !suppressed {
            kept.push(d);
        }
    }
    kept
}

/// The step every decoder ends with, on candidates in model pixels (`(class, score, x1, y1,
/// x2, y2)`; a device engine's decoder hands its candidates here too): a candidate is kept
/// when `score > score_threshold` and its class is not negative, mapped to the frame through
/// `transform`, clipped to `frame` (w, h) and dropped when empty; then per-class NMS with
/// `nms_iou` ([`nms_per_class`]) or, without, sorted by score (stable).
pub fn finish_candidates(
    candidates: impl IntoIterator<Item = (i64, f32, [f32; 4])>,
    score_threshold: f32,
    transform: &Transform,
    frame: (usize, usize),
    nms_iou: Option<f32>,
) -> Vec<Detection> {
    let mut dets: Vec<Detection> = candidates
        .into_iter()
        .filter(|&(_, score, _)| score > score_threshold)
        .filter_map(|(class, score, b)| {
            let class_id = u32::try_from(class).ok()?;
            to_frame(class_id, score, b, transform, frame)
        })
        .collect();
    match nms_iou {
        Some(iou) => nms_per_class(dets, iou),
        None => {
            sort_by_score(&mut dets);
            dets
        }
    }
}

/// Shape parameters and thresholds of a NanoDet head.
#[derive(Clone, Debug, PartialEq)]
pub struct NanoDetParams {
    /// Model input width in pixels.
    pub input_width: usize,
    /// Model input height in pixels.
    pub input_height: usize,
    /// Feature strides, one per output level (NanoDet: 8, 16, 32).
    pub strides: Vec<usize>,
    /// Number of classes (columns of a score output).
    pub num_classes: usize,
    /// Distribution focal loss bins per side minus one (NanoDet: 10, so 11 bins).
    pub reg_max: usize,
    /// Candidates need a class score above this.
    pub score_threshold: f32,
    /// Per-class NMS IoU threshold.
    pub nms_iou: f32,
}

impl NanoDetParams {
    /// NanoDet-g COCO at 416x416 with the thresholds that gave clean results (0.35, 0.5).
    pub fn coco_416() -> Self {
        NanoDetParams {
            input_width: 416,
            input_height: 416,
            strides: vec![8, 16, 32],
            num_classes: 80,
            reg_max: 10,
            score_threshold: 0.35,
            nms_iou: 0.5,
        }
    }

    /// Grid `(cols, rows)` of one stride: `ceil(W / s) x ceil(H / s)`.
    pub fn grid(&self, stride: usize) -> (usize, usize) {
        (
            self.input_width.div_ceil(stride),
            self.input_height.div_ceil(stride),
        )
    }

    /// Points per stride, in stride order (2704, 676, 169 for 416 input).
    pub fn points(&self) -> Vec<usize> {
        self.strides
            .iter()
            .map(|&s| {
                let (c, r) = self.grid(s);
                c * r
            })
            .collect()
    }

    /// Columns of a box-regression output: `4 * (reg_max + 1)`.
    pub fn box_columns(&self) -> usize {
        4 * (self.reg_max + 1)
    }
}

/// Per-stride score slices and box slices, in stride order.
pub type NanoDetLevels<'a> = (Vec<&'a [f32]>, Vec<&'a [f32]>);

/// Sorts a NanoDet model's outputs into per-stride scores and boxes by SHAPE (output names and
/// order carry no meaning): see [`match_nanodet_shapes`].
///
/// # Errors
/// [`Error::ModelMismatch`] as [`match_nanodet_shapes`].
pub fn match_nanodet_outputs<'a>(
    outputs: &[(&[i64], &'a [f32])],
    params: &NanoDetParams,
) -> Result<NanoDetLevels<'a>> {
    let shapes: Vec<&[i64]> = outputs.iter().map(|&(s, _)| s).collect();
    let levels = match_nanodet_shapes(&shapes, params)?;
    Ok(levels
        .iter()
        .map(|&(sc, bx)| (outputs[sc].1, outputs[bx].1))
        .unzip())
}

/// Which outputs of a NanoDet model are each stride's scores and boxes, as `(score index, box
/// index)` in stride order, told by SHAPE alone: `[1, n, num_classes]` is a score output and
/// `[1, n, 4 * (reg_max + 1)]` a box output of the stride whose grid has `n` points. Outputs
/// of any other shape are ignored. One rule for every engine (a device engine's decoder asks
/// it with its tensors' shapes).
///
/// # Errors
/// [`Error::ModelMismatch`] when a stride lacks its score or box output (or has two), naming
/// the shapes expected and found.
pub fn match_nanodet_shapes(
    shapes: &[&[i64]],
    params: &NanoDetParams,
) -> Result<Vec<(usize, usize)>> {
    let points = params.points();
    let box_cols = params.box_columns();
    let mut scores: Vec<Option<usize>> = vec![None; points.len()];
    let mut boxes: Vec<Option<usize>> = vec![None; points.len()];
    let mut duplicate = false;
    for (i, &shape) in shapes.iter().enumerate() {
        let [1, n, cols] = *shape else {
            continue;
        };
        let Some(level) = points.iter().position(|&p| i64::try_from(p) == Ok(n)) else {
            continue;
        };
        let slot = if i64::try_from(params.num_classes) == Ok(cols) {
            &mut scores[level]
        } else if i64::try_from(box_cols) == Ok(cols) {
            &mut boxes[level]
        } else {
            continue;
        };
        duplicate |= slot.replace(i).is_some();
    }
    let scores: Option<Vec<_>> = scores.into_iter().collect();
    let boxes: Option<Vec<_>> = boxes.into_iter().collect();
    match (scores, boxes, duplicate) {
        (Some(s), Some(b), false) => Ok(s.into_iter().zip(b).collect()),
        _ => Err(Error::ModelMismatch {
            expected: nanodet_expected(params),
            found: format!("outputs of shapes {shapes:?}"),
        }),
    }
}

/// What a NanoDet model must look like, in words (for [`Error::ModelMismatch`]).
pub fn nanodet_expected(p: &NanoDetParams) -> String {
    format!(
        "NanoDet: one float32 input [1, 3, {}, {}] and {} float32 outputs [1, n, {}] (scores) \
         and [1, n, {}] (boxes) with n in {:?}",
        p.input_height,
        p.input_width,
        2 * p.strides.len(),
        p.num_classes,
        p.box_columns(),
        p.points()
    )
}

/// Decodes a NanoDet head (generalised focal loss / DFL box regression).
///
/// `scores[i]` is the `[n_i, num_classes]` row-major score output of stride `params.strides[i]`
/// (already sigmoid), `boxes[i]` its `[n_i, 4 * (reg_max + 1)]` regression output; point `k`
/// of a level sits at `col = k % cols`, `row = k / cols`, centre
/// `((col + 0.5) * stride, (row + 0.5) * stride)` in model pixels.
///
/// Per point: the best class (argmax) is a candidate when its score is above the threshold;
/// each of the four sides (left, top, right, bottom) is a softmax over its `reg_max + 1` bins,
/// whose expectation `sum(p_i * i)` times the stride is the distance from the centre to that
/// edge. Boxes go to frame pixels through `transform`, are clipped to `frame` (w, h), and
/// pass per-class NMS ([`nms_per_class`], IoU in frame pixels).
///
/// # Errors
/// [`Error::BadOutput`] when the number of levels or a level's length disagrees with `params`.
pub fn decode_nanodet(
    scores: &[&[f32]],
    boxes: &[&[f32]],
    params: &NanoDetParams,
    transform: &Transform,
    frame: (usize, usize),
) -> Result<Vec<Detection>> {
    let levels = params.strides.len();
    if scores.len() != levels || boxes.len() != levels {
        return Err(Error::BadOutput {
            reason: format!(
                "{} strides but {} score and {} box outputs",
                levels,
                scores.len(),
                boxes.len()
            ),
        });
    }
    if params.num_classes == 0 {
        return Err(Error::BadOutput {
            reason: "num_classes is 0".into(),
        });
    }
    let bins = params.reg_max + 1;
    let box_cols = params.box_columns();
    let mut candidates = Vec::new();
    let mut probs = vec![0.0f32; bins];
    for ((&stride, &sc), &bx) in params.strides.iter().zip(scores).zip(boxes) {
        let (cols, rows) = params.grid(stride);
        let n = cols * rows;
        if sc.len() != n * params.num_classes || bx.len() != n * box_cols {
            return Err(Error::BadOutput {
                reason: format!(
                    "stride {stride}: expected {n}x{} scores and {n}x{box_cols} boxes, \
                     got {} and {} values",
                    params.num_classes,
                    sc.len(),
                    bx.len()
                ),
            });
        }
        for (k, (row_scores, row_box)) in sc
            .chunks_exact(params.num_classes)
            .zip(bx.chunks_exact(box_cols))
            .enumerate()
        {
            let (mut best, mut best_score) = (0usize, f32::NEG_INFINITY);
            for (c, &s) in row_scores.iter().enumerate() {
                if s > best_score {
                    (best, best_score) = (c, s);
                }
            }
            if best_score <= params.score_threshold {
                continue;
            }
            let cx = ((k % cols) as f32 + 0.5) * stride as f32;
            let cy = ((k / cols) as f32 + 0.5) * stride as f32;
            let mut dist = [0.0f32; 4];
            for (side, logits) in row_box.chunks_exact(bins).enumerate() {
                dist[side] = dfl_expectation(logits, &mut probs) * stride as f32;
            }
            let model_box = [cx - dist[0], cy - dist[1], cx + dist[2], cy + dist[3]];
            candidates.push((best as i64, best_score, model_box));
        }
    }
    Ok(finish_candidates(
        candidates,
        params.score_threshold,
        transform,
        frame,
        Some(params.nms_iou),
    ))
}

/// Softmax over `logits` (numerically stable), then the expectation of the bin index.
#[inline]
fn dfl_expectation(logits: &[f32], probs: &mut [f32]) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for (p, &l) in probs.iter_mut().zip(logits) {
        *p = (l - max).exp();
        sum += *p;
    }
    let weighted: f32 = probs.iter().enumerate().map(|(i, &p)| p * i as f32).sum();
    weighted / sum
}

/// Decodes the official RT-DETR / D-FINE deploy outputs of one image: `labels [Q]` (int64),
/// `boxes [Q, 4]` xyxy in the pixel space of the `orig_target_sizes` that was fed, `scores [Q]`
/// (sigmoid, already top-k). No NMS (the model's set prediction needs none).
///
/// `transform` maps that pixel space to the frame: [`Transform::identity`] when
/// `orig_target_sizes` was the frame's own (w, h), the letterbox transform when it was the
/// model input size. Negative labels are dropped.
///
/// # Errors
/// [`Error::BadOutput`] when the three lengths disagree.
pub fn decode_rtdetr(
    labels: &[i64],
    boxes: &[f32],
    scores: &[f32],
    score_threshold: f32,
    transform: &Transform,
    frame: (usize, usize),
) -> Result<Vec<Detection>> {
    let q = labels.len();
    if scores.len() != q || boxes.len() != 4 * q {
        return Err(Error::BadOutput {
            reason: format!(
                "RT-DETR outputs disagree: {q} labels, {} scores, {} box values (expected {})",
                scores.len(),
                boxes.len(),
                4 * q
            ),
        });
    }
    let candidates = labels
        .iter()
        .zip(scores)
        .zip(boxes.chunks_exact(4))
        .map(|((&label, &s), b)| (label, s, [b[0], b[1], b[2], b[3]]));
    Ok(finish_candidates(
        candidates,
        score_threshold,
        transform,
        frame,
        None,
    ))
}
