//! Python face of `crates/detect`'s decoders: raw model outputs (numpy) → detections in frame
//! pixels, and the shared parts a device decoder calls (the NanoDet outputs' match by shape and
//! the head's defaults; the last step on candidates). Conversion and error mapping only.
//!
//! Registered into `openral._native` by [`register`]: `decode_nanodet`, `decode_rtdetr`,
//! `nanodet_levels`, `finish_candidates`.

use ::detect as det;
use numpy::PyUntypedArrayMethods;
use pyo3::prelude::*;

use crate::detect::{flat, py_detections, slice_of, transform_from, PyDetection};
use crate::errors::{detect as to_py, detector_bad_argument as bad_argument};

/// A NanoDet head as the Python signatures give it: what is not given is
/// `detect::NanoDetParams::coco_416`'s.
struct NanoDetArgs {
    input_w: usize,
    input_h: usize,
    num_classes: Option<usize>,
    reg_max: Option<usize>,
    strides: Option<Vec<usize>>,
    score_threshold: Option<f32>,
    nms_iou: Option<f32>,
}

impl NanoDetArgs {
    fn params(self) -> det::NanoDetParams {
        let d = det::NanoDetParams::coco_416();
        det::NanoDetParams {
            input_width: self.input_w,
            input_height: self.input_h,
            strides: self.strides.unwrap_or(d.strides),
            num_classes: self.num_classes.unwrap_or(d.num_classes),
            reg_max: self.reg_max.unwrap_or(d.reg_max),
            score_threshold: self.score_threshold.unwrap_or(d.score_threshold),
            nms_iou: self.nms_iou.unwrap_or(d.nms_iou),
        }
    }
}

/// A NanoDet head's levels for a device decoder, told by the shapes of the model's outputs
/// (any order) as the CPU decoder tells them: `(levels, reg_max, score_threshold, nms_iou)`,
/// `levels` being `[(stride, cols, rows, score_index, box_index), ...]` in stride order; what
/// is not given is `detect::NanoDetParams::coco_416`'s.
#[pyfunction]
#[pyo3(signature = (shapes, input_w, input_h, num_classes=None, reg_max=None, strides=None, score_threshold=None, nms_iou=None))]
#[allow(clippy::too_many_arguments)] // mirrors the Python signature
#[allow(clippy::type_complexity)] // a plain tuple is what Python reads
fn nanodet_levels(
    shapes: Vec<Vec<i64>>,
    input_w: usize,
    input_h: usize,
    num_classes: Option<usize>,
    reg_max: Option<usize>,
    strides: Option<Vec<usize>>,
    score_threshold: Option<f32>,
    nms_iou: Option<f32>,
) -> PyResult<(Vec<(usize, usize, usize, usize, usize)>, usize, f32, f32)> {
    crate::errors::guard(|| {
        let params = NanoDetArgs {
            input_w,
            input_h,
            num_classes,
            reg_max,
            strides,
            score_threshold,
            nms_iou,
        }
        .params();
        let refs: Vec<&[i64]> = shapes.iter().map(Vec::as_slice).collect();
        let matched = det::match_nanodet_shapes(&refs, &params).map_err(to_py)?;
        let levels = params
            .strides
            .iter()
            .zip(matched)
            .map(|(&s, (sc, bx))| {
                let (cols, rows) = params.grid(s);
                (s, cols, rows, sc, bx)
            })
            .collect();
        Ok((
            levels,
            params.reg_max,
            params.score_threshold,
            params.nms_iou,
        ))
    })
}

/// Candidates in model pixels (float32 `[n, 6]`: class, score, x1, y1, x2, y2; a device
/// decoder's, copied to the host) → detections in frame pixels, the step every decoder ends
/// with (`detect::finish_candidates`): score above `score_threshold`, class not negative,
/// mapped through `transform` (default identity), clipped, empty boxes dropped, per-class NMS
/// with `nms_iou` or, without, sorted by score.
#[pyfunction]
#[pyo3(signature = (candidates, score_threshold, frame_w, frame_h, transform=None, nms_iou=None))]
fn finish_candidates(
    py: Python<'_>,
    candidates: &Bound<'_, PyAny>,
    score_threshold: f32,
    frame_w: usize,
    frame_h: usize,
    transform: Option<(f32, f32, f32, f32)>,
    nms_iou: Option<f32>,
) -> PyResult<Vec<PyDetection>> {
    crate::errors::guard(|| {
        let arr = flat::<f32>("candidates", candidates)?;
        let rows = slice_of("candidates", &arr)?;
        if rows.len() % 6 != 0 {
            return Err(bad_argument(format!(
                "candidates must be [n, 6] (class, score, x1, y1, x2, y2), got {} values",
                rows.len()
            )));
        }
        let t = transform_from(transform);
        let dets = py.detach(|| {
            let cands = rows
                .chunks_exact(6)
                .map(|r| (r[0] as i64, r[1], [r[2], r[3], r[4], r[5]]));
            det::finish_candidates(cands, score_threshold, &t, (frame_w, frame_h), nms_iou)
        });
        Ok(py_detections(&dets))
    })
}

