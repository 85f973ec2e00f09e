//! # detect — openral's inference core
//!
//! CPU detector tier of the perception bus: ONNX Runtime sessions (through `ort`, with the
//! runtime library loaded at run time from the `onnxruntime` wheel), preprocessing in Rust,
//! and decoders for the detector heads openral ships. No PyO3 here; `crates/openral-py`
//! converts types and maps errors, nothing more.
//!
//! ```text
//!  runtime::init(libonnxruntime.so)          once per process
//!  OnnxDetector::load(model.onnx, config)    session + I/O check against the engine
//!  detector.detect(&ImageView)               preprocess ─▶ Session::run ─▶ decode
//!     └─▶ DetectOutput { detections: Vec<Detection> (frame pixels), timings }
//! ```
//!
//! | module | what |
//! | --- | --- |
//! | [`runtime`] | load libonnxruntime once ([`runtime::init`]), version + provider report |
//! | [`mod@preprocess`] | [`ImageView`] → normalised NCHW fp32 (stretch or letterbox, bilinear) |
//! | [`engine`] | the engine table: [`Engine`], [`ENGINES`] (names, output format, defaults) |
//! | [`decode`] | [`decode_nanodet`] (DFL + per-class NMS), [`decode_rtdetr`] (deploy format) |
//! | [`session`] | [`OnnxDetector`]: load, validate, `detect`, `run_raw` |
//!
//! Frames are described by the bus's own types: [`PixelFormat`] and [`Resize`] are
//! openral-base's (re-exported; the bus re-exports the same), so this crate builds without
//! GStreamer. Preprocessing reads the packed 8-bit colour formats and refuses the others with
//! [`Error::BadFrame`]. Frames reach a detector through Python's one consumer loop
//! (`openral.detectors.DetectorRunner`), which calls [`OnnxDetector::detect`] with the GIL
//! released.
//!
//! ## Preprocess and decode (no runtime needed)
//! ```
//! use detect::{
//!     decode_rtdetr, preprocess, ImageView, PixelFormat, PreprocessConfig, Resize,
//!     Transform,
//! };
//!
//! # fn main() -> detect::Result<()> {
//! // A 4x2 RGB frame, letterboxed into an 8x8 model input.
//! let pixels = [255u8; 4 * 2 * 3];
//! let frame = ImageView::packed(&pixels, 4, 2, PixelFormat::Rgb)?;
//! let mut cfg = PreprocessConfig::rtdetr_640();
//! (cfg.width, cfg.height, cfg.resize, cfg.pad_value) = (8, 8, Resize::Letterbox, 0);
//! let mut tensor = vec![0.0f32; cfg.tensor_len()];
//! let t = preprocess(&frame, &cfg, &mut tensor)?;
//! assert_eq!((t.scale_x, t.pad_y), (2.0, 2.0)); // content rows 2..6
//! assert_eq!((tensor[0], tensor[2 * 8]), (0.0, 1.0)); // padding, then white / 255
//!
//! // One RT-DETR query: a box in model pixels, mapped back through the transform.
//! let dets = decode_rtdetr(&[3], &[0.0, 2.0, 8.0, 6.0], &[0.9], 0.5, &t, (4, 2))?;
//! assert_eq!((dets[0].class_id, dets[0].x2, dets[0].y2), (3, 4.0, 2.0));
//! # let _ = Transform::identity();
//! # Ok(())
//! # }
//! ```
//!
//! ## A detector
//! ```no_run
//! use std::path::Path;
//! use detect::{runtime, DetectorConfig, ImageView, OnnxDetector, PixelFormat};
//!
//! # fn main() -> detect::Result<()> {
//! // The Python side passes the wheel's onnxruntime/capi/libonnxruntime.so.1.* here;
//! // `runtime::init(None)` reads $ORT_DYLIB_PATH instead.
//! let info = runtime::init(Some(Path::new("/opt/venv/onnxruntime/capi/libonnxruntime.so.1.32.0")))?;
//! println!("ONNX Runtime {} with {:?}", info.version, info.providers);
//!
//! let mut detector = OnnxDetector::load(
//!     "rskills/nanodet-coco/nanodet-g-416-coco.onnx",
//!     DetectorConfig::nanodet_coco_416(),
//! )?;
//! let pixels = vec![0u8; 1280 * 720 * 3];
//! let frame = ImageView::packed(&pixels, 1280, 720, PixelFormat::Rgb)?;
//! let out = detector.detect(&frame)?;
//! for d in &out.detections {
//!     println!("class {} {:.2} at ({}, {})-({}, {})", d.class_id, d.score, d.x1, d.y1, d.x2, d.y2);
//! }
//! println!("infer {} µs", out.timings.infer_us);
//! # Ok(())
//! # }
//! ```
//!
//! Errors are one enum, [`Error`]; nothing in this crate panics on bad input, a bad model or
//! a bad runtime library.

pub mod decode;
pub mod engine;
mod error;
pub mod preprocess;
mod run;
pub mod runtime;
pub mod session;

pub use decode::{
    decode_nanodet, decode_rtdetr, finish_candidates, match_nanodet_outputs, match_nanodet_shapes,
    nms_per_class, Detection, NanoDetParams,
};
pub use engine::{Engine, EngineInfo, ENGINES};
pub use error::{Error, Result};
pub use preprocess::{
    preprocess, ColorOrder, ContentBox, ImageView, PixelFormat, PreprocessConfig, Preprocessor,
    Resize, Transform, MAX_INPUT_SIDE,
};
pub use runtime::RuntimeInfo;
pub use session::{
    DetectOutput, DetectorConfig, OnnxDetector, RawOutput, TensorData, Timings, MAX_BATCH,
};
