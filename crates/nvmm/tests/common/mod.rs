//! Helpers shared by the integration tests and the `nvmm_selfcheck` example: fixtures, frame
//! packing, NVRTC discovery, device buffers and comparisons.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use nvmm::{DType, PixelFormat, PreprocessParams, Resize};

#[path = "../../../../tests/fixtures/detect/fixtures.rs"]
mod fixture_files;
#[allow(unused_imports)] // each test binary uses some of them
pub use fixture_files::{assert_matches_case, fixtures, json, photo, skip};

pub const PHOTOS: [&str; 3] = ["astronaut", "coffee", "grace_hopper"];

/// Deterministic pseudo-random bytes (xorshift64*).
pub fn noise(n: usize, seed: u64) -> Vec<u8> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            (s.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 56) as u8
        })
        .collect()
}

/// A frame laid out in `format`, planes in one buffer: `(bytes, pitches, plane offsets)`.
/// Packed formats get `extra` junk bytes at the end of each row (alpha/padding bytes are junk
/// too); NV12 is encoded from the RGB pixels (BT.601 limited range unless
/// [`Packed::nv12`] names another colorimetry).
pub struct Packed {
    pub bytes: Vec<u8>,
    pub pitch: [usize; 2],
    pub offset: [usize; 2],
    pub format: PixelFormat,
    pub width: usize,
    pub height: usize,
    pub colorimetry: nvmm::Colorimetry,
}

impl Packed {
    pub fn new(rgb: &[u8], width: usize, height: usize, format: PixelFormat, extra: usize) -> Self {
        if format == PixelFormat::Nv12 {
            return Packed::nv12(rgb, width, height, extra, nvmm::Colorimetry::BT601);
        }
        Packed::interleaved(rgb, width, height, format, extra)
    }

    /// An NV12 frame encoded from `rgb` with colorimetry `c`, `extra` bytes past each row.
    pub fn nv12(
        rgb: &[u8],
        width: usize,
        height: usize,
        extra: usize,
        c: nvmm::Colorimetry,
    ) -> Self {
        {
            let format = PixelFormat::Nv12;
            let (y, uv) = nvmm::reference::rgb_to_nv12_with(rgb, width, height, c);
            let (yp, uvp) = (width + extra, width.div_ceil(2) * 2 + extra);
            let rows_uv = height.div_ceil(2);
            let mut bytes = vec![0x5Au8; yp * height + uvp * rows_uv];
            for r in 0..height {
                bytes[r * yp..r * yp + width].copy_from_slice(&y[r * width..(r + 1) * width]);
            }
            let uvw = width.div_ceil(2) * 2;
            let base = yp * height;
            for r in 0..rows_uv {
                bytes[base + r * uvp..base + r * uvp + uvw]
                    .copy_from_slice(&uv[r * uvw..(r + 1) * uvw]);
            }
            Packed {
                bytes,
                pitch: [yp, uvp],
                offset: [0, base],
                format,
                width,
                height,
                colorimetry: c,
            }
        }
    }

    fn interleaved(
        rgb: &[u8],
        width: usize,
        height: usize,
        format: PixelFormat,
        extra: usize,
    ) -> Self {
        let bpp = nvmm::bytes_per_pixel(format).unwrap();
        let pitch = width * bpp + extra;
        let mut bytes = noise(pitch * height, 7 + extra as u64);
        for y in 0..height {
            for x in 0..width {
                let p = &rgb[(y * width + x) * 3..][..3];
                let o = y * pitch + x * bpp;
                let (a, b, c) = match format {
                    PixelFormat::Bgr | PixelFormat::Bgra | PixelFormat::Bgrx => (p[2], p[1], p[0]),
                    _ => (p[0], p[1], p[2]),
                };
                bytes[o] = a;
                bytes[o + 1] = b;
                bytes[o + 2] = c;
            }
        }
        Packed {
            bytes,
            pitch: [pitch, 0],
            offset: [0, 0],
            format,
            width,
            height,
            colorimetry: nvmm::Colorimetry::default(),
        }
    }

    pub fn host_frame(&self) -> nvmm::reference::HostFrame<'_> {
        if self.format == PixelFormat::Nv12 {
            nvmm::reference::HostFrame::nv12(
                &self.bytes,
                self.pitch[0],
                &self.bytes[self.offset[1]..],
                self.pitch[1],
                self.width,
                self.height,
            )
            .unwrap()
            .with_colorimetry(self.colorimetry)
        } else {
            nvmm::reference::HostFrame::packed(
                &self.bytes,
                self.width,
                self.height,
                self.pitch[0],
                self.format,
            )
            .unwrap()
        }
    }
}

/// The format as the CPU tier reads it: packed ones only (one type for both tiers).
pub fn detect_format(f: PixelFormat) -> Option<PixelFormat> {
    f.rgb_offsets().map(|_| f)
}

