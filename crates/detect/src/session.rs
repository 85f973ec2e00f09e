//! ONNX Runtime sessions wrapped as detectors: load + validate a model against its engine,
//! then `detect(frame)` = preprocess → `Session::run` → decode.
//!
//! ```text
//!  ImageView ──Preprocessor──▶ input buffer [1,3,H,W] (reused) ──Session::run──▶ outputs
//!                                                                   │
//!          Vec<Detection> ◀── decode_nanodet / decode_rtdetr ◀──────┘ (matched by shape / name)
//! ```

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::Instant;

use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::{Outlet, TensorElementType, ValueType};

use crate::decode::{nanodet_expected, Detection, NanoDetParams};
use crate::engine::Engine;
use crate::error::{Error, Result};
use crate::preprocess::{ImageView, PreprocessConfig, Preprocessor, Resize, Transform};
use crate::run::{
    micros, nanodet_batch, rtdetr_batch, run_session, RTDETR_BOXES, RTDETR_IMAGES, RTDETR_LABELS,
    RTDETR_SCORES, RTDETR_SIZES,
};
use crate::runtime;

/// How to build and run a detector.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectorConfig {
    /// Output format of the model.
    pub engine: Engine,
    /// Input geometry and normalisation.
    pub preprocess: PreprocessConfig,
    /// Number of classes the model predicts.
    pub num_classes: usize,
    /// Detections need a score above this.
    pub score_threshold: f32,
    /// Per-class NMS IoU threshold (NanoDet; unused by RT-DETR).
    pub nms_iou: f32,
    /// ONNX Runtime intra-op threads; `None` lets ONNX Runtime choose (one per core).
    pub intra_threads: Option<usize>,
}

impl DetectorConfig {
    /// The bundled NanoDet-g COCO 416 model's configuration.
    pub fn nanodet_coco_416() -> Self {
        let p = NanoDetParams::coco_416();
        DetectorConfig {
            engine: Engine::NanoDet,
            preprocess: Engine::NanoDet.default_preprocess(),
            num_classes: p.num_classes,
            score_threshold: p.score_threshold,
            nms_iou: p.nms_iou,
            intra_threads: None,
        }
    }

    /// An RT-DETR / D-FINE deploy model at 640x640 (RGB / 255, stretch).
    pub fn rtdetr_640(num_classes: usize) -> Self {
        DetectorConfig {
            engine: Engine::RtDetr,
            preprocess: Engine::RtDetr.default_preprocess(),
            num_classes,
            score_threshold: 0.5,
            nms_iou: 0.5,
            intra_threads: None,
        }
    }

    /// Checks the thresholds and the preprocessing.
    ///
    /// # Errors
    /// [`Error::BadConfig`] naming the value.
    pub fn validate(&self) -> Result<()> {
        self.preprocess.validate()?;
        let bad = |reason: String| Err(Error::BadConfig { reason });
        if self.num_classes == 0 {
            return bad("num_classes must be at least 1".into());
        }
        if !(0.0..=1.0).contains(&self.score_threshold) {
            return bad(format!(
                "score_threshold {} is outside 0..1",
                self.score_threshold
            ));
        }
        if !(0.0..=1.0).contains(&self.nms_iou) {
            return bad(format!("nms_iou {} is outside 0..1", self.nms_iou));
        }
        if self.intra_threads == Some(0) {
            return bad("intra_threads must be at least 1 (or unset)".into());
        }
        Ok(())
    }

    fn nanodet_params(&self) -> NanoDetParams {
        NanoDetParams {
            input_width: self.preprocess.width,
            input_height: self.preprocess.height,
            strides: vec![8, 16, 32],
            num_classes: self.num_classes,
            reg_max: 10,
            score_threshold: self.score_threshold,
            nms_iou: self.nms_iou,
        }
    }
}

/// Wall time of each stage of one [`OnnxDetector::detect`] call, in microseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Timings {
    /// Resize + normalise into the input tensor.
    pub preprocess_us: u64,
    /// `Session::run`.
    pub infer_us: u64,
    /// Output matching + decoding + NMS.
    pub decode_us: u64,
}

/// Detections of one frame and what they cost.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectOutput {
    /// Sorted by score, highest first, in frame pixels.
    pub detections: Vec<Detection>,
    /// Stage timings.
    pub timings: Timings,
}

