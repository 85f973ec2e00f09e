//! Python face of `crates/detect`: numpy ⇄ `ImageView`/slices, `detect::Error` →
//! `openral.errors.DetectorError`. Conversion and error mapping only; every behaviour
//! (sampling, decoding, validation) lives in the `detect` crate.
//!
//! Registered into `openral._native` by [`register`]:
//! `init_onnxruntime`, `onnxruntime_info`, `preprocess`, `onnx_engines`, and the classes
//! `Preprocess` and `OnnxDetector` (the decoders' functions are in `decode.rs`).
//!
//! Frames are borrowed, not copied, while the GIL is released: the caller must not mutate a
//! frame array from another thread during the call.

use std::path::PathBuf;
use std::sync::Mutex;

use ::detect as det;
use numpy::{
    IxDyn, PyArray1, PyArray3, PyArray4, PyArrayDyn, PyArrayMethods, PyReadonlyArray3,
    PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// One detection as Python sees it: `(class_id, score, x1, y1, x2, y2)` in frame pixels.
pub(crate) type PyDetection = (u32, f32, f32, f32, f32, f32);

use crate::errors::{detect as to_py, detector_bad_argument as bad_argument};

fn parse<T>(what: &str, value: &str, f: fn(&str) -> Option<T>, allowed: &str) -> PyResult<T> {
    f(value).ok_or_else(|| bad_argument(format!("unknown {what} {value:?}; expected {allowed}")))
}

fn describe_array(obj: &Bound<'_, PyAny>) -> String {
    let attr = |name: &str| {
        obj.getattr(name)
            .and_then(|v| v.str().map(|s| s.to_string()))
            .ok()
    };
    match (attr("dtype"), attr("shape")) {
        (Some(dtype), Some(shape)) => format!("a {dtype} array of shape {shape}"),
        _ => format!(
            "a {}",
            obj.get_type()
                .name()
                .map(|n| n.to_string())
                .unwrap_or_else(|_| "non-array".into())
        ),
    }
}

/// Borrows an HxWxC uint8 array whose pixels are packed within each row (rows may be padded,
/// as the bus's frames of odd widths are) as a readonly numpy view.
fn frame_array<'py>(frame: &Bound<'py, PyAny>) -> PyResult<PyReadonlyArray3<'py, u8>> {
    let arr = frame.cast::<PyArray3<u8>>().map_err(|_| {
        bad_argument(format!(
            "frame must be a uint8 numpy array of shape (H, W, C) with C in {{3, 4}}; got {}",
            describe_array(frame)
        ))
    })?;
    arr.try_readonly()
        .map_err(|e| bad_argument(format!("frame cannot be borrowed: {e}")))
}

/// The `ImageView` of a borrowed frame in `input_format`: C-contiguous, or rows of packed
/// pixels at a positive row stride of at least a row.
fn image_view<'a>(
    arr: &'a PyReadonlyArray3<'_, u8>,
    input_format: &str,
) -> PyResult<det::ImageView<'a>> {
    let format = det::PixelFormat::parse(input_format)
        .ok()
        .filter(|f| det::PixelFormat::PACKED_COLOR.contains(f))
        .ok_or_else(|| {
            let packed: Vec<&str> = det::PixelFormat::PACKED_COLOR
                .iter()
                .map(|f| f.as_str())
                .collect();
            bad_argument(format!(
                "unknown input_format {input_format:?}; expected one of {}",
                packed.join(", ")
            ))
        })?;
    let (h, w, c) = match arr.shape() {
        &[h, w, c] => (h, w, c),
        other => {
            return Err(bad_argument(format!(
                "frame shape {other:?} is not (H, W, C)"
            )))
        }
    };
    let channels = format.channels().unwrap_or(0);
    if c != channels {
        return Err(bad_argument(format!(
            "input_format {input_format} needs {channels} channels, the frame has {c}"
        )));
    }
    if h == 0 || w == 0 {
        return Err(bad_argument(format!(
            "frame shape ({h}, {w}, {c}) is empty"
        )));
    }
    let strides = arr.strides();
    let row = usize::try_from(strides[0])
        .ok()
        .filter(|&r| r >= w * c || h == 1);
    let (Some(row), 1, true) = (row, strides[2], strides[1] == c as isize) else {
        return Err(bad_argument(format!(
            "frame strides {strides:?} (bytes) are not rows of packed pixels; use \
             numpy.ascontiguousarray"
        )));
    };
    let len = row * (h - 1) + w * c;
    // SAFETY: numpy guarantees the array's data spans (h-1)*row + w*c bytes from its first
    // element for these (checked) non-negative strides, and the readonly borrow `arr` keeps it
    // alive and unwritten for 'a.
    let data = unsafe { std::slice::from_raw_parts(arr.data() as *const u8, len) };
    det::ImageView::new(data, w, h, row.max(w * c), format).map_err(to_py)
}

