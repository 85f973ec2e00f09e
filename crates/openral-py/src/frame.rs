//! Frames between Python and the bus: [`Frame`] (a bus frame as a numpy array, no copy), the
//! borrowed rows `push` and the video writer take, and [`NativeVideoWriter`].

use crate::errors;
use pyo3::buffer::PyUntypedBuffer;
use pyo3::ffi;
use pyo3::prelude::*;
use std::ffi::{c_int, c_void};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// A numpy-like uint8 frame (`HxW` or `HxWxC`, C-contiguous rows) borrowed through the buffer
/// protocol: what `push` and the video writer take.
pub(crate) struct PackedRows {
    buf: PyUntypedBuffer,
    pub(crate) height: usize,
    pub(crate) width: usize,
    pub(crate) channels: usize,
    pub(crate) row_bytes: usize,
    len: usize,
}

impl PackedRows {
    pub(crate) fn get(frame: &Bound<'_, PyAny>) -> PyResult<PackedRows> {
        let bad = |m: String| errors::bus(teebus::Error::Frame(m));
        let buf = PyUntypedBuffer::get(frame).map_err(|_| {
            bad(format!(
                "expected a numpy uint8 array, got {}",
                frame
                    .get_type()
                    .name()
                    .map(|n| n.to_string())
                    .unwrap_or_default()
            ))
        })?;
        let fmt = buf.format().to_string_lossy().to_string();
        if buf.item_size() != 1 || !matches!(fmt.as_str(), "B" | "=B" | "<B" | ">B" | "|B") {
            return Err(bad(format!(
                "expected dtype uint8, got buffer format '{fmt}' with item size {}",
                buf.item_size()
            )));
        }
        let shape = buf.shape().to_vec();
        let strides = buf.strides().to_vec();
        let (h, w, c) = match shape.as_slice() {
            [h, w, c] => (*h, *w, *c),
            [h, w] => (*h, *w, 1),
            _ => return Err(bad(format!("expected an HxWxC array, got shape {shape:?}"))),
        };
        let row_ok = match strides.as_slice() {
            [_, sw, sc] => *sc == 1 && *sw == c as isize,
            [_, sw] => *sw == 1,
            _ => false,
        };
        if !row_ok || strides[0] < (w * c) as isize || h == 0 {
            return Err(bad(format!(
                "expected C-contiguous rows (use numpy.ascontiguousarray), got strides {strides:?}"
            )));
        }
        let row_bytes = strides[0] as usize;
        let len = row_bytes * (h - 1) + w * c;
        Ok(PackedRows {
            buf,
            height: h,
            width: w,
            channels: c,
            row_bytes,
            len,
        })
    }

    pub(crate) fn data(&self) -> &[u8] {
        // SAFETY: the buffer stays acquired (and its exporter alive) while `self` lives; `len`
        // bytes exist, as the shape and strides checked in `get` guarantee.
        unsafe { std::slice::from_raw_parts(self.buf.buf_ptr() as *const u8, self.len) }
    }
}

/// An MP4 written from frames with their capture times (`teebus::VideoWriter`).
#[pyclass(module = "openral._native")]
pub struct NativeVideoWriter {
    inner: Mutex<teebus::VideoWriter>,
}

#[pymethods]
impl NativeVideoWriter {
    #[new]
    fn new(
        py: Python<'_>,
        path: PathBuf,
        width: u32,
        height: u32,
        format: &str,
        fragment_ms: u32,
    ) -> PyResult<Self> {
        crate::errors::guard(|| {
            let format = teebus::PixelFormat::parse(format).map_err(errors::bus)?;
            let w = py
                .detach(|| teebus::VideoWriter::create(&path, width, height, format, fragment_ms))
                .map_err(errors::bus)?;
            Ok(NativeVideoWriter {
                inner: Mutex::new(w),
            })
        })
    }

