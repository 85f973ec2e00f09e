//! The bus's value types as Python classes: `BranchSpec` is `teebus::BranchSpec` itself
//! (frozen, keyword arguments, every default `BranchSpec::new`'s) and `Source` is
//! `teebus::SourceSpec` (built by its static methods, defaults `teebus::defaults::source`'s),
//! so a spec crosses the border as one object, not as a dict or a list of positional
//! arguments. Adding a source is a `SourceSpec` arm and its constructor here.

use crate::convert::{dim, format, AnyInt};
use crate::errors;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};
use std::path::PathBuf;
use teebus::defaults::BRANCH_FORMAT;
use teebus::{Memory, Resize};

/// What a consumer wants from the camera.
///
/// Attributes:
///     name: Unique on the bus (letters, digits, ``_ - .``).
///     format: Pixel format delivered (``RGB``, ``BGR``, ``RGBA``, ``BGRA``, ``RGBx``, ``BGRx``,
///         ``GRAY8``, ``NV12``, ``I420``), or ``JPEG``: each frame compressed in the branch
///         (``jpegenc``), its ``array`` the JPEG's bytes.
///     width: Delivered width (with ``height``); ``None`` keeps the source size.
///     height: Delivered height.
///     max_fps: At most this many frames per second; ``None`` for every frame.
///     queue_depth: Frames the branch holds before dropping the oldest (in its leaky queue, or its
///         appsink where it has none).
///     resize: ``stretch`` or ``letterbox`` (black borders, aspect kept).
///     memory: ``system`` (CPU memory, :class:`Frame`) or ``cuda`` (device memory,
///         :class:`CudaFrame`: planes as device pointers, for the GPU tier). On a CUDA bus a
///         ``cuda`` branch shares the bus's device frame (its ``device_format``, source size;
///         the GPU resizes); on a system-memory bus it uploads once in its own branch (needs
///         ``cuda_device``).
///     jpeg_quality: JPEG quality (1..100) of a ``JPEG`` branch (``DEFAULT_JPEG_QUALITY``
///         unless given; ``None`` means the same).
///     convert: When a system branch without ``max_fps`` on a system-memory bus converts:
///         ``on_pull`` (the default: the frame a consumer takes, on its thread, when it pulls;
///         the newest frame for a slow consumer, none converted unread; holds up to
///         ``queue_depth`` of the source's buffers) or ``on_arrival`` (every frame, on the
///         branch's own thread, behind its queue; past the queue it holds the converter's
///         frames, not the source's).
///
/// Names are read case-insensitively and kept canonical (``format="rgb"`` reads back
/// ``"RGB"``); a name that is none of the choices is a ``SpecError`` naming them. The rest
/// (name characters, sizes, depth) is checked when the branch is attached.
#[pyclass(module = "openral._native", name = "BranchSpec", frozen, eq)]
#[derive(Clone, Debug, PartialEq)]
pub struct BranchSpec {
    pub(crate) inner: teebus::BranchSpec,
}

impl BranchSpec {
    pub(crate) fn from_native(inner: &teebus::BranchSpec) -> BranchSpec {
        BranchSpec {
            inner: inner.clone(),
        }
    }
}