/// A manifest's preprocessing block for one model input size: what every native preprocessor
/// takes (`preprocess`, `OnnxDetector`, `GpuPreprocessor`). Checked when made; immutable.
#[pyclass(frozen, eq, module = "openral._native")]
#[derive(Clone, PartialEq)]
pub(crate) struct Preprocess {
    pub(crate) inner: det::PreprocessConfig,
}

#[pymethods]
impl Preprocess {
    #[new]
    #[pyo3(signature = (*, width, height, color_order, scale, mean, std, resize, pad_value))]
    #[allow(clippy::too_many_arguments)] // the block's fields, by keyword
    fn new(
        width: usize,
        height: usize,
        color_order: &str,
        scale: f32,
        mean: [f32; 3],
        std: [f32; 3],
        resize: &str,
        pad_value: u8,
    ) -> PyResult<Self> {
        crate::errors::guard(|| {
            let inner = det::PreprocessConfig {
                width,
                height,
                color_order: parse(
                    "color_order",
                    color_order,
                    det::ColorOrder::parse,
                    "RGB or BGR",
                )?,
                scale,
                mean,
                std,
                resize: parse(
                    "resize",
                    resize,
                    |name| det::Resize::parse(name).ok(),
                    "stretch or letterbox",
                )?,
                pad_value,
            };
            inner.validate().map_err(to_py)?;
            Ok(Preprocess { inner })
        })
    }

    /// Model input width.
    #[getter]
    fn width(&self) -> usize {
        self.inner.width
    }
    /// Model input height.
    #[getter]
    fn height(&self) -> usize {
        self.inner.height
    }
    /// `"RGB"` or `"BGR"`: the order of the model's input planes.
    #[getter]
    fn color_order(&self) -> &'static str {
        self.inner.color_order.as_str()
    }
    /// Multiplier applied to 0..255 values before `mean`/`std`.
    #[getter]
    fn scale(&self) -> f32 {
        self.inner.scale
    }
    /// Per-plane mean, in the model's channel order, in scaled units.
    #[getter]
    fn mean(&self) -> [f32; 3] {
        self.inner.mean
    }
    /// Per-plane standard deviation, in the model's channel order, in scaled units.
    #[getter]
    fn std(&self) -> [f32; 3] {
        self.inner.std
    }
    /// `"stretch"` or `"letterbox"`.
    #[getter]
    fn resize(&self) -> &'static str {
        self.inner.resize.as_str()
    }
    /// Fill value (0..255, before normalisation) of the letterbox border.
    #[getter]
    fn pad_value(&self) -> u8 {
        self.inner.pad_value
    }

    /// The `(scale_x, scale_y, pad_x, pad_y)` that maps model-input pixels back to a
    /// `width x height` frame (`x_frame = (x - pad_x) / scale_x`), as
    /// `GpuPreprocessor.transform_for`.
    fn transform_for(&self, width: usize, height: usize) -> PyResult<(f32, f32, f32, f32)> {
        crate::errors::guard(|| {
            det::Transform::for_frame(width, height, &self.inner)
                .map(transform_tuple)
                .map_err(to_py)
        })
    }

    fn __repr__(&self) -> String {
        let c = &self.inner;
        format!(
            "Preprocess(width={}, height={}, color_order={:?}, scale={}, mean={:?}, std={:?}, \
             resize={:?}, pad_value={})",
            c.width,
            c.height,
            c.color_order.as_str(),
            c.scale,
            c.mean,
            c.std,
            c.resize.as_str(),
            c.pad_value
        )
    }
}