    /// Writes an HxWxC uint8 frame; False when its capture time is not after the last one's.
    fn write(&self, py: Python<'_>, frame: &Bound<'_, PyAny>, capture_ns: u64) -> PyResult<bool> {
        crate::errors::guard(|| {
            let rows = PackedRows::get(frame)?;
            let data = rows.data();
            let dims = (rows.height, rows.width, rows.channels);
            let row_bytes = rows.row_bytes;
            let r = py.detach(|| {
                self.inner
                    .lock()
                    .map_err(|_| teebus::Error::State("the video writer is poisoned".into()))?
                    .write(data, dims, row_bytes, capture_ns)
            });
            drop(rows);
            r.map_err(errors::bus)
        })
    }

    /// Ends the file (waits for the muxer, at most 10 s). Idempotent.
    fn finish(&self, py: Python<'_>) -> PyResult<()> {
        crate::errors::guard(|| {
            py.detach(|| {
                self.inner
                    .lock()
                    .map_err(|_| teebus::Error::State("the video writer is poisoned".into()))?
                    .finish()
            })
            .map_err(errors::bus)
        })
    }

    #[getter]
    fn frames(&self) -> u64 {
        self.inner.lock().map(|w| w.frames()).unwrap_or(0)
    }

    /// Frames dropped before the encoder because it fell a second behind.
    #[getter]
    fn dropped(&self) -> u64 {
        self.inner.lock().map(|w| w.dropped()).unwrap_or(0)
    }
}

/// A video frame; exposes its pixels through the buffer protocol (read-only, no copy).
#[pyclass(module = "openral._native", frozen)]
pub struct Frame {
    inner: Arc<teebus::Frame>,
    shape: [ffi::Py_ssize_t; 3],
    strides: [ffi::Py_ssize_t; 3],
    ndim: c_int,
}

impl Frame {
    pub(crate) fn new(inner: teebus::Frame) -> Frame {
        let inner = Arc::new(inner);
        let (shape, strides, ndim) = match inner.format.channels() {
            Some(c) => (
                [inner.height as isize, inner.width as isize, c as isize],
                [inner.stride as isize, c as isize, 1],
                3,
            ),
            None => ([inner.data().len() as isize, 0, 0], [1, 0, 0], 1),
        };
        Frame {
            inner,
            shape,
            strides,
            ndim,
        }
    }
}

#[pymethods]
impl Frame {
    /// A frame made from an HxWxC uint8 array (C-contiguous rows), for pixels that did not come
    /// through a bus: a still, a simulator's render, a test image. The pixels are copied once;
    /// `capture_ns` defaults to now (a frame of unknown time) and `source_size` to the frame's.
    #[new]
    #[pyo3(signature = (pixels, *, format = "RGB", sensor_id = "cam0", seq = 0, capture_ns = None, source_size = None))]
    fn py_new(
        py: Python<'_>,
        pixels: &Bound<'_, PyAny>,
        format: &str,
        sensor_id: &str,
        seq: u64,
        capture_ns: Option<i64>,
        source_size: Option<(u32, u32)>,
    ) -> PyResult<Frame> {
        crate::errors::guard(|| {
            let format = crate::convert::format(format)?;
            let rows = PackedRows::get(pixels)?;
            if format.channels() != Some(rows.channels) {
                return Err(errors::bus(teebus::Error::Frame(format!(
                    "{format} takes {} channel(s), the array has {}",
                    format.channels().unwrap_or(0),
                    rows.channels
                ))));
            }
            let dim = |v: usize| {
                u32::try_from(v)
                    .map_err(|_| errors::bus(teebus::Error::Frame(format!("{v} pixels"))))
            };
            let (w, h) = (dim(rows.width)?, dim(rows.height)?);
            let (sw, sh) = source_size.unwrap_or((w, h));
            let capture_ns = match capture_ns.map(u64::try_from) {
                None => 0,
                Some(Ok(t)) => t,
                Some(Err(_)) => {
                    return Err(errors::bus(teebus::Error::Frame(format!(
                        "capture_ns must be >= 0, got {}",
                        capture_ns.unwrap_or(0)
                    ))))
                }
            };
            let id = teebus::meta::FrameIdentity {
                seq,
                capture_ns,
                source_width: sw,
                source_height: sh,
            };
            let data = rows.data().to_vec();
            let stride = rows.row_bytes;
            let frame = py
                .detach(|| {
                    teebus::Frame::from_pixels(data, w, h, stride, format, id, sensor_id.into())
                })
                .map_err(errors::bus)?;
            Ok(Frame::new(frame))
        })
    }