/// Element data of a raw output tensor.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    /// float32 elements.
    F32(Vec<f32>),
    /// int64 elements.
    I64(Vec<i64>),
}

/// One output tensor as the model produced it, for recording and debugging.
#[derive(Clone, Debug, PartialEq)]
pub struct RawOutput {
    /// Output name in the graph.
    pub name: String,
    /// Dimensions.
    pub shape: Vec<i64>,
    /// Row-major elements.
    pub data: TensorData,
}

/// Engine-specific names resolved at load.
#[derive(Clone, Debug)]
enum Layout {
    NanoDet {
        input: String,
        params: NanoDetParams,
    },
    RtDetr,
}

/// How long ONNX Runtime's intra-op workers spin for the next piece of work before they sleep,
/// in µs. Measured on a 2-core VM (NanoDet-g 416 on 1280x720, one detection every 20 ms): no
/// spin 22.9 ms a detection and 35.1 ms of CPU; 50 µs 18.9 ms and 35.9 ms of CPU; spinning
/// until the next frame 16.6 ms and 54.7 ms of CPU (ONNX Runtime's default spins similarly
/// long). `bench.cpu_detector`: session.run p50 22.1 ms without spin, 15.0 ms at 50 µs.
/// On a shared or virtual machine a long spin keeps the cores awake for other processes too:
/// on the 2-core VM a spin of 1 s (`OPENRAL_ORT_SPIN_US=1000000`) cut the ROS planner's wait
/// for the first result from 20–100 ms (p50 of a run) to 2.4–3.3 ms, for ~19 ms more CPU per
/// detection at 50 Hz.
pub const INTRA_OP_SPIN_US: u32 = 50;

/// The environment variable read when a session is made: the spin in µs (`0`: none), up to
/// [`MAX_INTRA_OP_SPIN_US`]; anything else is refused when the session is made.
pub const INTRA_OP_SPIN_ENV: &str = "OPENRAL_ORT_SPIN_US";

/// The longest spin [`INTRA_OP_SPIN_ENV`] may ask for (10 s).
pub const MAX_INTRA_OP_SPIN_US: u32 = 10_000_000;

/// The spin a session made now gets: [`INTRA_OP_SPIN_ENV`]'s, else [`INTRA_OP_SPIN_US`].
///
/// # Errors
/// [`Error::BadConfig`] naming the variable: it is set to something other than a whole number
/// of µs in `0..=`[`MAX_INTRA_OP_SPIN_US`].
pub fn intra_op_spin_us() -> Result<u32> {
    spin_from(std::env::var(INTRA_OP_SPIN_ENV).ok().as_deref())
}

fn spin_from(value: Option<&str>) -> Result<u32> {
    let Some(v) = value else {
        return Ok(INTRA_OP_SPIN_US);
    };
    v.trim()
        .parse::<u32>()
        .ok()
        .filter(|us| *us <= MAX_INTRA_OP_SPIN_US)
        .ok_or_else(|| Error::BadConfig {
            reason: format!(
                "{INTRA_OP_SPIN_ENV}={v:?} is invalid: a whole number of µs in \
                 0..={MAX_INTRA_OP_SPIN_US} (0: no spin); unset it for the default \
                 {INTRA_OP_SPIN_US}"
            ),
        })
}

/// ONNX Runtime's intra-op pool on background threads ([`openral_base::priority`]): on a
/// small computer the camera's source, tee and policy threads win the CPU over inference.
struct BackgroundThreads;

impl ort::environment::ThreadManager for BackgroundThreads {
    type Thread = std::thread::JoinHandle<()>;

    fn create(&self, work: impl FnOnce() + Send + 'static) -> ort::Result<Self::Thread> {
        openral_base::priority::spawn_background("openral-ort", work)
            .map_err(|e| ort::Error::new(format!("cannot start an ONNX Runtime thread: {e}")))
    }

    fn join(thread: Self::Thread) -> ort::Result<()> {
        let _ = thread.join();
        Ok(())
    }
}

