//! CPU reference of the GPU kernel: the same arithmetic, in the same order, in plain Rust.
//!
//! It exists to check the kernel (tests upload a frame, run both, and compare) and to pin
//! the arithmetic to the CPU tier's (`detect::preprocess`), so that a detector gets the same
//! input tensor whichever tier runs it. It is a per-pixel loop, written for clarity, not speed.
//!
//! # The arithmetic, exactly (all f32 unless noted)
//! * **Content box**: [`ContentBox`](crate::ContentBox) (stretch: the whole output; letterbox:
//!   `s = min(W / w, H / h)` in f64, `round(w * s) x round(h * s)` clamped to `[1, W] x [1, H]`,
//!   centred with integer-floor padding). Outside it every plane holds
//!   `(pad_value * scale - mean[c]) * inv_std[c]`.
//! * **Sampling** (OpenCV `INTER_LINEAR`'s half-pixel rule, no antialiasing): for output column
//!   `ox` in the box, `j = ox - box_x`, `sx = (j + 0.5) * ratio_x - 0.5` with
//!   `ratio_x = w / box_w` (one f32 division), clamped to `[0, w - 1]`; `x0 = floor(sx)`,
//!   `x1 = min(x0 + 1, w - 1)`, `fx = sx - x0`. Rows likewise.
//! * **Interpolation**, vertical first: `l = p(x0,y0) + (p(x0,y1) - p(x0,y0)) * fy`,
//!   `r = p(x1,y0) + (p(x1,y1) - p(x1,y0)) * fy`, `v = l + (r - l) * fx`. No rounding to 8 bits.
//! * **Normalisation**: `(v * scale - mean[c]) * inv_std[c]` with `inv_std[c] = 1 / std[c]`, in
//!   the model's channel order.
//! * **NV12**: each tap is converted to RGB before interpolation with the frame's colorimetry
//!   ([`YuvToRgb`]: matrix BT.601, BT.709, BT.2020, ..., limited or full range, as the caps say):
//!   `c = Y - y_offset, d = U - 128, e = V - 128`, `R = c*k_y + e*k_rv`,
//!   `G = c*k_y - d*k_gu - e*k_gv`, `B = c*k_y + d*k_bu`, each clamped to `[0, 255]`; the chroma
//!   of pixel `(x, y)` is the pair at `(x / 2, y / 2)`. BT.601 limited range, for instance, is
//!   `y_offset = 16`, `k_y = 255/219 = 1.164383`, `k_rv = 1.596027`, `k_gu = 0.391762`,
//!   `k_gv = 0.812968`, `k_bu = 2.017232`.
//! * **fp16**: the fp32 result rounded to nearest even ([`f32_to_f16_bits`]).
//!
//! This is the CPU tier's rule (crates/detect/src/preprocess.rs) — half-pixel centres with the
//! ratio taken once as `w / cw`, `1/std` multiplied rather than `std` divided — so for packed
//! 8-bit frames this reference and `detect` agree bit for bit (no fused multiply-add on either
//! side; the kernel is compiled with `--fmad=false` for the same reason).

use crate::error::{Error, Result};
use crate::kernel::KernelArgs;
pub use crate::params::YuvToRgb;
use crate::params::{DType, PreprocessParams};
use crate::surface::{check_geometry, kernel_code, plane_size};
use teebus::{Colorimetry, PixelFormat};

/// A frame in host memory, laid out as a device surface would be (planes with pitches).
#[derive(Clone, Copy, Debug)]
pub struct HostFrame<'a> {
    planes: [&'a [u8]; 2],
    pitch: [usize; 2],
    width: usize,
    height: usize,
    format: PixelFormat,
    yuv: YuvToRgb,
}

impl<'a> HostFrame<'a> {
    /// A packed single-plane frame with row pitch `pitch`.
    ///
    /// # Errors
    /// [`Error::BadSurface`] when the buffer is too short for the geometry;
    /// [`Error::Unsupported`] for NV12 (use [`HostFrame::nv12`]).
    pub fn packed(
        data: &'a [u8],
        width: usize,
        height: usize,
        pitch: usize,
        format: PixelFormat,
    ) -> Result<Self> {
        if format == PixelFormat::Nv12 {
            return Err(Error::Unsupported(
                "NV12 has two planes: use HostFrame::nv12".into(),
            ));
        }
        HostFrame::new([data, &[]], [pitch, 0], width, height, format)
    }

