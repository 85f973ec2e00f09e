//! The CUDA side of a bus: the shared CUDA context handed to GStreamer's CUDA elements, and
//! the upload bin a [`Memory::Cuda`] bus puts between its source and its tee.
//!
//! ```text
//! openral_src ─► [ videoconvert ! capsfilter ! cudaupload ! capsfilter(memory:CUDAMemory) ]
//!                  openral_upload                                                     ─► tee
//! ```

use crate::branch::Memory;
use crate::element::make;
use crate::pipeline::{PipelineOptions, UPLOAD_BIN};
use crate::{Error, PixelFormat, Result};
use gst::prelude::*;

/// Sets the shared CUDA context on the pipeline (and answers later `need-context` queries with
/// it) where the options give one; checks that a CUDA bus can be built. Returns whether CUDA
/// elements have a context.
pub(crate) fn share_cuda_context(pipeline: &gst::Pipeline, opts: &PipelineOptions) -> Result<bool> {
    if opts.memory == Memory::Cuda {
        if !crate::cuda::DEVICE_FORMATS.contains(&opts.device_format) {
            return Err(Error::Spec(format!(
                "device_format {} cannot be carried in CUDA memory (one of: {})",
                opts.device_format,
                crate::cuda::device_format_names()
            )));
        }
        if opts.cuda.is_none() {
            return Err(Error::Cuda(
                "a CUDA bus needs the CUDA context to share (open the GPU first)".into(),
            ));
        }
    }
    let Some(share) = opts.cuda else {
        return Ok(false);
    };
    if !crate::cuda::cuda_elements_available() {
        return Err(Error::Cuda(
            "GStreamer's cudaupload/cudadownload are not registered: the nvcodec plugin \
             (gstreamer1.0-plugins-bad) registers them only where the NVIDIA driver works"
                .into(),
        ));
    }
    let context = crate::cuda::wrapped_context(share)?;
    crate::cuda::share_context(pipeline, &context);
    if let Some(bus) = pipeline.bus() {
        bus.set_sync_handler(move |_, msg| {
            if crate::cuda::answer_need_context(msg, &context) {
                gst::BusSyncReply::Drop
            } else {
                gst::BusSyncReply::Pass
            }
        });
    }
    Ok(true)
}

/// `videoconvert ! capsfilter ! cudaupload ! capsfilter(memory:CUDAMemory)` between the
/// source and the tee (permanent: rebuilding the source never touches it). Returns its sink.
pub(crate) fn build_upload(
    pipeline: &gst::Pipeline,
    tee_sink: &gst::Pad,
    format: PixelFormat,
) -> Result<gst::Pad> {
    let bin = gst::Bin::with_name(UPLOAD_BIN);
    let convert = make("videoconvert", None)?;
    let host = make("capsfilter", None)?;
    let caps = gst::Caps::builder("video/x-raw")
        .field("format", format.as_str())
        .build();
    host.set_property("caps", &caps);
    let upload = make("cudaupload", None)?;
    let device = make("capsfilter", None)?;
    device.set_property("caps", crate::cuda::with_cuda_feature(&caps));
    let chain = [convert, host, upload, device];
    bin.add_many(chain.iter())?;
    gst::Element::link_many(chain.iter())
        .map_err(|e| Error::Gst(format!("cannot build the CUDA upload: {e}")))?;
    let sink = chain[0]
        .static_pad("sink")
        .ok_or_else(|| Error::Gst("videoconvert without sink pad".into()))?;
    let src = chain[3]
        .static_pad("src")
        .ok_or_else(|| Error::Gst("capsfilter without src pad".into()))?;
    bin.add_pad(
        &gst::GhostPad::builder_with_target(&sink)?
            .name("sink")
            .build(),
    )?;
    bin.add_pad(
        &gst::GhostPad::builder_with_target(&src)?
            .name("src")
            .build(),
    )?;
    pipeline.add(&bin)?;
    bin.static_pad("src")
        .ok_or_else(|| Error::Gst("upload bin without src pad".into()))?
        .link(tee_sink)
        .map_err(|e| Error::Gst(format!("cannot link the CUDA upload to the tee: {e:?}")))?;
    bin.static_pad("sink")
        .ok_or_else(|| Error::Gst("upload bin without sink pad".into()))
}