/// A loaded detector model. `Send`: it may move to (and run on) another thread; `detect`
/// takes `&mut self` because one ONNX Runtime session must not run concurrently.
#[derive(Debug)]
pub struct OnnxDetector {
    session: Session,
    path: PathBuf,
    config: DetectorConfig,
    layout: Layout,
    pre: Preprocessor,
    // The input tensor's storage, written in place every frame (a batch's: every frame's).
    input: Vec<f32>,
}

/// The most frames [`OnnxDetector::detect_batch`] takes in one inference.
pub const MAX_BATCH: usize = 64;

fn describe_outlets(outlets: &[Outlet]) -> String {
    outlets
        .iter()
        .map(|o| format!("{} {}", o.name(), describe_type(o.dtype())))
        .collect::<Vec<_>>()
        .join(", ")
}

fn describe_type(t: &ValueType) -> String {
    match t {
        ValueType::Tensor { ty, shape, .. } => format!("{ty} {shape:?}"),
        other => format!("{other:?}"),
    }
}

fn describe_model(session: &Session) -> String {
    format!(
        "inputs [{}], outputs [{}]",
        describe_outlets(session.inputs()),
        describe_outlets(session.outputs())
    )
}

/// A tensor outlet's element type and shape, or `None` for non-tensors.
fn tensor_of(o: &Outlet) -> Option<(TensorElementType, &[i64])> {
    match o.dtype() {
        ValueType::Tensor { ty, shape, .. } => Some((*ty, &shape[..])),
        _ => None,
    }
}

/// A declared dimension matches when equal or dynamic (negative).
fn dim_ok(declared: i64, wanted: usize) -> bool {
    declared < 0 || usize::try_from(declared).is_ok_and(|d| d == wanted)
}

fn ort_err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

impl OnnxDetector {
    /// Loads `model_path` and checks its inputs and outputs against `config.engine`.
    ///
    /// Loads the runtime from `$ORT_DYLIB_PATH` first if [`runtime::init`] has not run.
    ///
    /// # Errors
    /// [`Error::BadConfig`]; the runtime errors of [`runtime::init`]; [`Error::ModelLoad`] for
    /// a missing or corrupt file; [`Error::ModelMismatch`] when the graph does not fit the
    /// engine or the configured input size.
    pub fn load(model_path: impl AsRef<Path>, config: DetectorConfig) -> Result<Self> {
        config.validate()?;
        if runtime::info().is_none() {
            runtime::init(None)?;
        }
        let path = model_path.as_ref().to_path_buf();
        let model_err = |reason: String| Error::ModelLoad {
            path: path.clone(),
            reason,
        };
        if !path.is_file() {
            return Err(model_err("no such file".into()));
        }
        let threads = config.intra_threads;
        let spin = intra_op_spin_us()?;
        openral_base::priority::check_env().map_err(|e| Error::BadConfig { reason: e.0 })?;
        let built = catch_unwind(AssertUnwindSafe(
            || -> std::result::Result<Session, String> {
                // A short spin (INTRA_OP_SPIN_US): ONNX Runtime's default spin busy-waits on
                // every core after each run, starving the camera's and the policy's threads on a
                // small robot computer; no spin at all puts each worker to sleep between the
                // model's operators and wakes it again, slowing every inference.
                let mut builder = Session::builder()
                    .map_err(ort_err)?
                    .with_optimization_level(GraphOptimizationLevel::Level3)
                    .map_err(ort_err)?
                    .with_intra_op_spinning(spin > 0)
                    .map_err(ort_err)?
                    .with_inter_op_spinning(false)
                    .map_err(ort_err)?;
                if spin > 0 {
                    builder = builder
                        .with_config_entry("session.intra_op.spin_duration_us", spin.to_string())
                        .map_err(ort_err)?;
                }
                if let Some(n) = threads {
                    builder = builder.with_intra_threads(n).map_err(ort_err)?;
                }
                if openral_base::priority::background_nice() > 0 {
                    builder = builder
                        .with_thread_manager(BackgroundThreads)
                        .map_err(ort_err)?;
                }
                builder.commit_from_file(&path).map_err(ort_err)
            },
        ));
        let session = match built {
            Ok(Ok(s)) => s,
            Ok(Err(reason)) => return Err(model_err(reason)),
            Err(_) => return Err(model_err("ONNX Runtime panicked loading the model".into())),
        };
        let layout = match config.engine {
            Engine::NanoDet => validate_nanodet(&session, &config)?,
            Engine::RtDetr => validate_rtdetr(&session, &config)?,
        };
        let pre = Preprocessor::new(config.preprocess.clone())?;
        let input = vec![0.0; config.preprocess.tensor_len()];
        Ok(OnnxDetector {
            session,
            path,
            config,
            layout,
            pre,
            input,
        })
    }

