//! NVMM buffers: a clean-room `#[repr(C)]` layout of the public `NvBufSurface` structs, and a
//! reader that turns one entry of a mapped batch into a [`GpuSurface`].
//!
//! On DeepStream (dGPU) and Jetson, a `video/x-raw(memory:NVMM)` buffer maps (with
//! `gst_buffer_map(READ)`) to the bytes of an `NvBufSurface`: a small header whose
//! `surfaceList` points at `batchSize` `NvBufSurfaceParams`. The layouts below follow the
//! fields documented in the public `nvbufsurface.h` (constants `NVBUF_MAX_PLANES = 4`,
//! `STRUCTURE_PADDING = 4`); C enums are read as `u32` and C `bool` as `u8`, so no byte
//! pattern is invalid on the Rust side. We read copies, never write, and link nothing.
//!
//! ```text
//! NvBufSurface (64 B)            NvBufSurfaceParams (384 B each)
//!   gpuId, batchSize, numFilled    width, height, pitch, colorFormat, layout
//!   isContiguous, memType          bufferDesc, dataSize, dataPtr ──► pixels (device)
//!   surfaceList ─────────────────► planeParams (232 B: num_planes, width/height/pitch/
//!   _reserved[4]                     offset/psize/bytesPerPix[4], _reserved[16])
//!                                  mappedAddr (72 B), paramex, _reserved[3]
//! ```

use std::ffi::c_void;

use crate::error::{Error, Result};
use crate::surface::{plane_size, GpuSurface};
use teebus::PixelFormat;

/// Planes per buffer in the header's fixed arrays.
pub const NVBUF_MAX_PLANES: usize = 4;
/// Reserved pointer slots per structure.
pub const STRUCTURE_PADDING: usize = 4;

/// `NvBufSurfaceColorFormat` values this crate reads (the enum's declaration order).
pub mod color_format {
    /// `NVBUF_COLOR_FORMAT_INVALID`.
    pub const INVALID: u32 = 0;
    /// `NVBUF_COLOR_FORMAT_NV12` (BT.601 limited range).
    pub const NV12: u32 = 6;
    /// `NVBUF_COLOR_FORMAT_NV12_ER` (BT.601 full range; not handled).
    pub const NV12_ER: u32 = 7;
    /// `NVBUF_COLOR_FORMAT_RGBA`.
    pub const RGBA: u32 = 19;
    /// `NVBUF_COLOR_FORMAT_BGRA`.
    pub const BGRA: u32 = 20;
    /// `NVBUF_COLOR_FORMAT_RGBx`.
    pub const RGBX: u32 = 23;
    /// `NVBUF_COLOR_FORMAT_BGRx`.
    pub const BGRX: u32 = 24;
    /// `NVBUF_COLOR_FORMAT_RGB`.
    pub const RGB: u32 = 27;
    /// `NVBUF_COLOR_FORMAT_BGR`.
    pub const BGR: u32 = 28;
}

/// `NvBufSurfaceMemType` values.
pub mod mem_type {
    /// `NVBUF_MEM_DEFAULT`: CUDA device memory on dGPU, a surface array on Jetson.
    pub const DEFAULT: u32 = 0;
    /// `NVBUF_MEM_CUDA_PINNED`: page-locked host memory (device-addressable through UVA).
    pub const CUDA_PINNED: u32 = 1;
    /// `NVBUF_MEM_CUDA_DEVICE`.
    pub const CUDA_DEVICE: u32 = 2;
    /// `NVBUF_MEM_CUDA_UNIFIED`.
    pub const CUDA_UNIFIED: u32 = 3;
    /// `NVBUF_MEM_SURFACE_ARRAY` (Jetson; needs an EGL mapping to reach CUDA).
    pub const SURFACE_ARRAY: u32 = 4;
    /// `NVBUF_MEM_HANDLE` (Jetson).
    pub const HANDLE: u32 = 5;
    /// `NVBUF_MEM_SYSTEM`: `malloc` memory.
    pub const SYSTEM: u32 = 6;
}

