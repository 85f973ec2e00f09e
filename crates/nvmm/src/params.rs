//! What the model wants its input tensor to look like, and where the resized frame lands in it.
//!
//! The names and the arithmetic mirror `detect::preprocess` (the CPU tier) on purpose: the same
//! detector manifest configures either tier, and both must produce the same numbers.

use crate::error::{Error, Result};

// The same parameter types as the CPU tier (one manifest configures either tier).
pub use detect::{ColorOrder, ResizeMode, Transform};

/// Element type of the output tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    /// IEEE single precision.
    F32,
    /// IEEE half precision (round to nearest even from the fp32 result).
    F16,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 => 2,
        }
    }

    /// Bits per element (DLPack's `bits`).
    pub fn bits(self) -> u8 {
        match self {
            DType::F32 => 32,
            DType::F16 => 16,
        }
    }
}

/// The model input: size, channel order, normalisation, resize mode, element type.
#[derive(Clone, Debug, PartialEq)]
pub struct PreprocessParams {
    /// Model input width `W`.
    pub width: usize,
    /// Model input height `H`.
    pub height: usize,
    /// Channel order of the model's input planes.
    pub color_order: ColorOrder,
    /// Multiplier applied to 0..255 pixel values before `mean`/`std` (e.g. `1/255`).
    pub scale: f32,
    /// Per-plane mean, in the model's channel order, in scaled units.
    pub mean: [f32; 3],
    /// Per-plane standard deviation, in the model's channel order, in scaled units.
    pub std: [f32; 3],
    /// Stretch or letterbox.
    pub resize: ResizeMode,
    /// Fill value (0..255, before normalisation) of the letterbox border.
    pub pad_value: u8,
    /// Element type of the output tensor.
    pub dtype: DType,
}

impl PreprocessParams {
    /// The kernel's parameters for a CPU-tier preprocessing config (the same manifest block
    /// configures either tier) and an output element type.
    pub fn from_config(c: &detect::PreprocessConfig, dtype: DType) -> Self {
        PreprocessParams {
            width: c.width,
            height: c.height,
            color_order: c.color_order,
            scale: c.scale,
            mean: c.mean,
            std: c.std,
            resize: c.resize,
            pad_value: c.pad_value,
            dtype,
        }
    }

    /// NanoDet-g COCO 416, fp32 (see `detect::PreprocessConfig::nanodet_416`).
    pub fn nanodet_416() -> Self {
        Self::from_config(&detect::PreprocessConfig::nanodet_416(), DType::F32)
    }

    /// The RT-DETR / D-FINE deploy input, fp32 (see `detect::PreprocessConfig::rtdetr_640`).
    pub fn rtdetr_640() -> Self {
        Self::from_config(&detect::PreprocessConfig::rtdetr_640(), DType::F32)
    }

    /// Number of elements of the `[1, 3, H, W]` output tensor.
    pub fn tensor_len(&self) -> usize {
        3 * self.width * self.height
    }

    /// The output shape `[1, 3, H, W]`.
    pub fn shape(&self) -> [i64; 4] {
        [1, 3, self.height as i64, self.width as i64]
    }

    /// Checks sizes and normalisation constants.
    ///
    /// # Errors
    /// [`Error::Unsupported`] for an empty or oversized input, or a non-finite scale, mean or
    /// std, or a zero std.
    pub fn validate(&self) -> Result<()> {
        let bad = |reason: String| Err(Error::Unsupported(reason));
        if self.width == 0 || self.height == 0 {
            return bad(format!(
                "model input size {}x{} is empty",
                self.width, self.height
            ));
        }
        // The kernel indexes with 32-bit coordinates and 64-bit offsets.
        if self.width > 1 << 15 || self.height > 1 << 15 {
            return bad(format!(
                "model input size {}x{} exceeds 32768",
                self.width, self.height
            ));
        }
        if !self.scale.is_finite() {
            return bad(format!("scale {} is not finite", self.scale));
        }
        if self.mean.iter().any(|m| !m.is_finite()) {
            return bad(format!("mean {:?} is not finite", self.mean));
        }
        if self.std.iter().any(|s| !s.is_finite() || *s == 0.0) {
            return bad(format!("std {:?} must be finite and non-zero", self.std));
        }
        Ok(())
    }

    /// `1 / std[c]`, computed once in f32 (the CPU tier normalises with the same factors).
    pub fn inv_std(&self) -> [f32; 3] {
        self.std.map(|s| 1.0 / s)
    }

    /// The normalised letterbox fill of each plane: `(pad_value * scale - mean[c]) * inv_std[c]`.
    pub fn pad(&self) -> [f32; 3] {
        let inv_std = self.inv_std();
        std::array::from_fn(|c| {
            (f32::from(self.pad_value) * self.scale - self.mean[c]) * inv_std[c]
        })
    }
}

/// Where the resized frame lands inside the model input, in model pixels.
///
/// Stretch: the whole `W x H` input. Letterbox: `s = min(W / w, H / h)` (f64),
/// `cw = clamp(round(w * s), 1, W)`, `ch = clamp(round(h * s), 1, H)` (round half away from
/// zero), `x = (W - cw) / 2`, `y = (H - ch) / 2` (integer division), exactly as the CPU tier.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ContentBox {
    /// Left edge.
    pub x: usize,
    /// Top edge.
    pub y: usize,
    /// Width.
    pub w: usize,
    /// Height.
    pub h: usize,
}

impl ContentBox {
    /// The box of a `frame_w x frame_h` frame (both non-zero) under `params`.
    pub fn new(frame_w: usize, frame_h: usize, params: &PreprocessParams) -> Self {
        let (out_w, out_h) = (params.width, params.height);
        match params.resize {
            ResizeMode::Stretch => ContentBox {
                x: 0,
                y: 0,
                w: out_w,
                h: out_h,
            },
            ResizeMode::Letterbox => {
                let s = (out_w as f64 / frame_w as f64).min(out_h as f64 / frame_h as f64);
                let w = ((frame_w as f64 * s).round() as usize).clamp(1, out_w);
                let h = ((frame_h as f64 * s).round() as usize).clamp(1, out_h);
                ContentBox {
                    x: (out_w - w) / 2,
                    y: (out_h - h) / 2,
                    w,
                    h,
                }
            }
        }
    }

    /// The model-to-frame mapping for a `frame_w x frame_h` frame placed in this box.
    pub fn transform(&self, frame_w: usize, frame_h: usize) -> Transform {
        Transform {
            scale_x: self.w as f32 / frame_w as f32,
            scale_y: self.h as f32 / frame_h as f32,
            pad_x: self.x as f32,
            pad_y: self.y as f32,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn letterbox_box_matches_the_cpu_tier_examples() {
        let mut p = PreprocessParams::nanodet_416();
        p.resize = ResizeMode::Letterbox;
        assert_eq!(
            ContentBox::new(1280, 720, &p),
            ContentBox {
                x: 0,
                y: 91,
                w: 416,
                h: 234
            }
        );
        assert_eq!(
            ContentBox::new(100, 400, &p),
            ContentBox {
                x: 156,
                y: 0,
                w: 104,
                h: 416
            }
        );
    }

    #[test]
    fn validate_rejects_bad_constants() {
        let mut p = PreprocessParams::rtdetr_640();
        assert!(p.validate().is_ok());
        p.std[1] = 0.0;
        assert!(matches!(p.validate(), Err(Error::Unsupported(_))));
        let mut p = PreprocessParams::rtdetr_640();
        p.width = 0;
        assert!(p.validate().is_err());
    }
}