    /// The model file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The configuration it was loaded with.
    pub fn config(&self) -> &DetectorConfig {
        &self.config
    }

    /// Changes the score a detection needs from the next frame on (a planner's goal may ask
    /// for more or fewer detections than the manifest's default).
    ///
    /// # Errors
    /// [`Error::BadConfig`] when `threshold` is not a number in 0..1; nothing changes then.
    pub fn set_score_threshold(&mut self, threshold: f32) -> Result<()> {
        if !(0.0..=1.0).contains(&threshold) {
            return Err(Error::BadConfig {
                reason: format!("score_threshold {threshold} is outside 0..1"),
            });
        }
        self.config.score_threshold = threshold;
        if let Layout::NanoDet { params, .. } = &mut self.layout {
            params.score_threshold = threshold;
        }
        Ok(())
    }

    /// The model's inputs and outputs, as text (names, element types, shapes).
    pub fn describe(&self) -> String {
        describe_model(&self.session)
    }

    /// Detects objects in one frame.
    ///
    /// # Errors
    /// [`Error::BadFrame`]; [`Error::Inference`] when ONNX Runtime fails;
    /// [`Error::ModelMismatch`] when the outputs produced do not have the expected shapes.
    pub fn detect(&mut self, image: &ImageView<'_>) -> Result<DetectOutput> {
        let mut one = self.detect_batch(std::slice::from_ref(image))?;
        Ok(one.swap_remove(0))
    }

    /// Whether the model takes a batch of frames (its image input's first dimension is
    /// dynamic), so that [`detect_batch`](Self::detect_batch) runs them in one inference.
    pub fn takes_batch(&self) -> bool {
        let image = self.input_name();
        self.session
            .inputs()
            .iter()
            .find(|o| o.name() == image)
            .and_then(tensor_of)
            .is_some_and(|(_, shape)| shape.first().is_some_and(|&n| n < 0))
    }