/// `NvBufSurfaceLayout`: pitch linear.
pub const NVBUF_LAYOUT_PITCH: u32 = 0;
/// `NvBufSurfaceLayout`: block linear (Jetson hardware surfaces).
pub const NVBUF_LAYOUT_BLOCK_LINEAR: u32 = 1;

/// Per-plane geometry of one buffer (`NvBufSurfacePlaneParams`).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct NvBufSurfacePlaneParams {
    /// Number of planes.
    pub num_planes: u32,
    /// Width of each plane, in pixels of that plane.
    pub width: [u32; NVBUF_MAX_PLANES],
    /// Height of each plane.
    pub height: [u32; NVBUF_MAX_PLANES],
    /// Pitch of each plane in bytes.
    pub pitch: [u32; NVBUF_MAX_PLANES],
    /// Offset of each plane from `dataPtr`, in bytes.
    pub offset: [u32; NVBUF_MAX_PLANES],
    /// Size of each plane in bytes.
    pub psize: [u32; NVBUF_MAX_PLANES],
    /// Bytes per pixel of each plane.
    pub bytes_per_pix: [u32; NVBUF_MAX_PLANES],
    /// Reserved.
    pub _reserved: [*mut c_void; STRUCTURE_PADDING * NVBUF_MAX_PLANES],
}

/// CPU mappings of one buffer (`NvBufSurfaceMappedAddr`); unused here.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct NvBufSurfaceMappedAddr {
    /// CPU address of each plane once mapped with `NvBufSurfaceMap`.
    pub addr: [*mut c_void; NVBUF_MAX_PLANES],
    /// An `EGLImageKHR` once mapped with `NvBufSurfaceMapEglImage`.
    pub egl_image: *mut c_void,
    /// Reserved.
    pub _reserved: [*mut c_void; STRUCTURE_PADDING],
}

/// One buffer of a batch (`NvBufSurfaceParams`).
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct NvBufSurfaceParams {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pitch of plane 0 in bytes.
    pub pitch: u32,
    /// `NvBufSurfaceColorFormat` ([`color_format`]).
    pub color_format: u32,
    /// `NvBufSurfaceLayout` ([`NVBUF_LAYOUT_PITCH`] or block linear).
    pub layout: u32,
    /// DMABUF fd (surface array / handle memory only).
    pub buffer_desc: u64,
    /// Bytes allocated.
    pub data_size: u32,
    /// The allocation (a device pointer for CUDA memory types).
    pub data_ptr: *mut c_void,
    /// Per-plane geometry.
    pub plane_params: NvBufSurfacePlaneParams,
    /// CPU mappings.
    pub mapped_addr: NvBufSurfaceMappedAddr,
    /// `NvBufSurfaceParamsEx *` (newer releases; reserved in older ones).
    pub paramex: *mut c_void,
    /// Reserved.
    pub _reserved: [*mut c_void; STRUCTURE_PADDING - 1],
}

/// The header of a batch (`NvBufSurface`): what a mapped NVMM buffer's bytes hold.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct NvBufSurface {
    /// GPU the batch lives on.
    pub gpu_id: u32,
    /// Buffers allocated in the batch.
    pub batch_size: u32,
    /// Buffers holding valid frames.
    pub num_filled: u32,
    /// C `bool`: the batch is one contiguous allocation.
    pub is_contiguous: u8,
    /// `NvBufSurfaceMemType` ([`mem_type`]).
    pub mem_type: u32,
    /// `batch_size` entries.
    pub surface_list: *mut NvBufSurfaceParams,
    /// Reserved.
    pub _reserved: [*mut c_void; STRUCTURE_PADDING],
}