/// NanoDet outputs (float32 arrays, any order: matched by shape) → detections in frame pixels.
/// Head parameters not given are `detect::NanoDetParams::coco_416`'s.
#[pyfunction]
#[pyo3(signature = (outputs, input_w, input_h, frame_w, frame_h, transform=None, num_classes=None, reg_max=None, strides=None, score_threshold=None, nms_iou=None))]
#[allow(clippy::too_many_arguments)] // mirrors the Python signature
fn decode_nanodet(
    py: Python<'_>,
    outputs: Vec<Bound<'_, PyAny>>,
    input_w: usize,
    input_h: usize,
    frame_w: usize,
    frame_h: usize,
    transform: Option<(f32, f32, f32, f32)>,
    num_classes: Option<usize>,
    reg_max: Option<usize>,
    strides: Option<Vec<usize>>,
    score_threshold: Option<f32>,
    nms_iou: Option<f32>,
) -> PyResult<Vec<PyDetection>> {
    crate::errors::guard(|| {
        let params = NanoDetArgs {
            input_w,
            input_h,
            num_classes,
            reg_max,
            strides,
            score_threshold,
            nms_iou,
        }
        .params();
        let arrays = outputs
            .iter()
            .enumerate()
            .map(|(i, o)| flat::<f32>(&format!("outputs[{i}]"), o))
            .collect::<PyResult<Vec<_>>>()?;
        let shapes: Vec<Vec<i64>> = arrays
            .iter()
            .map(|a| a.shape().iter().map(|&d| d as i64).collect())
            .collect();
        let mut tensors = Vec::with_capacity(arrays.len());
        for (i, (a, s)) in arrays.iter().zip(&shapes).enumerate() {
            tensors.push((s.as_slice(), slice_of(&format!("outputs[{i}]"), a)?));
        }
        let t = transform_from(transform);
        let dets = py
            .detach(|| {
                let (scores, boxes) = det::match_nanodet_outputs(&tensors, &params)?;
                det::decode_nanodet(&scores, &boxes, &params, &t, (frame_w, frame_h))
            })
            .map_err(to_py)?;
        Ok(py_detections(&dets))
    })
}

/// RT-DETR / D-FINE deploy outputs of one image (`labels` int64, `boxes` float32 xyxy in the
/// pixels of the `orig_target_sizes` fed, `scores` float32; a leading batch axis of 1 is fine)
/// → detections in frame pixels. `transform` maps those pixels to the frame (default identity).
#[pyfunction]
#[pyo3(signature = (labels, boxes, scores, score_threshold, frame_w, frame_h, transform=None))]
#[allow(clippy::too_many_arguments)] // mirrors the Python signature
fn decode_rtdetr(
    labels: &Bound<'_, PyAny>,
    boxes: &Bound<'_, PyAny>,
    scores: &Bound<'_, PyAny>,
    score_threshold: f32,
    frame_w: usize,
    frame_h: usize,
    transform: Option<(f32, f32, f32, f32)>,
) -> PyResult<Vec<PyDetection>> {
    crate::errors::guard(|| {
        let (l, b, s) = (
            flat::<i64>("labels", labels)?,
            flat::<f32>("boxes", boxes)?,
            flat::<f32>("scores", scores)?,
        );
        let dets = det::decode_rtdetr(
            slice_of("labels", &l)?,
            slice_of("boxes", &b)?,
            slice_of("scores", &s)?,
            score_threshold,
            &transform_from(transform),
            (frame_w, frame_h),
        )
        .map_err(to_py)?;
        Ok(py_detections(&dets))
    })
}

/// Adds this module's functions to `openral._native`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(decode_nanodet, m)?)?;
    m.add_function(wrap_pyfunction!(nanodet_levels, m)?)?;
    m.add_function(wrap_pyfunction!(finish_candidates, m)?)?;
    m.add_function(wrap_pyfunction!(decode_rtdetr, m)?)?;
    Ok(())
}