/// Parameter sets that cover both channel orders, both resize modes, up- and downscaling,
/// and normalisation with mean/std.
pub fn param_sets() -> Vec<(&'static str, PreprocessParams)> {
    let mut v = Vec::new();
    v.push(("nanodet416-stretch", PreprocessParams::nanodet_416()));
    let mut p = PreprocessParams::nanodet_416();
    p.resize = Resize::Letterbox;
    p.pad_value = 114;
    v.push(("nanodet416-letterbox", p));
    v.push(("rtdetr640-stretch", PreprocessParams::rtdetr_640()));
    let mut p = PreprocessParams::rtdetr_640();
    p.resize = Resize::Letterbox;
    (p.width, p.height) = (320, 256);
    v.push(("rgb320x256-letterbox", p));
    v
}

pub fn with_dtype(p: &PreprocessParams, dtype: DType) -> PreprocessParams {
    PreprocessParams { dtype, ..p.clone() }
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

/// Largest distance in units in the last place between two fp16 tensors (bit patterns).
pub fn max_ulp_f16(a: &[u16], b: &[u16]) -> u32 {
    assert_eq!(a.len(), b.len(), "lengths");
    let ordered = |h: u16| -> i32 {
        if h & 0x8000 != 0 {
            -i32::from(h & 0x7fff)
        } else {
            i32::from(h)
        }
    };
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (ordered(x) - ordered(y)).unsigned_abs())
        .max()
        .unwrap_or(0)
}

/// Set (to anything but `0` or empty) where NVRTC must be present: `make check-rust` sets it
/// where the dev extra installs `nvidia-cuda-nvrtc` (x86_64), so the kernel's compile tests
/// fail there instead of skipping when NVRTC cannot be found.
pub const REQUIRE_NVRTC: &str = "OPENRAL_REQUIRE_NVRTC";

/// Makes NVRTC available to the tests: `OPENRAL_NVRTC`, the usual search, then a project
/// virtualenv (`.venv*` at the repository root). `false` (after a visible SKIP line) when absent,
/// a failure where [`REQUIRE_NVRTC`] says it is required.
pub fn nvrtc_available(test: &str) -> bool {
    match nvmm::nvrtc::info() {
        Ok(_) => return true,
        Err(nvmm::Error::NvrtcMissing { .. }) => {}
        Err(e) => panic!("{test}: NVRTC failed to load: {e}"),
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    if let Ok(entries) = std::fs::read_dir(&root) {
        for e in entries.flatten() {
            let name = e.file_name();
            if !name.to_string_lossy().starts_with(".venv") {
                continue;
            }
            for lib in glob_site_packages(&e.path()) {
                let dir = lib.join("nvidia/cu13/lib");
                if dir.join("libnvrtc.so.13").is_file() && nvmm::nvrtc::load_from(&dir).is_ok() {
                    return true;
                }
            }
        }
    }
    let why = "NVRTC (libnvrtc.so.13) not found: pip install nvidia-cuda-nvrtc==13.0.88 or set \
               OPENRAL_NVRTC";
    let required = std::env::var_os(REQUIRE_NVRTC).is_some_and(|v| !v.is_empty() && v != "0");
    assert!(
        !required,
        "{test}: NVRTC is required here ({REQUIRE_NVRTC} is set) but {why}"
    );
    skip(test, why);
    false
}

fn glob_site_packages(venv: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(venv.join("lib")) else {
        return Vec::new();
    };
    entries
        .flatten()
        .map(|e| e.path().join("site-packages"))
        .filter(|p| p.is_dir())
        .collect()
}

/// A device allocation for tests (freed on drop).
pub struct DevBuf {
    pub ptr: u64,
    pub bytes: usize,
}

impl DevBuf {
    pub fn upload(gpu: &nvmm::Gpu, data: &[u8]) -> DevBuf {
        gpu.bind().unwrap();
        unsafe {
            let ptr = cudarc::driver::result::malloc_sync(data.len().max(1)).unwrap();
            cudarc::driver::result::memcpy_htod_sync(ptr, data).unwrap();
            DevBuf {
                ptr,
                bytes: data.len(),
            }
        }
    }
}

impl Drop for DevBuf {
    fn drop(&mut self) {
        unsafe {
            let _ = cudarc::driver::result::free_sync(self.ptr);
        }
    }
}

/// The surface of a [`Packed`] frame uploaded to `buf`.
pub fn surface_of(p: &Packed, buf: &DevBuf, gpu: u32) -> nvmm::GpuSurface {
    let planes = p.format.planes();
    let offsets: Vec<u64> = p.offset[..planes].iter().map(|&o| o as u64).collect();
    // SAFETY: `buf` holds the whole frame and outlives the surface's use in the tests.
    unsafe {
        nvmm::GpuSurface::from_raw_parts(
            buf.ptr,
            p.width,
            p.height,
            p.format,
            &p.pitch[..planes],
            &offsets,
            gpu,
        )
        .unwrap()
        .with_colorimetry(p.colorimetry)
    }
}

/// The GPU, or `None` after printing the skip reason.
pub fn gpu_or_skip(test: &str) -> Option<nvmm::Gpu> {
    match nvmm::Gpu::open(0) {
        Ok(g) => Some(g),
        Err(e) => {
            skip(test, &format!("no CUDA driver ({e})"));
            None
        }
    }
}