impl NvBufSurfacePlaneParams {
    /// All fields zero / null.
    pub fn zeroed() -> Self {
        // SAFETY: integers and raw pointers, for which all-zero bytes are valid.
        unsafe { std::mem::zeroed() }
    }
}

impl NvBufSurfaceParams {
    /// All fields zero / null.
    pub fn zeroed() -> Self {
        // SAFETY: integers and raw pointers, for which all-zero bytes are valid.
        unsafe { std::mem::zeroed() }
    }
}

impl NvBufSurface {
    /// All fields zero / null.
    pub fn zeroed() -> Self {
        // SAFETY: integers and raw pointers, for which all-zero bytes are valid.
        unsafe { std::mem::zeroed() }
    }

    /// Copies the header out of a mapped buffer's bytes (any alignment).
    ///
    /// # Errors
    /// [`Error::BadSurface`] if `bytes` is shorter than the header.
    pub fn read_from(bytes: &[u8]) -> Result<Self> {
        let need = std::mem::size_of::<NvBufSurface>();
        if bytes.len() < need {
            return Err(Error::BadSurface(format!(
                "an NvBufSurface is {need} bytes, the mapped buffer holds {}",
                bytes.len()
            )));
        }
        // SAFETY: in bounds (checked), read unaligned, and every bit pattern is a valid value
        // of these integer and raw-pointer fields.
        Ok(unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<NvBufSurface>()) })
    }

    /// Whether the batch's memory is addressable by CUDA kernels on this platform.
    pub fn is_cuda_accessible(&self) -> bool {
        match self.mem_type {
            mem_type::CUDA_DEVICE | mem_type::CUDA_UNIFIED | mem_type::CUDA_PINNED => true,
            // DEFAULT means CUDA device memory on dGPU (x86-64) but a surface array on Jetson.
            mem_type::DEFAULT => cfg!(target_arch = "x86_64"),
            _ => false,
        }
    }
}

/// The [`PixelFormat`] of an `NvBufSurfaceColorFormat`, if the kernel reads it.
pub fn surface_format(color_format: u32) -> Option<PixelFormat> {
    Some(match color_format {
        color_format::NV12 => PixelFormat::Nv12,
        color_format::RGBA => PixelFormat::Rgba,
        color_format::BGRA => PixelFormat::Bgra,
        color_format::RGBX => PixelFormat::Rgbx,
        color_format::BGRX => PixelFormat::Bgrx,
        color_format::RGB => PixelFormat::Rgb,
        color_format::BGR => PixelFormat::Bgr,
        _ => return None,
    })
}

impl GpuSurface {
    /// Reads entry `batch_index` of the `NvBufSurface` that a mapped NVMM buffer's bytes hold.
    /// Copies the header and that one entry; writes nothing.
    ///
    /// # Safety
    /// `bytes` must be a mapped NVMM buffer (its `surfaceList` a live array of `batchSize`
    /// entries), and the buffer must stay mapped while the surface is in use.
    ///
    /// # Errors
    /// [`Error::BadSurface`] for a short buffer, a null list, an index at or past `numFilled`
    /// (or `batchSize`), or an inconsistent entry; [`Error::Unsupported`] for memory CUDA
    /// cannot address directly, block-linear layout, or a colour format the kernel lacks.
    pub unsafe fn from_nvbufsurface_bytes(bytes: &[u8], batch_index: u32) -> Result<GpuSurface> {
        let surface = NvBufSurface::read_from(bytes)?;
        let filled = surface.num_filled.min(surface.batch_size);
        if batch_index >= filled {
            return Err(Error::BadSurface(format!(
                "batch index {batch_index} is out of range: numFilled {} of batchSize {}",
                surface.num_filled, surface.batch_size
            )));
        }
        if surface.surface_list.is_null() {
            return Err(Error::BadSurface("NvBufSurface.surfaceList is null".into()));
        }
        check_mem_type(&surface)?;
        // SAFETY: the caller guarantees `surfaceList` holds `batchSize` entries; the index is
        // below that. Read a copy, unaligned to be safe.
        let params = std::ptr::read_unaligned(surface.surface_list.add(batch_index as usize));
        GpuSurface::from_nvbufsurface_params(&surface, &params)
    }