pub(crate) fn transform_tuple(t: det::Transform) -> (f32, f32, f32, f32) {
    (t.scale_x, t.scale_y, t.pad_x, t.pad_y)
}

pub(crate) fn transform_from(t: Option<(f32, f32, f32, f32)>) -> det::Transform {
    t.map_or_else(
        det::Transform::identity,
        |(scale_x, scale_y, pad_x, pad_y)| det::Transform {
            scale_x,
            scale_y,
            pad_x,
            pad_y,
        },
    )
}

pub(crate) fn py_detections(dets: &[det::Detection]) -> Vec<PyDetection> {
    dets.iter()
        .map(|d| (d.class_id, d.score, d.x1, d.y1, d.x2, d.y2))
        .collect()
}

/// Borrows a C-contiguous numpy array of `T` as a flat slice, with its shape.
pub(crate) fn flat<'py, T: numpy::Element>(
    what: &str,
    obj: &Bound<'py, PyAny>,
) -> PyResult<numpy::PyReadonlyArrayDyn<'py, T>> {
    let arr = obj.cast::<PyArrayDyn<T>>().map_err(|_| {
        bad_argument(format!(
            "{what} must be a {} numpy array; got {}",
            std::any::type_name::<T>(),
            describe_array(obj)
        ))
    })?;
    if !arr.is_c_contiguous() {
        return Err(bad_argument(format!("{what} must be C-contiguous")));
    }
    arr.try_readonly()
        .map_err(|e| bad_argument(format!("{what} cannot be borrowed: {e}")))
}

pub(crate) fn slice_of<'a, T: numpy::Element>(
    what: &str,
    arr: &'a numpy::PyReadonlyArrayDyn<'_, T>,
) -> PyResult<&'a [T]> {
    arr.as_slice()
        .map_err(|e| bad_argument(format!("{what} is not contiguous: {e}")))
}

fn info_dict<'py>(py: Python<'py>, info: &det::RuntimeInfo) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("path", info.path.to_string_lossy().into_owned())?;
    d.set_item("version", &info.version)?;
    d.set_item("providers", info.providers.clone())?;
    Ok(d)
}

/// Loads ONNX Runtime from `path` (absolute path of `libonnxruntime.so.1.*`), or from
/// `$ORT_DYLIB_PATH` when `path` is None; once per process.
///
/// Returns `{"path", "version", "providers"}`. Raises `DetectorError` (`.code`
/// `runtime_missing`, `runtime_too_old`, `runtime_load`, `runtime_conflict`).
#[pyfunction]
#[pyo3(signature = (path=None))]
fn init_onnxruntime(py: Python<'_>, path: Option<PathBuf>) -> PyResult<Bound<'_, PyDict>> {
    crate::errors::guard(|| {
        let info = py
            .detach(|| det::runtime::init(path.as_deref()))
            .map_err(to_py)?;
        info_dict(py, &info)
    })
}

/// The loaded runtime's `{"path", "version", "providers"}`, or None before `init_onnxruntime`.
#[pyfunction]
fn onnxruntime_info(py: Python<'_>) -> PyResult<Option<Bound<'_, PyDict>>> {
    crate::errors::guard(|| det::runtime::info().map(|i| info_dict(py, i)).transpose())
}

/// HxWxC uint8 frame → float32 `[1, 3, height, width]` model input under `config` (see
/// `crates/detect` `preprocess.rs` for the exact arithmetic).
#[pyfunction]
#[pyo3(signature = (frame, config, input_format))]
fn preprocess<'py>(
    py: Python<'py>,
    frame: &Bound<'py, PyAny>,
    config: &Preprocess,
    input_format: &str,
) -> PyResult<Bound<'py, PyArray4<f32>>> {
    crate::errors::guard(|| {
        let cfg = &config.inner;
        let arr = frame_array(frame)?;
        let view = image_view(&arr, input_format)?;
        let out = PyArray4::<f32>::zeros(py, [1, 3, cfg.height, cfg.width], false);
        {
            let mut rw = out
                .try_readwrite()
                .map_err(|e| bad_argument(format!("output cannot be borrowed: {e}")))?;
            let dst = rw
                .as_slice_mut()
                .map_err(|e| bad_argument(format!("output is not contiguous: {e}")))?;
            py.detach(|| det::preprocess(&view, cfg, dst))
                .map_err(to_py)?;
        }
        Ok(out)
    })
}

