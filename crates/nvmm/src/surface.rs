//! `GpuSurface`: a frame that lies in device memory, described without owning or copying it.
//!
//! A surface is a device pointer plus per-plane pitch and offset, the frame size, the pixel
//! format and the CUDA device ordinal. It comes from a `memory:CUDAMemory` buffer mapped with
//! `GST_MAP_CUDA` ([`GpuSurface::from_video_frame_planes`] with the frame's `data[]`/`stride[]`),
//! from an NVMM `NvBufSurface` ([`GpuSurface::from_nvbufsurface_bytes`]), or from any CUDA
//! allocation ([`GpuSurface::packed`], [`GpuSurface::nv12`]). Constructors are `unsafe`: the
//! caller promises the memory stays valid and unchanged while the surface is in use, which no
//! check here can prove.

use crate::error::{Error, Result};

/// Pixel layouts the preprocessing kernel reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SurfaceFormat {
    /// 3 bytes: R, G, B.
    Rgb,
    /// 3 bytes: B, G, R.
    Bgr,
    /// 4 bytes: R, G, B, A (alpha ignored).
    Rgba,
    /// 4 bytes: B, G, R, A (alpha ignored).
    Bgra,
    /// 4 bytes: R, G, B, padding.
    Rgbx,
    /// 4 bytes: B, G, R, padding.
    Bgrx,
    /// 8-bit Y plane, then an interleaved U/V plane at half resolution (4:2:0), BT.601
    /// limited range.
    Nv12,
}

impl SurfaceFormat {
    /// Every format, for tests and tables.
    pub const ALL: [SurfaceFormat; 7] = [
        SurfaceFormat::Rgb,
        SurfaceFormat::Bgr,
        SurfaceFormat::Rgba,
        SurfaceFormat::Bgra,
        SurfaceFormat::Rgbx,
        SurfaceFormat::Bgrx,
        SurfaceFormat::Nv12,
    ];

    /// Parses GStreamer's names (`RGB`, `BGR`, `RGBA`, `BGRA`, `RGBx`, `BGRx`, `NV12`),
    /// case-insensitively.
    pub fn parse(name: &str) -> Option<SurfaceFormat> {
        Some(match name.to_ascii_lowercase().as_str() {
            "rgb" => SurfaceFormat::Rgb,
            "bgr" => SurfaceFormat::Bgr,
            "rgba" => SurfaceFormat::Rgba,
            "bgra" => SurfaceFormat::Bgra,
            "rgbx" => SurfaceFormat::Rgbx,
            "bgrx" => SurfaceFormat::Bgrx,
            "nv12" => SurfaceFormat::Nv12,
            _ => return None,
        })
    }

    /// GStreamer's name of the format.
    pub fn name(self) -> &'static str {
        match self {
            SurfaceFormat::Rgb => "RGB",
            SurfaceFormat::Bgr => "BGR",
            SurfaceFormat::Rgba => "RGBA",
            SurfaceFormat::Bgra => "BGRA",
            SurfaceFormat::Rgbx => "RGBx",
            SurfaceFormat::Bgrx => "BGRx",
            SurfaceFormat::Nv12 => "NV12",
        }
    }

    /// Number of planes (1, or 2 for NV12).
    pub fn num_planes(self) -> usize {
        match self {
            SurfaceFormat::Nv12 => 2,
            _ => 1,
        }
    }

    /// Bytes per pixel of plane 0 (3, 4, or 1 for NV12's luma).
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            SurfaceFormat::Rgb | SurfaceFormat::Bgr => 3,
            SurfaceFormat::Nv12 => 1,
            _ => 4,
        }
    }

    /// `(bytes per row, rows)` that plane `plane` of a `width x height` frame occupies.
    pub fn plane_size(self, plane: usize, width: usize, height: usize) -> (usize, usize) {
        match (self, plane) {
            // Chroma of odd sizes covers the last column/row too.
            (SurfaceFormat::Nv12, 1) => (width.div_ceil(2) * 2, height.div_ceil(2)),
            _ => (width * self.bytes_per_pixel(), height),
        }
    }

    /// The kernel's code for the format (`FMT_*` in kernel.cu).
    pub(crate) fn kernel_code(self) -> i32 {
        match self {
            SurfaceFormat::Rgb => 0,
            SurfaceFormat::Bgr => 1,
            SurfaceFormat::Rgba => 2,
            SurfaceFormat::Bgra => 3,
            SurfaceFormat::Rgbx => 4,
            SurfaceFormat::Bgrx => 5,
            SurfaceFormat::Nv12 => 6,
        }
    }
}