    /// A surface from an `NvBufSurface` header and one of its entries, already copied out.
    ///
    /// # Safety
    /// `params.dataPtr` must point at the entry's pixels as described, in memory CUDA can
    /// address, valid while the surface is in use.
    ///
    /// # Errors
    /// As [`GpuSurface::from_nvbufsurface_bytes`].
    pub unsafe fn from_nvbufsurface_params(
        surface: &NvBufSurface,
        params: &NvBufSurfaceParams,
    ) -> Result<GpuSurface> {
        check_mem_type(surface)?;
        if params.layout != NVBUF_LAYOUT_PITCH {
            return Err(Error::Unsupported(format!(
                "NvBufSurface layout {} (block linear) is not pitch linear",
                params.layout
            )));
        }
        let format = surface_format(params.color_format).ok_or_else(|| {
            let kernel: Vec<&str> = crate::KERNEL_FORMATS.iter().map(|f| f.as_str()).collect();
            Error::Unsupported(format!(
                "NvBufSurface colour format {} (the kernel reads {})",
                params.color_format,
                kernel.join(", ")
            ))
        })?;
        let pp = &params.plane_params;
        let planes = format.planes();
        if (pp.num_planes as usize) < planes {
            return Err(Error::BadSurface(format!(
                "{} needs {planes} planes, planeParams.num_planes is {}",
                format.as_str(),
                pp.num_planes
            )));
        }
        let pitch: Vec<usize> = pp.pitch[..planes].iter().map(|&p| p as usize).collect();
        let offset: Vec<u64> = pp.offset[..planes].iter().map(|&o| u64::from(o)).collect();
        // Plane extents must fit the allocation when its size is given.
        if params.data_size != 0 {
            for i in 0..planes {
                let (row, rows) =
                    plane_size(format, i, params.width as usize, params.height as usize);
                let end = offset[i] as usize + pitch[i] * rows.saturating_sub(1) + row;
                if end > params.data_size as usize {
                    return Err(Error::BadSurface(format!(
                        "plane {i} ends at byte {end}, past dataSize {}",
                        params.data_size
                    )));
                }
            }
        }
        GpuSurface::from_raw_parts(
            params.data_ptr as u64,
            params.width as usize,
            params.height as usize,
            format,
            &pitch,
            &offset,
            surface.gpu_id,
        )
    }
}