/// The engines the Rust core runs and decodes, as `(name, output_format)` pairs: its engine
/// table (`detect::ENGINES`), which Python's `openral.engines` lists as its native entries.
#[pyfunction]
fn onnx_engines() -> Vec<(&'static str, &'static str)> {
    det::ENGINES
        .iter()
        .map(|e| (e.name, e.output_format))
        .collect()
}

/// `{"preprocess_us", "infer_us", "decode_us"}` of a detection.
fn timings_dict<'py>(py: Python<'py>, t: &det::Timings) -> PyResult<Bound<'py, PyDict>> {
    let timings = PyDict::new(py);
    timings.set_item("preprocess_us", t.preprocess_us)?;
    timings.set_item("infer_us", t.infer_us)?;
    timings.set_item("decode_us", t.decode_us)?;
    Ok(timings)
}

/// An ONNX detector (NanoDet or RT-DETR deploy format) on ONNX Runtime's CPU provider.
#[pyclass(frozen, name = "OnnxDetector", module = "openral._native")]
pub struct OnnxDetector {
    // The class is frozen (shared between Python threads) and a session runs with `&mut`:
    // the lock serialises calls, taken with the GIL released.
    inner: Mutex<det::OnnxDetector>,
    engine: &'static str,
    input_size: (usize, usize),
    model_path: String,
}

impl OnnxDetector {
    fn with<R>(&self, f: impl FnOnce(&mut det::OnnxDetector) -> det::Result<R>) -> PyResult<R> {
        let mut guard = self.inner.lock().map_err(|_| {
            bad_argument("the detector is unusable after a panic in an earlier call".into())
        })?;
        f(&mut guard).map_err(to_py)
    }
}

#[pymethods]
impl OnnxDetector {
    /// Loads `model_path` and checks it against `engine` (`nanodet` / `nanodet_onnx`,
    /// `rtdetr` / `rtdetr_onnx` / `dfine`). Loads ONNX Runtime from `$ORT_DYLIB_PATH` if
    /// `init_onnxruntime` has not run.
    #[new]
    #[pyo3(signature = (model_path, engine, config, num_classes, score_threshold, nms_iou, intra_threads=None))]
    #[allow(clippy::too_many_arguments)] // mirrors the Python signature
    fn new(
        py: Python<'_>,
        model_path: PathBuf,
        engine: &str,
        config: &Preprocess,
        num_classes: usize,
        score_threshold: f32,
        nms_iou: f32,
        intra_threads: Option<usize>,
    ) -> PyResult<Self> {
        crate::errors::guard(|| {
            let engine = parse(
                "engine",
                engine,
                det::Engine::parse,
                &det::Engine::expected(),
            )?;
            let input_size = (config.inner.width, config.inner.height);
            let config = det::DetectorConfig {
                engine,
                preprocess: config.inner.clone(),
                num_classes,
                score_threshold,
                nms_iou,
                intra_threads,
            };
            let model_path_str = model_path.to_string_lossy().into_owned();
            let inner = py
                .detach(|| det::OnnxDetector::load(&model_path, config))
                .map_err(to_py)?;
            Ok(OnnxDetector {
                inner: Mutex::new(inner),
                engine: engine.as_str(),
                input_size,
                model_path: model_path_str,
            })
        })
    }