/// Checks a frame's geometry: non-empty, within the kernel's 32-bit coordinates, and every
/// plane's pitch at least one row. Shared by device surfaces and host frames.
pub(crate) fn check_geometry(
    width: usize,
    height: usize,
    format: SurfaceFormat,
    pitch: &[usize],
) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::BadSurface(format!("empty frame {width}x{height}")));
    }
    if width > i32::MAX as usize / 4 || height > i32::MAX as usize / 4 {
        return Err(Error::BadSurface(format!(
            "frame {width}x{height} is too large"
        )));
    }
    if pitch.len() < format.num_planes() {
        return Err(Error::BadSurface(format!(
            "{} needs {} plane pitches, got {}",
            format.name(),
            format.num_planes(),
            pitch.len()
        )));
    }
    for (plane, &p) in pitch.iter().enumerate().take(format.num_planes()) {
        let (row, _) = format.plane_size(plane, width, height);
        if p < row {
            return Err(Error::BadSurface(format!(
                "plane {plane} pitch {p} is shorter than a row of {width} {} pixels ({row} bytes)",
                format.name()
            )));
        }
        if p > i32::MAX as usize {
            return Err(Error::BadSurface(format!(
                "plane {plane} pitch {p} is too large"
            )));
        }
    }
    Ok(())
}

/// A frame in device memory: pointer, planes, size, format, device. Borrowed, never owned.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct GpuSurface {
    device_ptr: u64,
    width: u32,
    height: u32,
    format: SurfaceFormat,
    pitch: [u32; 4],
    plane_offset: [u64; 4],
    gpu_id: u32,
}

impl GpuSurface {
    /// A surface from its parts. Plane `i` starts at `device_ptr + plane_offset[i]` (wrapping
    /// arithmetic, so a plane may lie below plane 0) with row pitch `pitch[i]` in bytes.
    ///
    /// # Safety
    /// Every plane must be readable device memory (or memory the device can address, such as
    /// mapped pinned host memory) of at least `pitch * (rows - 1) + row bytes`, on CUDA device
    /// `gpu_id`, and stay valid and unwritten while this surface is in use.
    ///
    /// # Errors
    /// [`Error::BadSurface`] for an empty frame, a missing plane, a null pointer or a pitch
    /// shorter than a row.
    pub unsafe fn from_raw_parts(
        device_ptr: u64,
        width: usize,
        height: usize,
        format: SurfaceFormat,
        pitch: &[usize],
        plane_offset: &[u64],
        gpu_id: u32,
    ) -> Result<Self> {
        check_geometry(width, height, format, pitch)?;
        let planes = format.num_planes();
        if plane_offset.len() < planes {
            return Err(Error::BadSurface(format!(
                "{} needs {planes} plane offsets, got {}",
                format.name(),
                plane_offset.len()
            )));
        }
        if device_ptr == 0 {
            return Err(Error::BadSurface("null device pointer".into()));
        }
        let mut surface = GpuSurface {
            device_ptr,
            width: width as u32,
            height: height as u32,
            format,
            pitch: [0; 4],
            plane_offset: [0; 4],
            gpu_id,
        };
        for i in 0..planes {
            surface.pitch[i] = pitch[i] as u32;
            surface.plane_offset[i] = plane_offset[i];
            if surface.plane_ptr(i) == 0 {
                return Err(Error::BadSurface(format!("plane {i} pointer is null")));
            }
        }
        Ok(surface)
    }

    /// A single-plane packed frame (RGB, BGR, RGBA, BGRA, RGBx, BGRx).
    ///
    /// # Safety
    /// As [`GpuSurface::from_raw_parts`].
    ///
    /// # Errors
    /// As [`GpuSurface::from_raw_parts`]; [`Error::Unsupported`] for NV12.
    pub unsafe fn packed(
        device_ptr: u64,
        width: usize,
        height: usize,
        pitch: usize,
        format: SurfaceFormat,
        gpu_id: u32,
    ) -> Result<Self> {
        if format == SurfaceFormat::Nv12 {
            return Err(Error::Unsupported(
                "NV12 has two planes: use GpuSurface::nv12".into(),
            ));
        }
        GpuSurface::from_raw_parts(device_ptr, width, height, format, &[pitch], &[0], gpu_id)
    }

    /// An NV12 frame: a Y plane and an interleaved UV plane, each with its own pitch.
    ///
    /// # Safety
    /// As [`GpuSurface::from_raw_parts`].
    ///
    /// # Errors
    /// As [`GpuSurface::from_raw_parts`].
    pub unsafe fn nv12(
        y_ptr: u64,
        y_pitch: usize,
        uv_ptr: u64,
        uv_pitch: usize,
        width: usize,
        height: usize,
        gpu_id: u32,
    ) -> Result<Self> {
        GpuSurface::from_raw_parts(
            y_ptr,
            width,
            height,
            SurfaceFormat::Nv12,
            &[y_pitch, uv_pitch],
            &[0, uv_ptr.wrapping_sub(y_ptr)],
            gpu_id,
        )
    }