    /// Per-source sequence number.
    #[getter]
    fn seq(&self) -> u64 {
        self.inner.seq
    }
    /// Presentation timestamp (ns), or None.
    #[getter]
    fn pts_ns(&self) -> Option<u64> {
        self.inner.pts_ns
    }
    /// Capture time, ns since the Unix epoch.
    #[getter]
    fn capture_ns(&self) -> u64 {
        self.inner.capture_ns
    }
    #[getter]
    fn width(&self) -> u32 {
        self.inner.width
    }
    #[getter]
    fn height(&self) -> u32 {
        self.inner.height
    }
    /// Pixel format name ("RGB", ...).
    #[getter]
    fn format(&self) -> &'static str {
        self.inner.format.as_str()
    }
    #[getter]
    fn sensor_id(&self) -> &str {
        &self.inner.sensor_id
    }
    /// Bytes per row of the pixel data.
    #[getter]
    fn stride(&self) -> usize {
        self.inner.stride
    }
    /// Width of the source frame this one was scaled from.
    #[getter]
    fn source_width(&self) -> u32 {
        self.inner.source_width
    }
    /// Height of the source frame this one was scaled from.
    #[getter]
    fn source_height(&self) -> u32 {
        self.inner.source_height
    }
    /// The pixels as a read-only numpy array (HxWxC uint8 for packed formats), without a copy.
    #[getter]
    fn array<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyAny>> {
        crate::errors::guard(|| slf.py().import("numpy")?.getattr("asarray")?.call1((slf,)))
    }

    fn __repr__(&self) -> String {
        format!(
            "Frame(seq={}, {}x{} {}, sensor_id={:?})",
            self.inner.seq,
            self.inner.width,
            self.inner.height,
            self.inner.format,
            &*self.inner.sensor_id
        )
    }

    unsafe fn __getbuffer__(
        slf: Bound<'_, Self>,
        view: *mut ffi::Py_buffer,
        flags: c_int,
    ) -> PyResult<()> {
        if view.is_null() {
            return Err(pyo3::exceptions::PyBufferError::new_err("view is null"));
        }
        if (flags & ffi::PyBUF_WRITABLE) == ffi::PyBUF_WRITABLE {
            return Err(pyo3::exceptions::PyBufferError::new_err(
                "frames are read-only",
            ));
        }
        let this = slf.get();
        let data = this.inner.data();
        let contiguous = this.ndim == 1 || this.strides[0] == this.shape[1] * this.shape[2];
        if (flags & ffi::PyBUF_STRIDES) != ffi::PyBUF_STRIDES && !contiguous {
            return Err(pyo3::exceptions::PyBufferError::new_err(
                "frame rows are padded: request a strided buffer (numpy.asarray does)",
            ));
        }
        // SAFETY: `view` is a valid Py_buffer the interpreter asked us to fill; the pointers we
        // store (data, shape, strides) live inside this frozen object, which the view keeps alive
        // through `obj`.
        unsafe {
            (*view).obj = slf.clone().into_any().into_ptr();
            (*view).buf = data.as_ptr() as *mut c_void;
            (*view).len = data.len() as ffi::Py_ssize_t;
            (*view).readonly = 1;
            (*view).itemsize = 1;
            (*view).format = if (flags & ffi::PyBUF_FORMAT) == ffi::PyBUF_FORMAT {
                c"B".as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).ndim = this.ndim;
            (*view).shape = if (flags & ffi::PyBUF_ND) == ffi::PyBUF_ND {
                this.shape.as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).strides = if (flags & ffi::PyBUF_STRIDES) == ffi::PyBUF_STRIDES {
                this.strides.as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).suboffsets = std::ptr::null_mut();
            (*view).internal = std::ptr::null_mut();
        }
        Ok(())
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {}
}
