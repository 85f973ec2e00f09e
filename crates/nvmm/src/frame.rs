//! [`DeviceFrame`]: a bus frame in CUDA memory together with the GPU whose primary context its
//! memory lives in. GStreamer maps the buffer in that context; holding the [`Gpu`] keeps the
//! context retained while the mapping lives, whoever drops the bus or the branch first.

use crate::error::Result;
use crate::gpu::Gpu;
use crate::surface::GpuSurface;

/// A `memory:CUDAMemory` frame of a bus branch ([`teebus::CudaFrame`], mapped with
/// `GST_MAP_CUDA`) and the GPU it belongs to.
#[derive(Debug)]
pub struct DeviceFrame {
    frame: teebus::CudaFrame,
    /// Keeps the device's primary context retained while the frame's memory is mapped.
    _gpu: Option<Gpu>,
}

impl DeviceFrame {
    /// A frame pulled from a branch of a bus that shares `gpu`'s context (`None` where the bus
    /// has no GPU of ours, e.g. GStreamer's own context).
    pub fn new(frame: teebus::CudaFrame, gpu: Option<Gpu>) -> Self {
        DeviceFrame { frame, _gpu: gpu }
    }

    /// The mapped frame: planes, pitches, size, format, capture time.
    pub fn frame(&self) -> &teebus::CudaFrame {
        &self.frame
    }

    /// The frame as a surface the preprocessing kernel reads.
    ///
    /// # Safety
    /// The surface borrows the frame's memory: keep this `DeviceFrame` alive while
    /// the surface is in use.
    ///
    /// # Errors
    /// As [`GpuSurface::from_cuda_frame`].
    pub unsafe fn surface(&self) -> Result<GpuSurface> {
        GpuSurface::from_cuda_frame(&self.frame)
    }
}
