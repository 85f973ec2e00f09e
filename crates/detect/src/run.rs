//! Running a session and reading what it produced: a batch's input bound without a copy,
//! its outputs taken apart per frame and decoded (NanoDet's by shape, RT-DETR's deploy outputs
//! by name).

use std::panic::{catch_unwind, AssertUnwindSafe};

use ort::session::{Session, SessionOutputs};
use ort::value::TensorRef;

use crate::decode::{
    decode_nanodet, decode_rtdetr, match_nanodet_outputs, nanodet_expected, Detection,
    NanoDetParams,
};
use crate::error::{Error, Result};
use crate::preprocess::{ImageView, Transform};

pub(crate) const RTDETR_IMAGES: &str = "images";
pub(crate) const RTDETR_SIZES: &str = "orig_target_sizes";
pub(crate) const RTDETR_LABELS: &str = "labels";
pub(crate) const RTDETR_BOXES: &str = "boxes";
pub(crate) const RTDETR_SCORES: &str = "scores";

pub(crate) fn micros(d: std::time::Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX)
}

/// Runs the session on `input` viewed as `[n, 3, h, w]` (no copy), plus
/// `orig_target_sizes = [[w, h], ...]` (one pair a frame) for RT-DETR.
pub(crate) fn run_session<'s>(
    session: &'s mut Session,
    input: &[f32],
    n: usize,
    w: usize,
    h: usize,
    sizes: Option<&[[usize; 2]]>,
) -> Result<SessionOutputs<'s>> {
    let inference = |e: ort::Error| Error::Inference(e.to_string());
    let run = catch_unwind(AssertUnwindSafe(move || -> Result<SessionOutputs<'s>> {
        // Moving the borrow in makes this closure FnOnce, so the outputs may borrow it for 's.
        let session = session;
        let image = TensorRef::from_array_view(([n, 3, h, w], input)).map_err(inference)?;
        match sizes {
            None => session.run(ort::inputs![image]).map_err(inference),
            Some(sizes) => {
                let wh: Vec<i64> = sizes
                    .iter()
                    .flatten()
                    .map(|&v| i64::try_from(v).unwrap_or(i64::MAX))
                    .collect();
                let sizes =
                    TensorRef::from_array_view(([n, 2usize], &wh[..])).map_err(inference)?;
                session
                    .run(ort::inputs![RTDETR_IMAGES => image, RTDETR_SIZES => sizes])
                    .map_err(inference)
            }
        }
    }));
    run.unwrap_or_else(|_| Err(Error::Inference("ONNX Runtime panicked".into())))
}

/// Image `i` of `n`'s part of batched outputs: each tensor's `i`-th slice along the first
/// dimension, its shape with that dimension 1 (how the decoders take one image).
fn image_of<'o>(
    tensors: &[(Vec<i64>, &'o [f32])],
    i: usize,
    n: usize,
) -> Vec<(Vec<i64>, &'o [f32])> {
    tensors
        .iter()
        .map(|(shape, data)| {
            let per = data.len() / n.max(1);
            let mut one = shape.clone();
            if let Some(first) = one.first_mut() {
                *first = 1;
            }
            (one, data.get(i * per..(i + 1) * per).unwrap_or_default())
        })
        .collect()
}

/// The produced float32 outputs with their shapes.
fn float_outputs<'o>(
    outputs: &'o SessionOutputs<'_>,
    params: &NanoDetParams,
) -> Result<Vec<(Vec<i64>, &'o [f32])>> {
    let mut tensors = Vec::with_capacity(outputs.len());
    for name in outputs.keys() {
        let Some(value) = outputs.get(name) else {
            continue;
        };
        match value.try_extract_tensor::<f32>() {
            Ok((shape, data)) => tensors.push((shape.to_vec(), data)),
            Err(_) => {
                return Err(Error::ModelMismatch {
                    expected: nanodet_expected(params),
                    found: format!("output {name} of type {:?}", value.dtype()),
                })
            }
        }
    }
    Ok(tensors)
}

pub(crate) fn rtdetr_outputs<'o>(
    outputs: &'o SessionOutputs<'_>,
) -> Result<(&'o [i64], &'o [f32], &'o [f32])> {
    let get = |name: &str| {
        outputs.get(name).ok_or_else(|| Error::ModelMismatch {
            expected: format!("an output named {name}"),
            found: format!("outputs {:?}", outputs.keys().collect::<Vec<_>>()),
        })
    };
    let mismatch = |name: &str, ty: &str, e: ort::Error| Error::ModelMismatch {
        expected: format!("{name} as {ty}"),
        found: e.to_string(),
    };
    let (_, labels) = get(RTDETR_LABELS)?
        .try_extract_tensor::<i64>()
        .map_err(|e| mismatch(RTDETR_LABELS, "int64", e))?;
    let (_, boxes) = get(RTDETR_BOXES)?
        .try_extract_tensor::<f32>()
        .map_err(|e| mismatch(RTDETR_BOXES, "float32", e))?;
    let (_, scores) = get(RTDETR_SCORES)?
        .try_extract_tensor::<f32>()
        .map_err(|e| mismatch(RTDETR_SCORES, "float32", e))?;
    Ok((labels, boxes, scores))
}

/// Every frame's NanoDet detections from a batch's outputs.
pub(crate) fn nanodet_batch(
    outputs: &SessionOutputs<'_>,
    params: &NanoDetParams,
    images: &[ImageView<'_>],
    transforms: &[Transform],
) -> Result<Vec<Vec<Detection>>> {
    let n = images.len();
    let tensors = float_outputs(outputs, params)?;
    let mut all = Vec::with_capacity(n);
    for (i, (image, transform)) in images.iter().zip(transforms).enumerate() {
        let one = image_of(&tensors, i, n);
        let refs: Vec<(&[i64], &[f32])> = one.iter().map(|(s, d)| (&s[..], *d)).collect();
        let (scores, boxes) = match_nanodet_outputs(&refs, params)?;
        let frame = (image.width, image.height);
        all.push(decode_nanodet(&scores, &boxes, params, transform, frame)?);
    }
    Ok(all)
}

/// Every frame's RT-DETR detections from a batch's outputs, each frame's boxes mapped by its
/// `to_frame`.
pub(crate) fn rtdetr_batch(
    outputs: &SessionOutputs<'_>,
    images: &[ImageView<'_>],
    to_frame: &[Transform],
    score_threshold: f32,
) -> Result<Vec<Vec<Detection>>> {
    let (labels, boxes, scores) = rtdetr_outputs(outputs)?;
    let queries = labels.len() / images.len().max(1);
    let mut all = Vec::with_capacity(images.len());
    for (i, (image, to_frame)) in images.iter().zip(to_frame).enumerate() {
        let q = i * queries..(i + 1) * queries;
        all.push(decode_rtdetr(
            labels.get(q.clone()).unwrap_or_default(),
            boxes.get(q.start * 4..q.end * 4).unwrap_or_default(),
            scores.get(q).unwrap_or_default(),
            score_threshold,
            to_frame,
            (image.width, image.height),
        )?);
    }
    Ok(all)
}