#[pymethods]
impl BranchSpec {
    #[new]
    #[pyo3(signature = (
        name, format = None, width = None, height = None, max_fps = None, queue_depth = None,
        resize = None, memory = None, jpeg_quality = None, convert = None,
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        name: String,
        format: Option<&str>,
        width: Option<AnyInt>,
        height: Option<AnyInt>,
        max_fps: Option<f64>,
        queue_depth: Option<AnyInt>,
        resize: Option<&str>,
        memory: Option<&str>,
        jpeg_quality: Option<AnyInt>,
        convert: Option<&str>,
    ) -> PyResult<BranchSpec> {
        let mut s = teebus::BranchSpec::new(name, format.map_or(Ok(BRANCH_FORMAT), self::format)?);
        s.width = dim("width", width)?;
        s.height = dim("height", height)?;
        s.max_fps = max_fps;
        if let Some(d) = dim("queue_depth", queue_depth)? {
            s.queue_depth = d;
        }
        if let Some(r) = resize {
            s.resize = Resize::parse(r).map_err(errors::bus)?;
        }
        if let Some(m) = memory {
            s.memory = Memory::parse(m).map_err(errors::bus)?;
        }
        if let Some(q) = dim("jpeg_quality", jpeg_quality)? {
            s.jpeg_quality = u8::try_from(q).map_err(|_| {
                errors::bus(teebus::Error::Spec(format!(
                    "branch '{}': jpeg_quality {q} is invalid (1..=100)",
                    s.name
                )))
            })?;
        }
        if let Some(c) = convert {
            s.convert = teebus::Convert::parse(c).map_err(errors::bus)?;
        }
        Ok(BranchSpec { inner: s })
    }

    #[getter]
    fn name(&self) -> &str {
        &self.inner.name
    }
    #[getter]
    fn format(&self) -> &'static str {
        self.inner.format.as_str()
    }
    #[getter]
    fn width(&self) -> Option<u32> {
        self.inner.width
    }
    #[getter]
    fn height(&self) -> Option<u32> {
        self.inner.height
    }
    #[getter]
    fn max_fps(&self) -> Option<f64> {
        self.inner.max_fps
    }
    #[getter]
    fn queue_depth(&self) -> u32 {
        self.inner.queue_depth
    }
    #[getter]
    fn resize(&self) -> &'static str {
        self.inner.resize.as_str()
    }
    #[getter]
    fn memory(&self) -> &'static str {
        self.inner.memory.as_str()
    }
    #[getter]
    fn jpeg_quality(&self) -> u8 {
        self.inner.jpeg_quality
    }
    #[getter]
    fn convert(&self) -> &'static str {
        self.inner.convert.as_str()
    }

    /// A copy with the given fields changed (as `dataclasses.replace` does).
    #[pyo3(signature = (**changes))]
    fn replace<'py>(
        &self,
        py: Python<'py>,
        changes: Option<&Bound<'py, PyDict>>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let kw = PyDict::new(py);
        for (k, v) in self.fields(py)? {
            kw.set_item(k, v)?;
        }
        if let Some(c) = changes {
            for (k, v) in c.iter() {
                let key: String = k.extract()?;
                if !kw.contains(&key)? {
                    return Err(pyo3::exceptions::PyTypeError::new_err(format!(
                        "BranchSpec has no field '{key}'"
                    )));
                }
                kw.set_item(key, v)?;
            }
        }
        let cls = py.get_type::<BranchSpec>();
        cls.call((), Some(&kw))
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let parts: PyResult<Vec<String>> = self
            .fields(py)?
            .into_iter()
            .map(|(k, v)| Ok(format!("{k}={}", v.repr()?)))
            .collect();
        Ok(format!("BranchSpec({})", parts?.join(", ")))
    }

    fn __hash__(&self, py: Python<'_>) -> PyResult<isize> {
        let t = PyTuple::new(py, self.fields(py)?.into_iter().map(|(_, v)| v))?;
        t.hash()
    }

    /// `(name, format, width, height, max_fps, queue_depth, resize, memory, jpeg_quality,
    /// convert)`:
    /// what pickling rebuilds the spec from.
    fn __getnewargs__<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyTuple>> {
        PyTuple::new(py, self.fields(py)?.into_iter().map(|(_, v)| v))
    }
}

impl BranchSpec {
    /// The fields in declaration order, as Python values.
    fn fields<'py>(&self, py: Python<'py>) -> PyResult<Vec<(&'static str, Bound<'py, PyAny>)>> {
        let s = &self.inner;
        Ok(vec![
            ("name", s.name.clone().into_pyobject(py)?.into_any()),
            ("format", s.format.as_str().into_pyobject(py)?.into_any()),
            ("width", s.width.into_pyobject(py)?.into_any()),
            ("height", s.height.into_pyobject(py)?.into_any()),
            ("max_fps", s.max_fps.into_pyobject(py)?.into_any()),
            ("queue_depth", s.queue_depth.into_pyobject(py)?.into_any()),
            ("resize", s.resize.as_str().into_pyobject(py)?.into_any()),
            ("memory", s.memory.as_str().into_pyobject(py)?.into_any()),
            ("jpeg_quality", s.jpeg_quality.into_pyobject(py)?.into_any()),
            ("convert", s.convert.as_str().into_pyobject(py)?.into_any()),
        ])
    }
}