fn check_mem_type(surface: &NvBufSurface) -> Result<()> {
    if surface.is_cuda_accessible() {
        return Ok(());
    }
    let name = match surface.mem_type {
        mem_type::DEFAULT => "DEFAULT (a surface array on this platform)",
        mem_type::SURFACE_ARRAY => "SURFACE_ARRAY",
        mem_type::HANDLE => "HANDLE",
        mem_type::SYSTEM => "SYSTEM",
        _ => "unknown",
    };
    Err(Error::Unsupported(format!(
        "NvBufSurface memType {} ({name}) is not CUDA-addressable; ask upstream for \
         nvbuf-memory-type=cuda-device (or unified)",
        surface.mem_type
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, offset_of, size_of};

    #[test]
    fn layouts_match_the_header() {
        // uint32 num_planes + 6 x uint32[4] = 100, padded to 104, + 16 pointers.
        assert_eq!(size_of::<NvBufSurfacePlaneParams>(), 232);
        assert_eq!(offset_of!(NvBufSurfacePlaneParams, width), 4);
        assert_eq!(offset_of!(NvBufSurfacePlaneParams, pitch), 36);
        assert_eq!(offset_of!(NvBufSurfacePlaneParams, offset), 52);
        assert_eq!(offset_of!(NvBufSurfacePlaneParams, bytes_per_pix), 84);
        assert_eq!(offset_of!(NvBufSurfacePlaneParams, _reserved), 104);

        assert_eq!(size_of::<NvBufSurfaceMappedAddr>(), 72);
        assert_eq!(offset_of!(NvBufSurfaceMappedAddr, egl_image), 32);

        assert_eq!(size_of::<NvBufSurfaceParams>(), 384);
        assert_eq!(offset_of!(NvBufSurfaceParams, color_format), 12);
        assert_eq!(offset_of!(NvBufSurfaceParams, layout), 16);
        assert_eq!(offset_of!(NvBufSurfaceParams, buffer_desc), 24);
        assert_eq!(offset_of!(NvBufSurfaceParams, data_size), 32);
        assert_eq!(offset_of!(NvBufSurfaceParams, data_ptr), 40);
        assert_eq!(offset_of!(NvBufSurfaceParams, plane_params), 48);
        assert_eq!(offset_of!(NvBufSurfaceParams, mapped_addr), 280);
        assert_eq!(offset_of!(NvBufSurfaceParams, paramex), 352);
        assert_eq!(align_of::<NvBufSurfaceParams>(), 8);

        assert_eq!(size_of::<NvBufSurface>(), 64);
        assert_eq!(offset_of!(NvBufSurface, num_filled), 8);
        assert_eq!(offset_of!(NvBufSurface, is_contiguous), 12);
        assert_eq!(offset_of!(NvBufSurface, mem_type), 16);
        assert_eq!(offset_of!(NvBufSurface, surface_list), 24);
        assert_eq!(offset_of!(NvBufSurface, _reserved), 32);
    }

    #[test]
    fn colour_formats() {
        assert_eq!(surface_format(19), Some(PixelFormat::Rgba));
        assert_eq!(surface_format(24), Some(PixelFormat::Bgrx));
        assert_eq!(surface_format(6), Some(PixelFormat::Nv12));
        assert_eq!(surface_format(color_format::NV12_ER), None);
        assert_eq!(surface_format(color_format::INVALID), None);
    }

    fn as_bytes(s: &NvBufSurface) -> &[u8] {
        // SAFETY: a live value viewed as its bytes for the borrow's duration.
        unsafe {
            std::slice::from_raw_parts((s as *const NvBufSurface).cast(), size_of::<NvBufSurface>())
        }
    }

    /// A batch of two 64x48 frames, entry 0 RGBA and entry 1 NV12, at fake device addresses.
    fn batch() -> (NvBufSurface, Vec<NvBufSurfaceParams>) {
        let mut rgba = NvBufSurfaceParams::zeroed();
        rgba.width = 64;
        rgba.height = 48;
        rgba.pitch = 256;
        rgba.color_format = color_format::RGBA;
        rgba.data_size = 256 * 48;
        rgba.data_ptr = 0x7000_0000usize as *mut c_void;
        rgba.plane_params.num_planes = 1;
        rgba.plane_params.pitch[0] = 256;
        let mut nv12 = NvBufSurfaceParams::zeroed();
        nv12.width = 64;
        nv12.height = 48;
        nv12.pitch = 128;
        nv12.color_format = color_format::NV12;
        nv12.data_size = 128 * 48 + 128 * 24;
        nv12.data_ptr = 0x7100_0000usize as *mut c_void;
        nv12.plane_params.num_planes = 2;
        nv12.plane_params.pitch = [128, 128, 0, 0];
        nv12.plane_params.offset = [0, 128 * 48, 0, 0];
        let list = vec![rgba, nv12];
        let mut s = NvBufSurface::zeroed();
        s.gpu_id = 0;
        s.batch_size = 2;
        s.num_filled = 2;
        s.mem_type = mem_type::CUDA_DEVICE;
        (s, list)
    }

    #[test]
    fn reads_entries_of_a_batch() {
        let (mut s, mut list) = batch();
        s.surface_list = list.as_mut_ptr();
        let bytes = as_bytes(&s).to_vec();
        // SAFETY: `list` outlives the reads; no pixel is touched.
        let a = unsafe { GpuSurface::from_nvbufsurface_bytes(&bytes, 0) }.expect("entry 0");
        assert_eq!(
            (a.width(), a.height(), a.format()),
            (64, 48, PixelFormat::Rgba)
        );
        assert_eq!((a.device_ptr(), a.pitch(0)), (0x7000_0000, 256));
        let b = unsafe { GpuSurface::from_nvbufsurface_bytes(&bytes, 1) }.expect("entry 1");
        assert_eq!(b.format(), PixelFormat::Nv12);
        assert_eq!(b.plane_ptr(1), 0x7100_0000 + 128 * 48);
        assert_eq!(b.pitch(1), 128);
        // Misaligned bytes read the same.
        let mut shifted = vec![0u8; 1];
        shifted.extend_from_slice(&bytes);
        let c = unsafe { GpuSurface::from_nvbufsurface_bytes(&shifted[1..], 1) }.expect("entry");
        assert_eq!(b, c);
    }

    #[test]
    fn rejects_what_it_cannot_read() {
        let (s, mut list) = batch();
        let read = |s: &NvBufSurface, list: &mut Vec<NvBufSurfaceParams>, i| {
            let mut s = *s;
            s.surface_list = list.as_mut_ptr();
            // SAFETY: `list` outlives the read; no pixel is touched.
            unsafe { GpuSurface::from_nvbufsurface_bytes(as_bytes(&s), i) }
        };
        assert!(read(&s, &mut list, 0).is_ok());
        assert!(matches!(read(&s, &mut list, 2), Err(Error::BadSurface(_))));
        let mut one = s;
        one.num_filled = 1;
        assert!(matches!(
            read(&one, &mut list, 1),
            Err(Error::BadSurface(_))
        ));
        let mut jetson = s;
        jetson.mem_type = mem_type::SURFACE_ARRAY;
        assert!(matches!(
            read(&jetson, &mut list, 0),
            Err(Error::Unsupported(_))
        ));
        let mut odd = list.clone();
        odd[0].color_format = color_format::NV12_ER;
        let r = read(&s, &mut odd, 0);
        assert!(
            matches!(&r, Err(Error::Unsupported(m)) if m.contains("RGB, BGR, RGBA, BGRA, RGBx, BGRx, NV12")),
            "{r:?}"
        );
        let mut sys = s;
        sys.mem_type = mem_type::SYSTEM;
        assert!(matches!(
            read(&sys, &mut list, 0),
            Err(Error::Unsupported(_))
        ));
        let mut null = s;
        null.surface_list = std::ptr::null_mut();
        // SAFETY: a null list is rejected before any dereference.
        let r = unsafe { GpuSurface::from_nvbufsurface_bytes(as_bytes(&null), 0) };
        assert!(matches!(r, Err(Error::BadSurface(_))));
        let r = unsafe { GpuSurface::from_nvbufsurface_bytes(&[0u8; 10], 0) };
        assert!(matches!(r, Err(Error::BadSurface(_))));

        list[0].layout = NVBUF_LAYOUT_BLOCK_LINEAR;
        assert!(matches!(read(&s, &mut list, 0), Err(Error::Unsupported(_))));
        list[0].layout = NVBUF_LAYOUT_PITCH;
        list[0].color_format = color_format::NV12_ER;
        assert!(matches!(read(&s, &mut list, 0), Err(Error::Unsupported(_))));
        list[0].color_format = color_format::RGBA;
        list[0].data_size = 100;
        assert!(matches!(read(&s, &mut list, 0), Err(Error::BadSurface(_))));
        list[1].plane_params.num_planes = 1;
        assert!(matches!(read(&s, &mut list, 1), Err(Error::BadSurface(_))));
    }
}
