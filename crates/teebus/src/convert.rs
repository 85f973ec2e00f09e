//! A leg's converter: the GStreamer elements that turn the tee's frames into what the leg
//! delivers (download, convert and scale, caps, upload, JPEG encoding). A queued leg links them
//! behind its queue ([`crate::leg`]); a branch that converts on demand pushes into them on the
//! puller's thread ([`crate::ondemand`]).

use crate::element::make;
use crate::format::{raw_caps_sized, Memory};
use crate::{Error, PixelFormat, Resize, Result};
use gst::prelude::*;

/// What memory a leg's input carries and what it delivers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct LegMemory {
    /// What the tee carries.
    pub bus: Memory,
    /// What the appsink delivers.
    pub out: Memory,
}

impl LegMemory {
    /// The leg hands on the tee's own device frames (a CUDA leg on a CUDA bus): nothing to
    /// convert, so no queue and no thread of its own.
    pub fn shares_device_frame(self) -> bool {
        self.bus == Memory::Cuda && self.out == Memory::Cuda
    }
}

/// Whether the elements [`push_converter`] makes for a system-memory leg of `format` (scaled
/// where `size` is given) are installed; [`Error::MissingElement`] names the first missing.
pub(crate) fn check_converter(format: PixelFormat, size: Option<(u32, u32)>) -> Result<()> {
    let scaler: &[&str] = if gst::ElementFactory::find("videoconvertscale").is_some() {
        &["videoconvertscale"]
    } else if size.is_some() {
        &["videoconvert", "videoscale"]
    } else {
        &["videoconvert"]
    };
    let jpeg: &[&str] = if format == PixelFormat::Jpeg {
        &["jpegenc"]
    } else {
        &[]
    };
    for name in scaler.iter().chain(["capsfilter"].iter()).chain(jpeg) {
        if gst::ElementFactory::find(name).is_none() {
            return Err(Error::MissingElement((*name).to_string()));
        }
    }
    Ok(())
}

/// [`push_conversion`], then a JPEG branch's encoder (at `jpeg_quality`).
pub(crate) fn push_converter(
    chain: &mut Vec<gst::Element>,
    memory: LegMemory,
    format: PixelFormat,
    size: Option<(u32, u32)>,
    resize: Resize,
    jpeg_quality: u8,
) -> Result<()> {
    push_conversion(chain, memory, format, size, resize)?;
    if format == PixelFormat::Jpeg {
        let enc = make("jpegenc", None)?;
        enc.set_property("quality", i32::from(jpeg_quality));
        chain.push(enc);
    }
    Ok(())
}

/// Appends `[cudadownload] ! convert/scale ! capsfilter ! [cudaupload ! capsfilter]` to
/// `chain` (only the capsfilter where the leg shares the tee's device frame).
fn push_conversion(
    chain: &mut Vec<gst::Element>,
    memory: LegMemory,
    format: PixelFormat,
    size: Option<(u32, u32)>,
    resize: Resize,
) -> Result<()> {
    let shares_device_frame = memory.shares_device_frame();
    if memory.bus == Memory::Cuda && memory.out == Memory::System {
        chain.push(make("cudadownload", None)?);
    }
    if !shares_device_frame {
        if let Ok(cs) = make("videoconvertscale", None) {
            chain.push(cs);
        } else {
            chain.push(make("videoconvert", None)?);
            if size.is_some() {
                chain.push(make("videoscale", None)?);
            }
        }
        if let Some(scaler) = chain.last() {
            if scaler.find_property("add-borders").is_some() {
                scaler.set_property("add-borders", resize == Resize::Letterbox);
            }
        }
    }
    let filter = make("capsfilter", None)?;
    // A JPEG branch converts to I420 (what jpegenc takes without converting again) and encodes.
    let raw = if format.is_encoded() {
        PixelFormat::I420
    } else {
        format
    };
    let caps = raw_caps_sized(raw, size);
    if shares_device_frame {
        filter.set_property("caps", crate::cuda::with_cuda_feature(&caps));
        chain.push(filter);
    } else if memory.out == Memory::Cuda {
        filter.set_property("caps", &caps);
        chain.push(filter);
        chain.push(make("cudaupload", None)?);
        let device = make("capsfilter", None)?;
        device.set_property("caps", crate::cuda::with_cuda_feature(&caps));
        chain.push(device);
    } else {
        filter.set_property("caps", &caps);
        chain.push(filter);
    }
    Ok(())
}