/// The quality a JPEG branch encodes at unless its spec says otherwise (teebus's).
pub const DEFAULT_JPEG_QUALITY: u8 = teebus::defaults::DEFAULT_JPEG_QUALITY;

/// Where a bus reads frames from: `teebus::SourceSpec` itself. Build one with the static
/// methods; an argument left out (or `None`) takes teebus's default (`teebus::defaults::source`).
///
/// Attributes:
///     kind: ``test_pattern``, ``uri`` (a file is a ``file://`` URI), ``v4l2``, ``images``,
///         ``mcap`` or ``appsrc``.
///     params: The source's parameters (a new dict each time).
///
/// A file or image that is not there is a ``SourceError`` (code ``source_not_found``) when the
/// source is built; sizes, rates and patterns are checked when a bus is built on it.
#[pyclass(module = "openral._native", name = "Source", frozen, eq)]
#[derive(Clone, Debug, PartialEq)]
pub struct Source {
    pub(crate) inner: teebus::SourceSpec,
}

fn need_size(what: &str, v: AnyInt) -> PyResult<u32> {
    Ok(dim(what, Some(v))?.unwrap_or_default())
}

fn wrap(r: teebus::Result<teebus::SourceSpec>) -> PyResult<Source> {
    r.map(|inner| Source { inner }).map_err(errors::bus)
}

#[pymethods]
impl Source {
    /// GStreamer's live test pattern (``videotestsrc is-live=true``) in ``format`` (on a CUDA
    /// bus: drawn in the bus's ``device_format``, so that the upload is its one copy).
    #[staticmethod]
    #[pyo3(signature = (width = None, height = None, fps = None, *, pattern = None, format = None))]
    fn test_pattern(
        width: Option<AnyInt>,
        height: Option<AnyInt>,
        fps: Option<f64>,
        pattern: Option<String>,
        format: Option<&str>,
    ) -> PyResult<Source> {
        let format = format.map(self::format).transpose()?;
        Ok(Source {
            inner: teebus::SourceSpec::test_pattern(
                dim("width", width)?,
                dim("height", height)?,
                fps,
                pattern.as_deref(),
                format,
            ),
        })
    }

