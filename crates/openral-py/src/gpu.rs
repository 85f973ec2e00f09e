//! `openral._native` GPU tier: NVRTC probes, CUDA frames from the bus, the preprocessing
//! kernel and its device tensor (DLPack). Conversion of `nvmm` / `teebus` types only.

use std::ffi::{c_void, CStr};
use std::sync::Mutex;

use crate::errors;
use numpy::{PyArrayMethods, PyUntypedArrayMethods};
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::{PyCapsule, PyDict};

/// NVRTC as the GPU tier finds it (or, with `path`, loaded from that file or folder):
/// `{"path", "builtins", "version", "archs"}`; raises GpuError saying where it looked.
#[pyfunction]
#[pyo3(signature = (path=None))]
pub fn nvrtc_info(py: Python<'_>, path: Option<std::path::PathBuf>) -> PyResult<Bound<'_, PyDict>> {
    crate::errors::guard(|| {
        let info = py
            .detach(|| match &path {
                Some(p) => nvmm::nvrtc::load_from(p),
                None => nvmm::nvrtc::info(),
            })
            .map_err(errors::gpu)?;
        let d = PyDict::new(py);
        d.set_item("path", info.path.to_string_lossy().to_string())?;
        d.set_item(
            "builtins",
            info.builtins.map(|p| p.to_string_lossy().to_string()),
        )?;
        d.set_item("version", info.version)?;
        d.set_item("archs", info.supported_archs)?;
        Ok(d)
    })
}

/// Compiles the preprocessing kernel to a cubin for `sm_<major><minor>` (no GPU needed);
/// returns its size in bytes.
#[pyfunction]
pub fn compile_kernel(py: Python<'_>, major: u32, minor: u32) -> PyResult<usize> {
    crate::errors::guard(|| {
        py.detach(|| nvmm::nvrtc::compile_cubin((major, minor)))
            .map(|c| c.len())
            .map_err(errors::gpu)
    })
}

/// The CUDA device as the GPU tier opens it: `{"ordinal", "name", "compute_capability",
/// "context"}` (the primary context's raw handle); raises GpuError where there is none.
#[pyfunction]
#[pyo3(signature = (ordinal))]
pub fn gpu_info(py: Python<'_>, ordinal: usize) -> PyResult<Bound<'_, PyDict>> {
    crate::errors::guard(|| {
        let gpu = py
            .detach(|| nvmm::Gpu::open(ordinal))
            .map_err(errors::gpu)?;
        let d = PyDict::new(py);
        d.set_item("ordinal", gpu.ordinal())?;
        d.set_item("name", gpu.name())?;
        d.set_item("compute_capability", gpu.compute_capability())?;
        d.set_item("context", gpu.cu_context())?;
        Ok(d)
    })
}

/// The driver's CUDA version and its devices: `("13.0", [(ordinal, name, (major, minor),
/// total_bytes), ...])`; raises GpuError without a driver.
#[pyfunction]
#[allow(clippy::type_complexity)]
pub fn cuda_devices(py: Python<'_>) -> PyResult<(String, Vec<(usize, String, (u32, u32), usize)>)> {
    crate::errors::guard(|| {
        let ((major, minor), devs) = py.detach(nvmm::devices).map_err(errors::gpu)?;
        Ok((
            format!("{major}.{minor}"),
            devs.into_iter()
                .map(|d| (d.ordinal, d.name, d.compute_capability, d.total_memory))
                .collect(),
        ))
    })
}

/// Whether the CUDA driver library can be loaded (loads nothing for good).
#[pyfunction]
pub fn cuda_driver_present() -> bool {
    nvmm::driver_present()
}

/// A frame in CUDA device memory, mapped (`GST_MAP_CUDA`) while this object (or a tensor made
/// from it) lives. `planes` gives each plane's device pointer and pitch.
#[pyclass(module = "openral._native", frozen)]
pub struct CudaFrame {
    pub(crate) frame: nvmm::DeviceFrame,
}

impl CudaFrame {
    /// A bus's device frame, keeping `gpu` (the bus's primary context) retained while it lives.
    pub(crate) fn new(frame: teebus::CudaFrame, gpu: Option<nvmm::Gpu>) -> CudaFrame {
        CudaFrame {
            frame: nvmm::DeviceFrame::new(frame, gpu),
        }
    }

    fn inner(&self) -> &teebus::CudaFrame {
        self.frame.frame()
    }
}

#[pymethods]
impl CudaFrame {
    /// Per-source sequence number.
    #[getter]
    fn seq(&self) -> u64 {
        self.inner().seq
    }
    /// Presentation timestamp in ns, if any.
    #[getter]
    fn pts_ns(&self) -> Option<u64> {
        self.inner().pts_ns
    }
    /// Capture time, ns since the Unix epoch.
    #[getter]
    fn capture_ns(&self) -> u64 {
        self.inner().capture_ns
    }
    #[getter]
    fn width(&self) -> u32 {
        self.inner().width
    }
    #[getter]
    fn height(&self) -> u32 {
        self.inner().height
    }
    /// Pixel format name.
    #[getter]
    fn format(&self) -> &'static str {
        self.inner().format.as_str()
    }
    /// How an NV12 frame's samples read as RGB, from its caps: `"bt709 limited"`,
    /// `"bt601 full"`, ... (what the GPU kernel and a CPU branch's `videoconvert` both use).
    #[getter]
    fn colorimetry(&self) -> String {
        self.inner().colorimetry.to_string()
    }
    /// CUDA device ordinal.
    #[getter]
    fn device(&self) -> i32 {
        self.inner().device
    }
    #[getter]
    fn sensor_id(&self) -> &str {
        &self.inner().sensor_id
    }
    /// `[(device_ptr, pitch), ...]`, one per plane.
    #[getter]
    fn planes(&self) -> Vec<(u64, usize)> {
        (0..self.inner().n_planes())
            .map(|i| (self.inner().plane_ptr(i), self.inner().pitch(i)))
            .collect()
    }
    fn __repr__(&self) -> String {
        format!(
            "CudaFrame(seq={}, {}x{} {}, device={}, planes={})",
            self.inner().seq,
            self.inner().width,
            self.inner().height,
            self.inner().format.as_str(),
            self.inner().device,
            self.inner().n_planes()
        )
    }
}

const DLTENSOR: &CStr = c"dltensor";

/// Capsule destructor: frees the DLManagedTensor unless a consumer took it (and renamed the
/// capsule to "used_dltensor", as the DLPack protocol says).
unsafe extern "C" fn dlpack_capsule_destructor(capsule: *mut ffi::PyObject) {
    // SAFETY: called by Python with our capsule; the name check tells whether it was consumed.
    unsafe {
        if ffi::PyCapsule_IsValid(capsule, DLTENSOR.as_ptr()) == 1 {
            let ptr = ffi::PyCapsule_GetPointer(capsule, DLTENSOR.as_ptr())
                .cast::<nvmm::dlpack::DLManagedTensor>();
            if !ptr.is_null() {
                if let Some(del) = (*ptr).deleter {
                    del(ptr);
                }
            }
        }
        // Otherwise a consumer took it (renamed "used_dltensor") and owns the deleter call.
    }
}

/// The preprocessed `[1, 3, H, W]` tensor on the GPU. Exports through DLPack (`torch.from_dlpack`,
/// `cupy.from_dlpack`) and as a raw device pointer (ONNX Runtime IoBinding). It keeps the source
/// frame mapped until it is released, so the frame's memory is never reused under the kernel.
#[pyclass(module = "openral._native", frozen)]
pub struct DeviceTensor {
    inner: nvmm::DeviceTensor,
    gpu: nvmm::Gpu,
    stream: u64,
    frame: Mutex<Option<Py<CudaFrame>>>,
}

#[pymethods]
impl DeviceTensor {
    /// Device pointer of element 0.
    #[getter]
    fn ptr(&self) -> u64 {
        self.inner.ptr()
    }
    /// `(1, 3, H, W)`.
    #[getter]
    fn shape(&self) -> (i64, i64, i64, i64) {
        let s = self.inner.shape();
        (s[0], s[1], s[2], s[3])
    }
    /// `"float32"` or `"float16"`.
    #[getter]
    fn dtype(&self) -> &'static str {
        self.inner.dtype().as_str()
    }
    #[getter]
    fn nbytes(&self) -> usize {
        self.inner.num_bytes()
    }
    #[getter]
    fn device(&self) -> usize {
        self.inner.device()
    }
    /// The CUDA stream the kernel was launched on (raw handle; 0 = legacy default).
    #[getter]
    fn stream(&self) -> u64 {
        self.stream
    }
    /// `(kDLCUDA, device)`.
    fn __dlpack_device__(&self) -> (i32, i32) {
        (nvmm::dlpack::KDL_CUDA, self.inner.device() as i32)
    }
    /// A `"dltensor"` capsule over the device memory (no copy). `stream` is the consumer's
    /// stream: where it differs from the launch stream, the launch stream is synchronised first.
    #[pyo3(signature = (*, stream=None, max_version=None, dl_device=None, copy=None))]
    fn __dlpack__<'py>(
        &self,
        py: Python<'py>,
        stream: Option<i64>,
        max_version: Option<(i64, i64)>,
        dl_device: Option<(i32, i32)>,
        copy: Option<bool>,
    ) -> PyResult<Bound<'py, PyAny>> {
        crate::errors::guard(|| {
            let _ = max_version; // we export the v0.8 ABI (unversioned "dltensor"), which every consumer reads
            if copy == Some(true) {
                return Err(pyo3::exceptions::PyBufferError::new_err(
                    "DeviceTensor exports in place only (copy=True is not supported)",
                ));
            }
            if let Some((kind, dev)) = dl_device {
                if kind != nvmm::dlpack::KDL_CUDA || dev != self.inner.device() as i32 {
                    return Err(pyo3::exceptions::PyBufferError::new_err(format!(
                        "the tensor lives on CUDA device {}, not ({kind}, {dev})",
                        self.inner.device()
                    )));
                }
            }
            // DLPack: None and 1 name the legacy default stream (our 0); -1 asks for no sync.
            let same = match stream {
                Some(-1) => true,
                None | Some(1) => self.stream == 0,
                Some(s) => s as u64 == self.stream,
            };
            if !same {
                let s = self.stream;
                py.detach(|| {
                    self.gpu.bind()?;
                    nvmm::gpu::synchronize_stream(s)
                })
                .map_err(errors::gpu)?;
            }
            let raw = self.inner.to_dlpack().into_raw();
            // SAFETY: a fresh DLManagedTensor; the capsule's destructor releases it unless a
            // consumer renames the capsule and takes ownership.
            unsafe {
                let cap = ffi::PyCapsule_New(
                    raw.cast::<c_void>(),
                    DLTENSOR.as_ptr(),
                    Some(dlpack_capsule_destructor),
                );
                if cap.is_null() {
                    if let Some(del) = (*raw).deleter {
                        del(raw);
                    }
                    return Err(PyErr::fetch(py));
                }
                Ok(Bound::from_owned_ptr(py, cap)
                    .cast_into::<PyCapsule>()?
                    .into_any())
            }
        })
    }
    /// Copies the tensor to the host as a numpy array (for checks and debugging: the GPU tier
    /// itself never does this).
    fn to_numpy<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        crate::errors::guard(|| {
            let shape = self.inner.shape().map(|d| d as usize);
            match self.inner.dtype() {
                nvmm::DType::F32 => {
                    let v = py
                        .detach(|| self.inner.to_host_f32())
                        .map_err(errors::gpu)?;
                    let a = numpy::PyArray1::from_vec(py, v);
                    Ok(a.reshape(shape)?.into_any())
                }
                nvmm::DType::F16 => {
                    let v = py
                        .detach(|| self.inner.to_host_f16())
                        .map_err(errors::gpu)?;
                    let a = numpy::PyArray1::from_vec(py, v);
                    let a = a.reshape(shape)?.into_any();
                    a.call_method1("view", ("float16",))
                }
            }
        })
    }
    /// Lets the source frame go (its memory may then be reused by the pipeline). Called by
    /// the GPU runner once the engine has finished reading the tensor.
    fn release_frame(&self) {
        if let Ok(mut f) = self.frame.lock() {
            f.take();
        }
    }
    fn __repr__(&self) -> String {
        let s = self.inner.shape();
        format!(
            "DeviceTensor([{}, {}, {}, {}], {}, cuda:{}, ptr={:#x})",
            s[0],
            s[1],
            s[2],
            s[3],
            self.inner.dtype().as_str(),
            self.inner.device(),
            self.inner.ptr()
        )
    }
}