    /// Detects objects in an HxWxC uint8 frame (GIL released).
    ///
    /// Returns `(detections, timings)`: `[(class_id, score, x1, y1, x2, y2), ...]` in frame
    /// pixels, highest score first, and `{"preprocess_us", "infer_us", "decode_us"}`.
    #[pyo3(signature = (frame, input_format))]
    fn detect<'py>(
        &self,
        py: Python<'py>,
        frame: &Bound<'py, PyAny>,
        input_format: &str,
    ) -> PyResult<(Vec<PyDetection>, Bound<'py, PyDict>)> {
        crate::errors::guard(|| {
            let arr = frame_array(frame)?;
            let view = image_view(&arr, input_format)?;
            let out = py.detach(|| self.with(|d| d.detect(&view)))?;
            Ok((
                py_detections(&out.detections),
                timings_dict(py, &out.timings)?,
            ))
        })
    }

    /// Whether the model takes a batch of frames (a dynamic first dimension).
    #[getter]
    fn takes_batch(&self) -> PyResult<bool> {
        self.with(|d| Ok(d.takes_batch()))
    }

    /// Detects objects in several `(frame, input_format)` pairs with one inference (GIL
    /// released); one `(detections, timings)` a frame, in their order (the timings are the
    /// batch's).
    fn detect_batch<'py>(
        &self,
        py: Python<'py>,
        frames: Vec<(Bound<'py, PyAny>, String)>,
    ) -> PyResult<Vec<(Vec<PyDetection>, Bound<'py, PyDict>)>> {
        crate::errors::guard(|| {
            let arrays = frames
                .iter()
                .map(|(f, _)| frame_array(f))
                .collect::<PyResult<Vec<_>>>()?;
            let views = arrays
                .iter()
                .zip(&frames)
                .map(|(a, (_, fmt))| image_view(a, fmt))
                .collect::<PyResult<Vec<_>>>()?;
            let outs = py.detach(|| self.with(|d| d.detect_batch(&views)))?;
            outs.iter()
                .map(|out| {
                    Ok((
                        py_detections(&out.detections),
                        timings_dict(py, &out.timings)?,
                    ))
                })
                .collect()
        })
    }

    /// Runs the model on a preprocessed float32 `[1, 3, H, W]` input; returns
    /// `[(name, array), ...]` in the model's output order (RT-DETR gets
    /// `orig_target_sizes = (W, H)`).
    fn run_raw<'py>(
        &self,
        py: Python<'py>,
        input: &Bound<'py, PyAny>,
    ) -> PyResult<Vec<(String, Bound<'py, PyAny>)>> {
        crate::errors::guard(|| {
            let arr = flat::<f32>("input", input)?;
            let data = slice_of("input", &arr)?;
            let raw = py.detach(|| self.with(|d| d.run_raw(data)))?;
            raw.into_iter()
                .map(|r| {
                    let dims: Vec<usize> = r.shape.iter().map(|&d| d.max(0) as usize).collect();
                    let array = match r.data {
                        det::TensorData::F32(v) => {
                            PyArray1::from_vec(py, v).reshape(IxDyn(&dims))?.into_any()
                        }
                        det::TensorData::I64(v) => {
                            PyArray1::from_vec(py, v).reshape(IxDyn(&dims))?.into_any()
                        }
                    };
                    Ok((r.name, array))
                })
                .collect()
        })
    }

    /// The score a detection needs (0..1), from the next frame on.
    #[getter]
    fn score_threshold(&self) -> PyResult<f32> {
        crate::errors::guard(|| self.with(|d| Ok(d.config().score_threshold)))
    }

    #[setter]
    fn set_score_threshold(&self, py: Python<'_>, threshold: f32) -> PyResult<()> {
        crate::errors::guard(|| py.detach(|| self.with(|d| d.set_score_threshold(threshold))))
    }

    /// The model's inputs and outputs (names, element types, shapes), as text.
    fn describe(&self) -> PyResult<String> {
        crate::errors::guard(|| self.with(|d| Ok(d.describe())))
    }

    /// `nanodet_onnx` or `rtdetr_onnx`.
    #[getter]
    fn engine(&self) -> &'static str {
        self.engine
    }

    /// `(width, height)` of the model input.
    #[getter]
    fn input_size(&self) -> (usize, usize) {
        self.input_size
    }

    /// The model file.
    #[getter]
    fn model_path(&self) -> &str {
        &self.model_path
    }

    fn __repr__(&self) -> String {
        format!(
            "OnnxDetector(engine={:?}, input_size={:?}, model_path={:?})",
            self.engine, self.input_size, self.model_path
        )
    }
}

/// Adds this module's functions and classes to `openral._native`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(init_onnxruntime, m)?)?;
    m.add_function(wrap_pyfunction!(onnxruntime_info, m)?)?;
    m.add_function(wrap_pyfunction!(preprocess, m)?)?;
    m.add_class::<Preprocess>()?;
    m.add_class::<OnnxDetector>()?;
    m.add_function(wrap_pyfunction!(onnx_engines, m)?)?;
    Ok(())
}