    /// A media file, decoded and played in real time; ``loop`` restarts it at the end.
    #[staticmethod]
    #[pyo3(signature = (path, r#loop = false))]
    fn file(path: PathBuf, r#loop: bool) -> PyResult<Source> {
        wrap(teebus::SourceSpec::file(path, r#loop))
    }

    /// Any URI GStreamer can decode: ``rtsp://`` (live, reconnects), ``http://``, ``file://``.
    ///
    /// ``live`` says whether it is a camera (frames in real time, no clock sync, reconnect on
    /// loss); by default it is inferred from the scheme (rtsp, udp, srt, ... are live), so pass
    /// ``live=True`` for an HTTP (MJPEG) camera.
    #[staticmethod]
    #[pyo3(signature = (uri, r#loop = false, live = None))]
    fn uri(uri: String, r#loop: bool, live: Option<bool>) -> Source {
        Source {
            inner: teebus::SourceSpec::uri(uri, r#loop, live),
        }
    }

    /// An RTSP camera (same as :meth:`uri`).
    #[staticmethod]
    fn rtsp(uri: String) -> Source {
        Self::uri(uri, false, None)
    }

    /// A V4L2 capture device (raw or MJPEG).
    #[staticmethod]
    #[pyo3(signature = (device = None, *, width = None, height = None, fps = None))]
    fn v4l2(
        device: Option<String>,
        width: Option<AnyInt>,
        height: Option<AnyInt>,
        fps: Option<f64>,
    ) -> PyResult<Source> {
        Ok(Source {
            inner: teebus::SourceSpec::v4l2(
                device.as_deref(),
                dim("width", width)?,
                dim("height", height)?,
                fps,
            ),
        })
    }

    /// Still images (a folder, or a list of files and folders) played as a live stream, each
    /// decoded once (to RGB; on a CUDA bus to its ``device_format``).
    #[staticmethod]
    #[pyo3(signature = (paths_or_dir, fps = None, *, width = None, height = None, r#loop = None))]
    fn images(
        paths_or_dir: &Bound<'_, PyAny>,
        fps: Option<f64>,
        width: Option<AnyInt>,
        height: Option<AnyInt>,
        r#loop: Option<bool>,
    ) -> PyResult<Source> {
        // One path (str or os.PathLike), or a sequence of them.
        let paths: Vec<PathBuf> = match paths_or_dir.extract::<PathBuf>() {
            Ok(one) => vec![one],
            Err(_) => paths_or_dir.extract()?,
        };
        wrap(teebus::SourceSpec::images(
            &paths,
            fps,
            dim("width", width)?,
            dim("height", height)?,
            r#loop,
        ))
    }

    /// A recording played back as a live camera: the images of one MCAP topic
    /// (``sensor_msgs/CompressedImage`` JPEG/PNG or ``sensor_msgs/Image``; ``None``: the first
    /// image topic), paced by their header stamps divided by ``rate``. Frames keep their
    /// recorded capture time unless ``recorded_stamps`` is false. What ``openral run --record``
    /// and ``ros2 bag record`` (MCAP storage) write.
    ///
    /// ``start_paused`` holds the replay before its first frame (``ros2 bag play
    /// --start-paused``) until :meth:`CameraBus.resume_replay`: consumers attached meanwhile
    /// (a detector that takes seconds to load) see every frame.
    #[staticmethod]
    #[pyo3(signature = (path, topic = None, r#loop = false, rate = None, *, recorded_stamps = None, start_paused = false))]
    fn mcap(
        path: PathBuf,
        topic: Option<String>,
        r#loop: bool,
        rate: Option<f64>,
        recorded_stamps: Option<bool>,
        start_paused: bool,
    ) -> Source {
        Source {
            inner: teebus::SourceSpec::mcap(
                path,
                topic,
                r#loop,
                rate,
                recorded_stamps,
                start_paused,
            ),
        }
    }

    /// Frames pushed from Python with :meth:`CameraBus.push` (simulation, replay).
    #[staticmethod]
    #[pyo3(signature = (width, height, fps = None, format = None))]
    fn appsrc(
        width: AnyInt,
        height: AnyInt,
        fps: Option<f64>,
        format: Option<&str>,
    ) -> PyResult<Source> {
        let format = format.map(self::format).transpose()?;
        Ok(Source {
            inner: teebus::SourceSpec::appsrc(
                need_size("width", width)?,
                need_size("height", height)?,
                fps,
                format,
            ),
        })
    }

    /// The embedded default: bundled real photos played as a live camera.
    #[staticmethod]
    #[pyo3(signature = (fps = None))]
    fn default(py: Python<'_>, fps: Option<f64>) -> PyResult<Source> {
        wrap(teebus::SourceSpec::default_photos(
            &default_photos_dir(py)?,
            fps,
        ))
    }

    /// Parses a command-line source: ``default``, ``test[:WxH@FPS]``, ``v4l2:/dev/video0``,
    /// ``images:DIR[@FPS]``, a URI, an ``.mcap`` recording (``FILE.mcap[#TOPIC]``), a file, or
    /// a folder of images.
    #[staticmethod]
    fn parse(py: Python<'_>, text: &str) -> PyResult<Source> {
        let dir = default_photos_dir(py)?;
        wrap(teebus::SourceSpec::parse(text, &dir))
    }

    #[getter]
    fn kind(&self) -> &'static str {
        self.inner.kind()
    }

    #[getter]
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let d = PyDict::new(py);
        use teebus::SourceSpec as S;
        match &self.inner {
            S::TestPattern {
                width,
                height,
                fps,
                pattern,
                format,
            } => {
                d.set_item("width", width)?;
                d.set_item("height", height)?;
                d.set_item("fps", fps)?;
                d.set_item("pattern", pattern)?;
                d.set_item("format", format.as_str())?;
            }
            S::Uri { uri, looping, live } => {
                d.set_item("uri", uri)?;
                d.set_item("loop", looping)?;
                d.set_item("live", live)?;
            }
            S::V4l2 {
                device,
                width,
                height,
                fps,
            } => {
                d.set_item("device", device)?;
                d.set_item("width", width)?;
                d.set_item("height", height)?;
                d.set_item("fps", fps)?;
            }
            S::Images {
                paths,
                fps,
                width,
                height,
                looping,
            } => {
                d.set_item("paths", paths)?;
                d.set_item("fps", fps)?;
                d.set_item("width", width)?;
                d.set_item("height", height)?;
                d.set_item("loop", looping)?;
            }
            S::Mcap {
                path,
                topic,
                looping,
                rate,
                recorded_stamps,
                start_paused,
            } => {
                d.set_item("path", path)?;
                d.set_item("topic", topic)?;
                d.set_item("loop", looping)?;
                d.set_item("rate", rate)?;
                d.set_item("recorded_stamps", recorded_stamps)?;
                d.set_item("start_paused", start_paused)?;
            }
            S::AppSrc {
                width,
                height,
                fps,
                format,
            } => {
                d.set_item("width", width)?;
                d.set_item("height", height)?;
                d.set_item("fps", fps)?;
                d.set_item("format", format.as_str())?;
            }
        }
        Ok(d)
    }

    /// This recording held before its first frame (or not): the same source otherwise.
    /// Only an ``mcap`` source has a replay to hold (SpecError for the others).
    fn with_start_paused(&self, paused: bool) -> PyResult<Source> {
        let mut inner = self.inner.clone();
        match &mut inner {
            teebus::SourceSpec::Mcap { start_paused, .. } => {
                *start_paused = paused;
                Ok(Source { inner })
            }
            other => Err(errors::bus(teebus::Error::Spec(format!(
                "a {} source has no replay to hold",
                other.kind()
            )))),
        }
    }

    /// A short human description, the bus's own; a bus describes its source with
    /// :attr:`CameraBus.source_description`.
    fn describe(&self) -> String {
        self.inner.describe()
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let params = self.params(py)?;
        let parts: PyResult<Vec<String>> = params
            .iter()
            .map(|(k, v)| Ok(format!("{}={}", k.str()?, v.repr()?)))
            .collect();
        Ok(format!("Source.{}({})", self.kind(), parts?.join(", ")))
    }

    fn __hash__(&self, py: Python<'_>) -> PyResult<isize> {
        self.__repr__(py)?.into_pyobject(py)?.hash()
    }
}

/// The bundled photos the embedded default plays (the package's `default_photos_dir()`).
fn default_photos_dir(py: Python<'_>) -> PyResult<PathBuf> {
    py.import("openral.bus")?
        .getattr("default_photos_dir")?
        .call0()?
        .extract()
}

/// How a bus runs: the settings of `teebus::PipelineOptions` a caller chooses, each defaulting
/// to teebus's (`PipelineOptions::default`). `CameraBus` builds one from its keyword arguments
/// and reads its own defaults from `BusOptions()`.
///
/// Attributes:
///     sensor_id: The camera's identifier, carried by every frame.
///     policy_format: Pixel format of the policy and observability legs (with
///         ``policy_memory`` cuda, of the observability leg only).
///     policy_memory: What the policy leg delivers: ``system`` (host frames in
///         ``policy_format``) or, on a CUDA bus, ``cuda`` (the device frame as the tee carries
///         it, read with ``latest_cuda``).
///     observability_fps: Rate of the observability leg (``None``: every frame).
///     reconnect: Rebuild a failed source with backoff (``None``: for live sources).
///     start_timeout: Seconds ``start`` waits for the first frame.
///     memory: What the tee carries: ``system`` or ``cuda``.
///     device_format: A CUDA bus's device pixel format (``NV12``, ``RGBA``, ...).
#[pyclass(module = "openral._native", name = "BusOptions", frozen, eq)]
#[derive(Clone, Debug, PartialEq)]
pub struct BusOptions {
    sensor_id: String,
    policy_format: teebus::PixelFormat,
    policy_memory: Memory,
    observability_fps: Option<f64>,
    reconnect: Option<bool>,
    start_timeout: std::time::Duration,
    memory: Memory,
    device_format: teebus::PixelFormat,
}

impl BusOptions {
    /// teebus's options with these settings (the rest at their defaults).
    pub(crate) fn pipeline(&self) -> teebus::PipelineOptions {
        teebus::PipelineOptions {
            sensor_id: self.sensor_id.clone(),
            policy_format: self.policy_format,
            policy_memory: self.policy_memory,
            observability_fps: self.observability_fps,
            reconnect: self.reconnect,
            start_timeout: self.start_timeout,
            memory: self.memory,
            device_format: self.device_format,
            ..teebus::PipelineOptions::default()
        }
    }
}

#[pymethods]
impl BusOptions {
    #[new]
    #[pyo3(signature = (
        *, sensor_id = None, policy_format = None, policy_memory = None,
        observability_fps = teebus::PipelineOptions::default().observability_fps,
        reconnect = None, start_timeout = None, memory = None, device_format = None,
    ))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        sensor_id: Option<String>,
        policy_format: Option<&str>,
        policy_memory: Option<&str>,
        observability_fps: Option<f64>,
        reconnect: Option<bool>,
        start_timeout: Option<f64>,
        memory: Option<&str>,
        device_format: Option<&str>,
    ) -> PyResult<BusOptions> {
        let d = teebus::PipelineOptions::default();
        Ok(BusOptions {
            sensor_id: sensor_id.unwrap_or(d.sensor_id),
            policy_format: policy_format.map_or(Ok(d.policy_format), format)?,
            policy_memory: policy_memory.map_or(Ok(d.policy_memory), |m| {
                Memory::parse(m).map_err(|e| match e {
                    teebus::Error::Spec(why) => {
                        errors::bus(teebus::Error::Spec(format!("policy_memory: {why}")))
                    }
                    e => errors::bus(e),
                })
            })?,
            observability_fps,
            reconnect,
            start_timeout: match start_timeout {
                Some(s) => teebus::wait_time("start_timeout", s).map_err(errors::bus)?,
                None => d.start_timeout,
            },
            memory: memory.map_or(Ok(d.memory), |m| Memory::parse(m).map_err(errors::bus))?,
            device_format: device_format.map_or(Ok(d.device_format), format)?,
        })
    }

    #[getter]
    fn sensor_id(&self) -> &str {
        &self.sensor_id
    }
    #[getter]
    fn policy_format(&self) -> &'static str {
        self.policy_format.as_str()
    }
    #[getter]
    fn policy_memory(&self) -> &'static str {
        self.policy_memory.as_str()
    }
    #[getter]
    fn observability_fps(&self) -> Option<f64> {
        self.observability_fps
    }
    #[getter]
    fn reconnect(&self) -> Option<bool> {
        self.reconnect
    }
    #[getter]
    fn start_timeout(&self) -> f64 {
        self.start_timeout.as_secs_f64()
    }
    #[getter]
    fn memory(&self) -> &'static str {
        self.memory.as_str()
    }
    #[getter]
    fn device_format(&self) -> &'static str {
        self.device_format.as_str()
    }

    fn __repr__(&self) -> String {
        format!(
            "BusOptions(sensor_id={:?}, policy_format={:?}, policy_memory={:?}, \
             observability_fps={}, reconnect={}, start_timeout={}, memory={:?}, \
             device_format={:?})",
            self.sensor_id,
            self.policy_format.as_str(),
            self.policy_memory.as_str(),
            self.observability_fps
                .map_or("None".into(), |f| f.to_string()),
            self.reconnect
                .map_or("None", |r| if r { "True" } else { "False" }),
            self.start_timeout.as_secs_f64(),
            self.memory.as_str(),
            self.device_format.as_str(),
        )
    }
}