    /// Detects objects in several frames (of one camera or several; any sizes and formats)
    /// with one inference, results in their order. Each result's timings are the batch's.
    ///
    /// # Errors
    /// [`Error::BadConfig`] for no frames, more than [`MAX_BATCH`], or several frames and a
    /// model of one fixed batch ([`takes_batch`](Self::takes_batch)); otherwise as
    /// [`detect`](Self::detect), for the first frame it cannot use.
    pub fn detect_batch(&mut self, images: &[ImageView<'_>]) -> Result<Vec<DetectOutput>> {
        // Preprocessing, inference and decoding are background work: ONNX Runtime's caller
        // share of an inference included (openral_base::priority::run_background).
        openral_base::priority::run_background(|| self.detect_batch_here(images))
    }

    fn detect_batch_here(&mut self, images: &[ImageView<'_>]) -> Result<Vec<DetectOutput>> {
        let n = images.len();
        if n == 0 || n > MAX_BATCH || (n > 1 && !self.takes_batch()) {
            return Err(Error::BadConfig {
                reason: format!(
                    "a batch of {n} frames: a batch holds 1..={MAX_BATCH}, and more than one \
                     needs a model with a dynamic batch dimension (tools/models/dynamic_batch.py)"
                ),
            });
        }
        let t0 = Instant::now();
        let len = self.config.preprocess.tensor_len();
        self.input.resize(n * len, 0.0);
        let mut transforms = Vec::with_capacity(n);
        for (image, slot) in images.iter().zip(self.input.chunks_exact_mut(len)) {
            transforms.push(self.pre.run(image, slot)?);
        }
        let t1 = Instant::now();
        let (w, h) = (self.config.preprocess.width, self.config.preprocess.height);
        let (detections, t2) = match &self.layout {
            Layout::NanoDet { params, .. } => {
                let outputs = run_session(&mut self.session, &self.input, n, w, h, None)?;
                let t2 = Instant::now();
                (nanodet_batch(&outputs, params, images, &transforms)?, t2)
            }
            Layout::RtDetr => {
                // Stretch: ask for boxes in frame pixels directly, as the deploy format intends.
                // Letterbox: boxes in model-input pixels, mapped back through the transform.
                let letterbox = self.config.preprocess.resize == Resize::Letterbox;
                let sizes: Vec<[usize; 2]> = images
                    .iter()
                    .map(|i| {
                        if letterbox {
                            [w, h]
                        } else {
                            [i.width, i.height]
                        }
                    })
                    .collect();
                let outputs = run_session(&mut self.session, &self.input, n, w, h, Some(&sizes))?;
                let t2 = Instant::now();
                // Letterboxed boxes are in model-input pixels: each mapped back through its
                // frame's transform; stretched ones are in frame pixels already.
                let to_frame: Vec<Transform> = transforms
                    .iter()
                    .map(|t| if letterbox { *t } else { Transform::identity() })
                    .collect();
                let threshold = self.config.score_threshold;
                (rtdetr_batch(&outputs, images, &to_frame, threshold)?, t2)
            }
        };
        let t3 = Instant::now();
        let timings = Timings {
            preprocess_us: micros(t1 - t0),
            infer_us: micros(t2 - t1),
            decode_us: micros(t3 - t2),
        };
        Ok(detections
            .into_iter()
            .map(|detections| DetectOutput {
                detections,
                timings,
            })
            .collect())
    }

    /// Runs the model on an already preprocessed `[1, 3, H, W]` input and returns every output
    /// as produced (for recording fixtures and debugging). RT-DETR gets
    /// `orig_target_sizes = (W, H)`, so its boxes are in model-input pixels.
    ///
    /// # Errors
    /// [`Error::BadConfig`] for a wrong input length; [`Error::Inference`].
    pub fn run_raw(&mut self, input: &[f32]) -> Result<Vec<RawOutput>> {
        let (w, h) = (self.config.preprocess.width, self.config.preprocess.height);
        if input.len() != self.config.preprocess.tensor_len() {
            return Err(Error::BadConfig {
                reason: format!(
                    "input holds {} floats, a 1x3x{h}x{w} tensor needs {}",
                    input.len(),
                    self.config.preprocess.tensor_len()
                ),
            });
        }
        let sizes = match self.layout {
            Layout::NanoDet { .. } => None,
            Layout::RtDetr => Some([[w, h]]),
        };
        let outputs = run_session(
            &mut self.session,
            input,
            1,
            w,
            h,
            sizes.as_ref().map(|s| &s[..]),
        )?;
        let mut raw = Vec::with_capacity(outputs.len());
        for (name, value) in &outputs {
            let data = if let Ok((shape, data)) = value.try_extract_tensor::<f32>() {
                (shape.to_vec(), TensorData::F32(data.to_vec()))
            } else if let Ok((shape, data)) = value.try_extract_tensor::<i64>() {
                (shape.to_vec(), TensorData::I64(data.to_vec()))
            } else {
                return Err(Error::Inference(format!(
                    "output {name} is not a float32 or int64 tensor ({:?})",
                    value.dtype()
                )));
            };
            raw.push(RawOutput {
                name: name.to_string(),
                shape: data.0,
                data: data.1,
            });
        }
        Ok(raw)
    }

    /// The name of the model's image input.
    pub fn input_name(&self) -> &str {
        match &self.layout {
            Layout::NanoDet { input, .. } => input,
            Layout::RtDetr => RTDETR_IMAGES,
        }
    }
}

fn check_image_input(o: &Outlet, cfg: &PreprocessConfig) -> bool {
    matches!(tensor_of(o), Some((TensorElementType::Float32, [n, c, h, w]))
        if dim_ok(*n, 1) && dim_ok(*c, 3) && dim_ok(*h, cfg.height) && dim_ok(*w, cfg.width))
}

fn validate_nanodet(session: &Session, config: &DetectorConfig) -> Result<Layout> {
    let params = config.nanodet_params();
    let mismatch = || Error::ModelMismatch {
        expected: nanodet_expected(&params),
        found: describe_model(session),
    };
    if params.num_classes == params.box_columns() {
        return Err(Error::BadConfig {
            reason: format!(
                "num_classes {} equals the box-regression width; outputs cannot be told apart",
                params.num_classes
            ),
        });
    }
    let [input] = session.inputs() else {
        return Err(mismatch());
    };
    if !check_image_input(input, &config.preprocess) {
        return Err(mismatch());
    }
    let points = params.points();
    let mut seen_scores = vec![false; points.len()];
    let mut seen_boxes = vec![false; points.len()];
    if session.outputs().len() != 2 * points.len() {
        return Err(mismatch());
    }
    for o in session.outputs() {
        let Some((TensorElementType::Float32, [b, n, c])) = tensor_of(o) else {
            return Err(mismatch());
        };
        if !dim_ok(*b, 1) {
            return Err(mismatch());
        }
        // Dynamic dimensions are resolved by the produced shapes at the first run.
        if *n < 0 || *c < 0 {
            continue;
        }
        let Some(level) = points.iter().position(|&p| dim_ok(*n, p)) else {
            return Err(mismatch());
        };
        let seen = if dim_ok(*c, params.num_classes) {
            &mut seen_scores[level]
        } else if dim_ok(*c, params.box_columns()) {
            &mut seen_boxes[level]
        } else {
            return Err(mismatch());
        };
        if std::mem::replace(seen, true) {
            return Err(mismatch());
        }
    }
    Ok(Layout::NanoDet {
        input: input.name().to_string(),
        params,
    })
}

fn validate_rtdetr(session: &Session, config: &DetectorConfig) -> Result<Layout> {
    let cfg = &config.preprocess;
    let expected = format!(
        "RT-DETR deploy format: inputs {RTDETR_IMAGES} float32 [1, 3, {}, {}] and \
         {RTDETR_SIZES} int64 [1, 2]; outputs {RTDETR_LABELS} int64 [1, Q], \
         {RTDETR_BOXES} float32 [1, Q, 4], {RTDETR_SCORES} float32 [1, Q]",
        cfg.height, cfg.width
    );
    let mismatch = || Error::ModelMismatch {
        expected: expected.clone(),
        found: describe_model(session),
    };
    let input = |name: &str| session.inputs().iter().find(|o| o.name() == name);
    let output = |name: &str| session.outputs().iter().find(|o| o.name() == name);
    if session.inputs().len() != 2 {
        return Err(mismatch());
    }
    let images_ok = input(RTDETR_IMAGES).is_some_and(|o| check_image_input(o, cfg));
    let sizes_ok = input(RTDETR_SIZES).is_some_and(|o| {
        matches!(tensor_of(o), Some((TensorElementType::Int64, [n, two])) if dim_ok(*n, 1) && dim_ok(*two, 2))
    });
    let labels_ok = output(RTDETR_LABELS).is_some_and(
        |o| matches!(tensor_of(o), Some((TensorElementType::Int64, [n, _])) if dim_ok(*n, 1)),
    );
    let boxes_ok = output(RTDETR_BOXES).is_some_and(|o| {
        matches!(tensor_of(o), Some((TensorElementType::Float32, [n, _, four])) if dim_ok(*n, 1) && dim_ok(*four, 4))
    });
    let scores_ok = output(RTDETR_SCORES).is_some_and(
        |o| matches!(tensor_of(o), Some((TensorElementType::Float32, [n, _])) if dim_ok(*n, 1)),
    );
    if images_ok && sizes_ok && labels_ok && boxes_ok && scores_ok {
        Ok(Layout::RtDetr)
    } else {
        Err(mismatch())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_spin_is_the_environments_within_bounds_and_anything_else_is_refused() {
        assert_eq!(spin_from(None).unwrap(), INTRA_OP_SPIN_US);
        assert_eq!(spin_from(Some("0")).unwrap(), 0);
        assert_eq!(spin_from(Some(" 1000000 ")).unwrap(), 1_000_000);
        for bad in ["10000001", "-5", "fast", ""] {
            let e = spin_from(Some(bad)).unwrap_err();
            assert_eq!(e.code(), "bad_config");
            assert!(e.to_string().contains(INTRA_OP_SPIN_ENV), "{bad}: {e}");
        }
    }
}