    /// An NV12 frame from its Y and interleaved UV planes, read as BT.601 limited range (see
    /// [`HostFrame::with_colorimetry`]).
    ///
    /// # Errors
    /// [`Error::BadSurface`] when a plane is too short for the geometry.
    pub fn nv12(
        y: &'a [u8],
        y_pitch: usize,
        uv: &'a [u8],
        uv_pitch: usize,
        width: usize,
        height: usize,
    ) -> Result<Self> {
        HostFrame::new(
            [y, uv],
            [y_pitch, uv_pitch],
            width,
            height,
            PixelFormat::Nv12,
        )
    }

    fn new(
        planes: [&'a [u8]; 2],
        pitch: [usize; 2],
        width: usize,
        height: usize,
        format: PixelFormat,
    ) -> Result<Self> {
        // Refuses the formats the kernel does not read (I420's three planes) before slicing.
        kernel_code(format)?;
        check_geometry(width, height, format, &pitch[..format.planes()])?;
        for (i, plane) in planes.iter().enumerate().take(format.planes()) {
            let (row, rows) = plane_size(format, i, width, height);
            let needed = pitch[i] * (rows - 1) + row;
            if plane.len() < needed {
                return Err(Error::BadSurface(format!(
                    "plane {i} holds {} bytes, a {width}x{height} {} frame with pitch {} needs {needed}",
                    plane.len(),
                    format.as_str(),
                    pitch[i]
                )));
            }
        }
        Ok(HostFrame {
            planes,
            pitch,
            width,
            height,
            format,
            yuv: YuvToRgb::new(Colorimetry::default()),
        })
    }

    /// The frame read with colorimetry `c` (NV12's matrix and range; packed frames ignore it).
    pub fn with_colorimetry(mut self, c: Colorimetry) -> Self {
        self.yuv = YuvToRgb::new(c);
        self
    }

    /// The YUV → RGB coefficients an NV12 frame is read with.
    pub fn yuv_to_rgb(&self) -> YuvToRgb {
        self.yuv
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Pixel format.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// Row pitch of plane `plane`.
    pub fn pitch(&self, plane: usize) -> usize {
        self.pitch.get(plane).copied().unwrap_or(0)
    }

    /// RGB of pixel `(x, y)` as floats in `[0, 255]` (NV12 converted as the kernel does, with
    /// the frame's colorimetry).
    #[inline]
    pub fn rgb(&self, x: usize, y: usize) -> [f32; 3] {
        self.rgb_with(&self.yuv, x, y)
    }

    /// [`HostFrame::rgb`] with the coefficients `yuv` (the kernel's arguments).
    #[inline]
    fn rgb_with(&self, yuv: &YuvToRgb, x: usize, y: usize) -> [f32; 3] {
        if self.format == PixelFormat::Nv12 {
            let yv = self.planes[0][y * self.pitch[0] + x];
            let o = (y / 2) * self.pitch[1] + (x / 2) * 2;
            return yuv.rgb(yv, self.planes[1][o], self.planes[1][o + 1]);
        }
        // Packed (checked at construction): bytes per pixel are its channels.
        let bpp = self.format.channels().unwrap_or(4);
        let p = &self.planes[0][y * self.pitch[0] + x * bpp..][..3];
        let (b0, b1, b2) = (f32::from(p[0]), f32::from(p[1]), f32::from(p[2]));
        match self.format {
            PixelFormat::Bgr | PixelFormat::Bgra | PixelFormat::Bgrx => [b2, b1, b0],
            _ => [b0, b1, b2],
        }
    }
}

/// One BT.601 limited-range NV12 sample to RGB in `[0, 255]` (the kernel's `fetch_rgb` for
/// that colorimetry; [`YuvToRgb::rgb`] for any other).
#[inline]
pub fn nv12_to_rgb(y: u8, u: u8, v: u8) -> [f32; 3] {
    YuvToRgb::new(Colorimetry::BT601).rgb(y, u, v)
}

/// Encodes an RGB8 image (tightly packed) as NV12 with BT.601 limited range (see
/// [`rgb_to_nv12_with`]).
pub fn rgb_to_nv12(rgb: &[u8], width: usize, height: usize) -> (Vec<u8>, Vec<u8>) {
    rgb_to_nv12_with(rgb, width, height, Colorimetry::BT601)
}

/// Encodes an RGB8 image (tightly packed) as NV12 with colorimetry `c`, rounding to 8 bits;
/// chroma is the mean of each 2x2 block. Returns `(y, uv)` with pitches `width` and
/// `2 * ceil(width / 2)`. A helper for building NV12 test frames from photos.
pub fn rgb_to_nv12_with(
    rgb: &[u8],
    width: usize,
    height: usize,
    c: Colorimetry,
) -> (Vec<u8>, Vec<u8>) {
    let (kr, kb) = c.matrix.kr_kb();
    let kg = 1.0 - kr - kb;
    let (luma, chroma, offset) = if c.full_range {
        (1.0, 1.0, 0.0)
    } else {
        (219.0 / 255.0, 224.0 / 255.0, 16.0)
    };
    let to_u8 = |v: f64| v.round().clamp(0.0, 255.0) as u8;
    let px = |x: usize, y: usize| {
        let p = &rgb[(y * width + x) * 3..][..3];
        (f64::from(p[0]), f64::from(p[1]), f64::from(p[2]))
    };
    let y_of = |r: f64, g: f64, b: f64| kr * r + kg * g + kb * b;
    let mut plane_y = vec![0u8; width * height];
    for y in 0..height {
        for x in 0..width {
            let (r, g, b) = px(x, y);
            plane_y[y * width + x] = to_u8(offset + luma * y_of(r, g, b));
        }
    }
    let (cw, ch) = (width.div_ceil(2), height.div_ceil(2));
    let mut uv = vec![0u8; cw * 2 * ch];
    for cy in 0..ch {
        for cx in 0..cw {
            let (mut r, mut g, mut b, mut n) = (0.0, 0.0, 0.0, 0.0);
            for y in (cy * 2)..(cy * 2 + 2).min(height) {
                for x in (cx * 2)..(cx * 2 + 2).min(width) {
                    let (pr, pg, pb) = px(x, y);
                    r += pr;
                    g += pg;
                    b += pb;
                    n += 1.0;
                }
            }
            let (r, g, b) = (r / n, g / n, b / n);
            let l = y_of(r, g, b);
            let o = cy * cw * 2 + cx * 2;
            uv[o] = to_u8(128.0 + chroma * (b - l) / (2.0 * (1.0 - kb)));
            uv[o + 1] = to_u8(128.0 + chroma * (r - l) / (2.0 * (1.0 - kr)));
        }
    }
    (plane_y, uv)
}

/// Rounds an f32 to the nearest IEEE half (ties to even), as `cvt.rn.f16.f32` does.
pub fn f32_to_f16_bits(v: f32) -> u16 {
    let x = v.to_bits();
    let sign = ((x >> 16) & 0x8000) as u16;
    let exp = ((x >> 23) & 0xff) as i32;
    let man = x & 0x7f_ffff;
    if exp == 0xff {
        // Inf stays inf; NaN stays a (quiet) NaN.
        return sign
            | 0x7c00
            | if man != 0 {
                0x200 | (man >> 13) as u16
            } else {
                0
            };
    }
    let e = exp - 127 + 15;
    if e >= 0x1f {
        return sign | 0x7c00;
    }
    let round = |h: u32, rem: u32, half: u32| {
        if rem > half || (rem == half && h & 1 == 1) {
            h + 1
        } else {
            h
        }
    };
    if e <= 0 {
        if e < -10 {
            return sign;
        }
        // Subnormal half: the implicit bit joins the mantissa, shifted into 2^-24 units.
        let m = man | 0x80_0000;
        let shift = (14 - e) as u32;
        let h = round(m >> shift, m & ((1 << shift) - 1), 1 << (shift - 1));
        return sign | h as u16;
    }
    // A carry out of the mantissa bumps the exponent, up to inf: the encoding handles it.
    let h = round(((e as u32) << 10) | (man >> 13), man & 0x1fff, 0x1000);
    sign | h as u16
}

/// An IEEE half to f32 (exact).
pub fn f16_bits_to_f32(h: u16) -> f32 {
    let sign = u32::from(h & 0x8000) << 16;
    let exp = u32::from((h >> 10) & 0x1f);
    let man = u32::from(h & 0x3ff);
    match (exp, man) {
        (0, _) => {
            // Zero or subnormal: man * 2^-24.
            let v = man as f32 / 16_777_216.0;
            if sign != 0 {
                -v
            } else {
                v
            }
        }
        (0x1f, 0) => f32::from_bits(sign | 0x7f80_0000),
        (0x1f, _) => f32::from_bits(sign | 0x7fc0_0000 | (man << 13)),
        _ => f32::from_bits(sign | ((exp + 112) << 23) | (man << 13)),
    }
}

/// Runs the kernel's arithmetic for every output pixel, handing each `(index, value)` to `out`.
fn emulate(frame: &HostFrame<'_>, a: &KernelArgs, mut out: impl FnMut(usize, f32)) {
    let (out_w, out_h) = (a.out_w as usize, a.out_h as usize);
    let plane = out_w * out_h;
    let max_x = (a.in_w - 1) as f32;
    let max_y = (a.in_h - 1) as f32;
    let yuv = a.yuv_to_rgb();
    for oy in 0..out_h {
        for ox in 0..out_w {
            let jx = ox as i32 - a.box_x;
            let jy = oy as i32 - a.box_y;
            let v = if jx < 0 || jx >= a.box_w || jy < 0 || jy >= a.box_h {
                a.pad
            } else {
                let sx = ((jx as f32 + 0.5) * a.ratio_x - 0.5).clamp(0.0, max_x);
                let sy = ((jy as f32 + 0.5) * a.ratio_y - 0.5).clamp(0.0, max_y);
                let (x0, y0) = (sx.floor() as usize, sy.floor() as usize);
                let x1 = (x0 + 1).min(a.in_w as usize - 1);
                let y1 = (y0 + 1).min(a.in_h as usize - 1);
                let (fx, fy) = (sx - x0 as f32, sy - y0 as f32);
                let (p00, p10) = (frame.rgb_with(&yuv, x0, y0), frame.rgb_with(&yuv, x0, y1));
                let (p01, p11) = (frame.rgb_with(&yuv, x1, y0), frame.rgb_with(&yuv, x1, y1));
                let rgb: [f32; 3] = std::array::from_fn(|c| {
                    let l = p00[c] + (p10[c] - p00[c]) * fy;
                    let r = p01[c] + (p11[c] - p01[c]) * fy;
                    l + (r - l) * fx
                });
                let v = if a.bgr != 0 {
                    [rgb[2], rgb[1], rgb[0]]
                } else {
                    rgb
                };
                std::array::from_fn(|c| (v[c] * a.scale - a.mean[c]) * a.inv_std[c])
            };
            let idx = oy * out_w + ox;
            for (c, &value) in v.iter().enumerate() {
                out(c * plane + idx, value);
            }
        }
    }
}

/// The kernel's arguments for `frame` under `params`.
fn frame_args(frame: &HostFrame<'_>, params: &PreprocessParams) -> Result<KernelArgs> {
    KernelArgs::new(
        frame.width,
        frame.height,
        frame.format,
        &frame.pitch[..frame.format.planes()],
        frame.yuv,
        params,
    )
}

/// The `[1, 3, H, W]` fp32 tensor the kernel computes for `frame` (`params.dtype` ignored: see
/// [`preprocess_f16`] for the half-precision output).
///
/// # Errors
/// [`Error::Unsupported`] for invalid parameters.
pub fn preprocess(frame: &HostFrame<'_>, params: &PreprocessParams) -> Result<Vec<f32>> {
    let args = frame_args(frame, params)?;
    let mut out = vec![0f32; params.tensor_len()];
    emulate(frame, &args, |i, v| out[i] = v);
    Ok(out)
}

/// The `[1, 3, H, W]` fp16 tensor (IEEE half bit patterns) the kernel computes for `frame`.
///
/// # Errors
/// As [`preprocess`].
pub fn preprocess_f16(frame: &HostFrame<'_>, params: &PreprocessParams) -> Result<Vec<u16>> {
    let params = PreprocessParams {
        dtype: DType::F16,
        ..params.clone()
    };
    let args = frame_args(frame, &params)?;
    let mut out = vec![0u16; params.tensor_len()];
    emulate(frame, &args, |i, v| out[i] = f32_to_f16_bits(v));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_rounding() {
        let cases: [(f32, u16); 12] = [
            (0.0, 0x0000),
            (-0.0, 0x8000),
            (1.0, 0x3c00),
            (-2.0, 0xc000),
            (65504.0, 0x7bff),
            (65520.0, 0x7c00), // rounds up to inf
            (1.0e9, 0x7c00),   // overflow
            (f32::INFINITY, 0x7c00),
            (5.960_464_5e-8, 0x0001), // smallest subnormal 2^-24
            (2.980_232_2e-8, 0x0000), // 2^-25: tie to even -> 0
            (1.000_488_3, 0x3c00),    // 1 + 2^-11: tie to even -> 1
            (1.001_464_8, 0x3c02),    // 1 + 3*2^-11: tie to even -> 1 + 2^-9
        ];
        for (v, bits) in cases {
            assert_eq!(f32_to_f16_bits(v), bits, "{v}");
        }
        assert!(f16_bits_to_f32(f32_to_f16_bits(f32::NAN)).is_nan());
        for h in [0x0001u16, 0x03ff, 0x0400, 0x3555, 0x7bff, 0x8001, 0xc000] {
            assert_eq!(f32_to_f16_bits(f16_bits_to_f32(h)), h, "{h:#06x}");
        }
    }

    #[test]
    fn nv12_grey_and_primaries() {
        // Limited-range black, white and mid grey.
        assert_eq!(nv12_to_rgb(16, 128, 128), [0.0, 0.0, 0.0]);
        let w = nv12_to_rgb(235, 128, 128);
        assert!(w.iter().all(|&c| (c - 255.0).abs() < 1e-3), "{w:?}");
        // Pure red in BT.601 limited range: Y=81, Cb=90, Cr=240.
        let r = nv12_to_rgb(81, 90, 240);
        assert!(
            (r[0] - 255.0).abs() < 1.0 && r[1] < 1.0 && r[2] < 1.0,
            "{r:?}"
        );
    }

    #[test]
    fn coefficients_follow_the_matrix_and_range() {
        // The BT.601 limited-range constants the kernel had hard-coded.
        let c = YuvToRgb::new(Colorimetry::BT601);
        for (got, want) in [
            (c.k_y, 1.164383),
            (c.k_rv, 1.596027),
            (c.k_gu, 0.391762),
            (c.k_gv, 0.812968),
            (c.k_bu, 2.017232),
        ] {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        assert_eq!(c.y_offset, 16.0);
        // BT.709 limited: R = 1.164 (Y-16) + 1.793 (V-128), B = 1.164 (Y-16) + 2.112 (U-128).
        let c = YuvToRgb::new(Colorimetry::BT709);
        assert!((c.k_rv - 1.792_741).abs() < 1e-5 && (c.k_bu - 2.112_402).abs() < 1e-5);
        assert!((c.k_gu - 0.213_249).abs() < 1e-5 && (c.k_gv - 0.532_909).abs() < 1e-5);
        // Full range: no offset, no luma gain; white and black are 255 and 0 exactly.
        let full = Colorimetry {
            full_range: true,
            ..Colorimetry::BT709
        };
        let c = YuvToRgb::new(full);
        assert_eq!((c.y_offset, c.k_y), (0.0, 1.0));
        assert_eq!(c.rgb(255, 128, 128), [255.0; 3]);
        assert_eq!(c.rgb(0, 128, 128), [0.0; 3]);
        // Each matrix's primaries round-trip through the encoder helper within a level.
        for col in [
            Colorimetry::BT601,
            Colorimetry::BT709,
            Colorimetry::BT2020,
            full,
        ] {
            let rgb = [255u8, 0, 0, 0, 255, 0, 0, 0, 255, 40, 90, 200];
            for px in rgb.chunks(3) {
                let two = [px, px].concat();
                let four = [two.clone(), two].concat();
                let (y, uv) = rgb_to_nv12_with(&four, 2, 2, col);
                let back = YuvToRgb::new(col).rgb(y[0], uv[0], uv[1]);
                for (b, &p) in back.iter().zip(px) {
                    assert!((b - f32::from(p)).abs() <= 1.5, "{col}: {back:?} vs {px:?}");
                }
            }
        }
    }

    #[test]
    fn frame_bounds_are_checked() {
        let data = [0u8; 11];
        assert!(HostFrame::packed(&data, 2, 2, 6, PixelFormat::Rgb).is_err());
        let data = [0u8; 12];
        assert!(HostFrame::packed(&data, 2, 2, 6, PixelFormat::Rgb).is_ok());
        for f in [PixelFormat::I420, PixelFormat::Gray8, PixelFormat::Jpeg] {
            let r = HostFrame::packed(&data, 2, 2, 6, f);
            assert!(matches!(r, Err(Error::Unsupported(_))), "{f}: {r:?}");
        }
        assert!(HostFrame::nv12(&data[..4], 2, &data[..1], 2, 2, 2).is_err());
        assert!(HostFrame::nv12(&data[..4], 2, &data[..2], 2, 2, 2).is_ok());
    }
}