/// The NVRTC preprocessing kernel loaded on a GPU (its primary context), with the manifest's
/// preprocessing parameters.
#[pyclass(module = "openral._native", frozen)]
pub struct GpuPreprocessor {
    inner: Mutex<nvmm::Preprocessor>,
    gpu: nvmm::Gpu,
}

/// A host frame's format by name, one the kernel reads.
fn surface_format(name: &str) -> PyResult<nvmm::PixelFormat> {
    nvmm::PixelFormat::parse(name)
        .ok()
        .filter(|f| nvmm::KERNEL_FORMATS.contains(f))
        .ok_or_else(|| {
            errors::gpu(nvmm::Error::Unsupported(format!(
                "the kernel cannot read {name} frames"
            )))
        })
}

#[pymethods]
impl GpuPreprocessor {
    #[new]
    #[pyo3(signature = (config, dtype, device))]
    fn new(
        py: Python<'_>,
        config: &crate::detect::Preprocess,
        dtype: &str,
        device: usize,
    ) -> PyResult<Self> {
        crate::errors::guard(|| {
            let cfg = &config.inner;
            let dtype = nvmm::DType::parse(dtype).map_err(errors::gpu)?;
            let params = nvmm::PreprocessParams::from_config(cfg, dtype);
            let (gpu, pre) = py
                .detach(|| {
                    let gpu = nvmm::Gpu::open(device)?;
                    let pre = nvmm::Preprocessor::new(&gpu, params)?;
                    Ok::<_, nvmm::Error>((gpu, pre))
                })
                .map_err(errors::gpu)?;
            Ok(GpuPreprocessor {
                inner: Mutex::new(pre),
                gpu,
            })
        })
    }