    /// A frame from the `data[]` / `stride[]` arrays of a `GstVideoFrame` that was mapped with
    /// `GST_MAP_READ | GST_MAP_CUDA` (then `data[i]` is the `CUdeviceptr` of plane `i`).
    ///
    /// # Safety
    /// As [`GpuSurface::from_raw_parts`]: keep the frame mapped while the surface is in use.
    ///
    /// # Errors
    /// As [`GpuSurface::from_raw_parts`]; [`Error::BadSurface`] for a negative stride.
    pub unsafe fn from_video_frame_planes(
        data: &[u64],
        stride: &[i32],
        width: usize,
        height: usize,
        format: SurfaceFormat,
        gpu_id: u32,
    ) -> Result<Self> {
        let planes = format.num_planes();
        if data.len() < planes || stride.len() < planes {
            return Err(Error::BadSurface(format!(
                "{} needs {planes} planes, the frame has {} pointers and {} strides",
                format.name(),
                data.len(),
                stride.len()
            )));
        }
        let mut pitch = [0usize; 2];
        let mut offset = [0u64; 2];
        for i in 0..planes {
            pitch[i] = usize::try_from(stride[i]).map_err(|_| {
                Error::BadSurface(format!("plane {i} stride {} is negative", stride[i]))
            })?;
            offset[i] = data[i].wrapping_sub(data[0]);
        }
        GpuSurface::from_raw_parts(
            data[0],
            width,
            height,
            format,
            &pitch[..planes],
            &offset[..planes],
            gpu_id,
        )
    }

    /// Start of plane 0.
    pub fn device_ptr(&self) -> u64 {
        self.device_ptr
    }

    /// Start of plane `plane`.
    pub fn plane_ptr(&self, plane: usize) -> u64 {
        self.device_ptr
            .wrapping_add(self.plane_offset.get(plane).copied().unwrap_or(0))
    }

    /// Row pitch of plane `plane` in bytes (0 for a plane the format lacks).
    pub fn pitch(&self, plane: usize) -> usize {
        self.pitch.get(plane).copied().unwrap_or(0) as usize
    }

    /// Offset of plane `plane` from plane 0, in bytes (wrapping).
    pub fn plane_offset(&self, plane: usize) -> u64 {
        self.plane_offset.get(plane).copied().unwrap_or(0)
    }

    /// Bytes that plane `plane` spans from its start: `pitch * (rows - 1) + row bytes`.
    pub fn plane_extent(&self, plane: usize) -> usize {
        let (row, rows) = self
            .format
            .plane_size(plane, self.width as usize, self.height as usize);
        self.pitch(plane) * (rows - 1) + row
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width as usize
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height as usize
    }

    /// Pixel format.
    pub fn format(&self) -> SurfaceFormat {
        self.format
    }

    /// CUDA device ordinal the memory belongs to.
    pub fn gpu_id(&self) -> u32 {
        self.gpu_id
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nv12_planes_and_extents() {
        // SAFETY: the surface is only inspected, never read through.
        let s = unsafe { GpuSurface::nv12(0x1000, 64, 0x1000 + 64 * 5, 64, 5, 5, 0) }
            .expect("valid nv12");
        assert_eq!(s.plane_ptr(1), 0x1000 + 320);
        assert_eq!(s.plane_extent(0), 64 * 4 + 5);
        // 3 chroma rows of 3 UV pairs.
        assert_eq!(s.plane_extent(1), 64 * 2 + 6);
        // UV below Y works too (wrapping offsets).
        let s = unsafe { GpuSurface::nv12(0x9000, 8, 0x1000, 8, 4, 4, 0) }.expect("valid nv12");
        assert_eq!(s.plane_ptr(1), 0x1000);
    }

    #[test]
    fn rejects_short_pitch_and_null() {
        let r = unsafe { GpuSurface::packed(0x1000, 10, 2, 39, SurfaceFormat::Rgba, 0) };
        assert!(matches!(r, Err(Error::BadSurface(_))));
        let r = unsafe { GpuSurface::packed(0, 10, 2, 40, SurfaceFormat::Rgba, 0) };
        assert!(matches!(r, Err(Error::BadSurface(_))));
        let r = unsafe { GpuSurface::packed(0x1000, 10, 2, 40, SurfaceFormat::Nv12, 0) };
        assert!(matches!(r, Err(Error::Unsupported(_))));
        let r = unsafe {
            GpuSurface::from_video_frame_planes(&[0x1000], &[-40], 10, 2, SurfaceFormat::Rgba, 0)
        };
        assert!(matches!(r, Err(Error::BadSurface(_))));
    }

    #[test]
    fn parse_round_trips() {
        for f in SurfaceFormat::ALL {
            assert_eq!(SurfaceFormat::parse(f.name()), Some(f));
        }
    }
}