    /// Device name and compute capability.
    #[getter]
    fn device_name(&self) -> String {
        self.gpu.name().to_string()
    }
    #[getter]
    fn compute_capability(&self) -> (u32, u32) {
        self.gpu.compute_capability()
    }
    /// The raw primary context the kernel runs in (what the bus must share with GStreamer).
    #[getter]
    fn context(&self) -> u64 {
        self.gpu.cu_context()
    }
    /// `"cubin sm_XY"` or `"ptx compute_XY"`.
    #[getter]
    fn build(&self) -> PyResult<String> {
        crate::errors::guard(|| {
            let pre = self.lock()?;
            Ok(match pre.build() {
                nvmm::KernelBuild::Cubin((a, b)) => format!("cubin sm_{a}{b}"),
                nvmm::KernelBuild::Ptx((a, b)) => format!("ptx compute_{a}{b}"),
            })
        })
    }

    /// Model-to-frame mapping `(scale_x, scale_y, pad_x, pad_y)` for a `width x height` frame.
    fn transform_for(&self, width: usize, height: usize) -> PyResult<(f32, f32, f32, f32)> {
        crate::errors::guard(|| {
            let t = self.lock()?.transform_for(width, height);
            Ok(crate::detect::transform_tuple(t))
        })
    }

    /// Launches the kernel on `frame` (in place, on `stream`: a stream object such as
    /// `torch.cuda.current_stream()`, or 0/None for the legacy default stream) and returns
    /// the output tensor, which keeps the frame mapped. While the tensor is held, later runs
    /// write other buffers (at most `nvmm::MAX_OUTPUTS` in all).
    #[pyo3(signature = (frame, stream=None))]
    fn run(
        &self,
        py: Python<'_>,
        frame: Py<CudaFrame>,
        stream: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<DeviceTensor> {
        crate::errors::guard(|| {
            let stream = stream_arg(stream)?;
            // The frame stays mapped while the returned tensor holds it.
            let tensor = self.on_frame(py, frame.get(), stream, |pre, surface, s| {
                pre.run(surface, s).cloned()
            })?;
            Ok(DeviceTensor {
                inner: tensor,
                gpu: self.gpu.clone(),
                stream,
                frame: Mutex::new(Some(frame)),
            })
        })
    }

    /// Launches the kernel on `frame` as `run` does, writing the caller's device memory `dst`
    /// (a raw pointer, `nbytes` long: a C-contiguous `[1, 3, H, W]` tensor of the kernel's
    /// dtype, e.g. `t.data_ptr()` and `t.nbytes` of a recorded CUDA graph's input) instead of
    /// the preprocessor's own output, so the model reads the frame's tensor with no copy. The
    /// driver is asked that `dst` is device memory of this GPU holding `nbytes`; anything else
    /// is refused. Keep `frame` until `stream` has passed the launch (the GPU tier holds it
    /// until the detections are back).
    #[pyo3(signature = (frame, dst, nbytes, stream=None))]
    fn run_into(
        &self,
        py: Python<'_>,
        frame: &CudaFrame,
        dst: u64,
        nbytes: usize,
        stream: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        crate::errors::guard(|| {
            let stream = stream_arg(stream)?;
            // The caller keeps the frame (and so its mapping) until the launch ran.
            self.on_frame(py, frame, stream, |pre, surface, s| {
                pre.run_into(surface, s, dst, nbytes)
            })
        })
    }

    /// Runs the kernel on a host frame uploaded first (tests and the copy-path baseline):
    /// `frame` is HxWxC uint8 (RGB/BGR/RGBA/BGRA/RGBx/BGRx by `input_format`).
    #[pyo3(signature = (frame, input_format, stream=None))]
    fn run_host(
        &self,
        py: Python<'_>,
        frame: numpy::PyReadonlyArray3<'_, u8>,
        input_format: &str,
        stream: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<DeviceTensor> {
        crate::errors::guard(|| {
            let stream = stream_arg(stream)?;
            let fmt = surface_format(input_format)?;
            let shape = frame.shape().to_vec();
            let bytes = frame.as_slice().map_err(|e| {
                errors::detector_bad_argument(format!("frame is not contiguous: {e}"))
            })?;
            let channels = nvmm::bytes_per_pixel(fmt).map_err(errors::gpu)?;
            if shape[2] != channels {
                return Err(errors::detector_bad_argument(format!(
                    "a {input_format} frame has {channels} channels, this one {}",
                    shape[2]
                )));
            }
            let tensor = py
                .detach(|| {
                    let mut pre = self
                        .inner
                        .lock()
                        .map_err(|_| nvmm::Error::Cuda("preprocessor lock poisoned".into()))?;
                    // SAFETY: a stream handle from the caller, in the primary context.
                    let s = unsafe { nvmm::Stream::from_raw(stream) };
                    pre.run_host(bytes, shape[1], shape[0], fmt, s).cloned()
                })
                .map_err(errors::gpu)?;
            Ok(DeviceTensor {
                inner: tensor,
                gpu: self.gpu.clone(),
                stream,
                frame: Mutex::new(None),
            })
        })
    }
}

/// A CUDA stream from Python: `None` or `0` (the legacy default stream), `1` / `2` (the legacy
/// and per-thread default streams), or a stream object — torch's (`.cuda_stream`), CuPy's
/// (`.ptr`), or one speaking the `__cuda_stream__` protocol. Any other raw integer is refused:
/// a made-up handle given to the driver is undefined behaviour, not an error.
pub(crate) fn stream_arg(obj: Option<&Bound<'_, PyAny>>) -> PyResult<u64> {
    let bad = |why: String| errors::gpu(nvmm::Error::Unsupported(why));
    let Some(obj) = obj.filter(|o| !o.is_none()) else {
        return Ok(0);
    };
    if let Ok(raw) = obj.extract::<i128>() {
        return match raw {
            0..=2 => Ok(raw as u64),
            _ => Err(bad(format!(
                "stream {raw:#x}: a raw stream handle is not accepted (it cannot be checked); \
                 pass the stream object (torch.cuda.Stream, cupy.cuda.Stream, or one with \
                 __cuda_stream__), or 0 for the default stream"
            ))),
        };
    }
    let handle = if obj.hasattr("__cuda_stream__")? {
        let (_version, handle): (i64, u64) = obj.call_method0("__cuda_stream__")?.extract()?;
        handle
    } else if obj.hasattr("cuda_stream")? {
        obj.getattr("cuda_stream")?.extract::<u64>()?
    } else if obj.hasattr("ptr")? {
        obj.getattr("ptr")?.extract::<u64>()?
    } else {
        let ty = obj.get_type().name()?.to_string();
        return Err(bad(format!(
            "stream: a {ty} is not a CUDA stream (torch.cuda.Stream, cupy.cuda.Stream, an \
             object with __cuda_stream__, or 0)"
        )));
    };
    Ok(handle)
}

impl GpuPreprocessor {
    /// `work` on the preprocessor, `frame`'s surface and `stream` (a handle `stream_arg`
    /// checked), with the GIL released; the caller keeps `frame` mapped until the work's launch
    /// has run on `stream`.
    fn on_frame<T: Send>(
        &self,
        py: Python<'_>,
        frame: &CudaFrame,
        stream: u64,
        work: impl FnOnce(&mut nvmm::Preprocessor, &nvmm::GpuSurface, nvmm::Stream) -> nvmm::Result<T>
            + Send,
    ) -> PyResult<T> {
        let f = &frame.frame;
        py.detach(|| {
            // SAFETY: the caller keeps the frame, and so its mapping, while the work reads it.
            let surface = unsafe { f.surface() }?;
            let mut pre = self
                .inner
                .lock()
                .map_err(|_| nvmm::Error::Cuda("preprocessor lock poisoned".into()))?;
            // SAFETY: a stream handle from the caller, in the primary context.
            let s = unsafe { nvmm::Stream::from_raw(stream) };
            work(&mut pre, &surface, s)
        })
        .map_err(errors::gpu)
    }

    fn lock(&self) -> PyResult<std::sync::MutexGuard<'_, nvmm::Preprocessor>> {
        self.inner
            .lock()
            .map_err(|_| errors::gpu(nvmm::Error::Cuda("preprocessor lock poisoned".into())))
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(nvrtc_info, m)?)?;
    m.add_function(wrap_pyfunction!(compile_kernel, m)?)?;
    m.add_function(wrap_pyfunction!(gpu_info, m)?)?;
    m.add_function(wrap_pyfunction!(cuda_driver_present, m)?)?;
    m.add_function(wrap_pyfunction!(cuda_devices, m)?)?;
    m.add_class::<CudaFrame>()?;
    m.add_class::<DeviceTensor>()?;
    m.add_class::<GpuPreprocessor>()?;
    Ok(())
}
