//! The CUDA side of a bus: the shared CUDA context handed to GStreamer's CUDA elements, and
//! the feed a [`Memory::Cuda`] bus puts between its source and its tee (the `openral_upload`
//! bin), which delivers every frame to the tee in CUDA memory in the bus's device format.
//!
//! ```text
//! NV12 (the default device format):
//!  openral_src ─► [ cudadownload ! videoconvert ! capsfilter ! cudaupload ! capsfilter ] ─► tee
//!                   feed_download  feed_convert   feed_host    feed_upload  feed_device
//!                                                 CUDA NV12 or  CUDA NV12
//!                                                 system NV12
//!  NVDEC source  : CUDA NV12 ──► passthrough ──► passthrough ──► passthrough ──► tee  (no copy)
//!  raw / CPU dec.: system  X ──► passthrough ──► X→NV12 (CPU) ──► upload ────────► tee
//!                  (written into pinned memory: feed_upload's allocation query, pinned.rs)
//!  NVDEC, 10-bit : CUDA P010 ──► download ────► P010→NV12 ─────► upload ────────► tee
//!
//! RGBA, BGRA, RGBx, BGRx:
//!  openral_src ─► [ videoconvert ! capsfilter(system F) ! cudaupload ! capsfilter(CUDA F) ] ─► tee
//! ```
//!
//! * **Negotiation.** NVDEC's decoders (`nvh264dec`, `nvh265dec`, ...) output CUDA memory
//!   when the caps their downstream allows carry the `memory:CUDAMemory` feature, whatever the
//!   format (`gst_nv*dec_negotiate` looks at the feature only). On an NV12 bus every element of
//!   the feed allows CUDA memory: `cudadownload` passes CUDA memory through when downstream
//!   takes it, `videoconvert` passes any memory through unconverted when the formats match, and
//!   `cudaupload` is in passthrough when its input is already CUDA memory. So an NVDEC decoder
//!   writes NV12 into CUDA memory and the frames reach the tee as decoded, while a decoder that
//!   gives system memory (a CPU decoder, a raw source) is converted on the host to NV12 (1.5
//!   bytes a pixel) and uploaded once. A decoder's CUDA output in another format (10-bit P010,
//!   4:4:4) is downloaded and converted rather than failing negotiation. Other device formats
//!   allow only system memory before the upload, so a decoder there never outputs CUDA memory
//!   that `videoconvert` could not convert.
//! * **The decoder.** GStreamer ranks `avdec_h264` and `nvh264dec` alike (primary) and picks
//!   the first by name; on an NV12 bus the source's decodebin tries decoders that output CUDA
//!   memory first (see `source.rs`), the CPU ones after them.
//! * **One context.** The context the bus shares (the device's primary one) is set on the
//!   pipeline before any CUDA element leaves NULL; bins hand it to every element added later
//!   (NVDEC decoders inside a rebuilt source included), and the bus's sync handler answers
//!   their `need-context` with it too.

use crate::cuda::{decodes_video_to_cuda, takes_decoded_cuda, with_cuda_feature, CudaShare};
use crate::element::{add_ghost_pad, make, static_pad, PadProbe};
use crate::format::Memory;
use crate::state::{PipelineOptions, UPLOAD_BIN};
use crate::{Error, PixelFormat, Result};
use gst::prelude::*;

/// Sets the shared CUDA context on the pipeline where the options give one (the bus's sync
/// handler answers later `need-context` queries with it, see [`crate::busloop`]); checks that a
/// CUDA bus can be built. Returns the context CUDA elements get, if any.
pub(crate) fn share_cuda_context(
    pipeline: &gst::Pipeline,
    opts: &PipelineOptions,
) -> Result<Option<gst::Context>> {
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
        return Ok(None);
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
    Ok(Some(context))
}

/// The caps of the feed's two capsfilters for a device format: what may reach `cudaupload`
/// (system memory in `format`, and for NV12 CUDA memory in NV12 too, first), and what leaves
/// it (CUDA memory in `format`).
pub(crate) fn feed_caps(format: PixelFormat) -> (gst::Caps, gst::Caps) {
    let system = gst::Caps::builder("video/x-raw")
        .field("format", format.as_str())
        .build();
    let device = with_cuda_feature(&system);
    let host = if takes_decoded_cuda(format) {
        let mut both = device.clone();
        both.make_mut().append(system);
        both
    } else {
        system
    };
    (host, device)
}

/// The feed between the source and the tee (permanent: rebuilding the source never touches
/// it; see the module docs). Returns its sink, and the probe on `cudaupload`'s sink that hands
/// what is uploaded from system memory page-locked buffers of `share`'s context (kept by the
/// caller for the pipeline's life).
pub(crate) fn build_upload(
    pipeline: &gst::Pipeline,
    tee_sink: &gst::Pad,
    format: PixelFormat,
    share: Option<CudaShare>,
) -> Result<(gst::Pad, Option<PadProbe>)> {
    let bin = gst::Bin::with_name(UPLOAD_BIN);
    let (host_caps, device_caps) = feed_caps(format);
    let mut chain = Vec::new();
    if takes_decoded_cuda(format) {
        chain.push(make("cudadownload", Some("feed_download"))?);
    }
    chain.push(make("videoconvert", Some("feed_convert"))?);
    let host = make("capsfilter", Some("feed_host"))?;
    host.set_property("caps", &host_caps);
    chain.push(host);
    let upload = make("cudaupload", Some("feed_upload"))?;
    let pinned = match (share, upload.static_pad("sink")) {
        (Some(share), Some(pad)) => crate::pinned::answer_with_pinned_pool(
            &pad,
            crate::pinned::Host::Pinned {
                context: share.context,
            },
        ),
        _ => None,
    };
    chain.push(upload);
    let device = make("capsfilter", Some("feed_device"))?;
    device.set_property("caps", &device_caps);
    chain.push(device);
    bin.add_many(chain.iter())?;
    gst::Element::link_many(chain.iter())
        .map_err(|e| Error::Gst(format!("cannot build the CUDA upload: {e}")))?;
    let (Some(first), Some(last)) = (chain.first(), chain.last()) else {
        return Err(Error::Gst("empty upload chain".into()));
    };
    let sink = static_pad(first, "sink", "upload chain")?;
    let src = static_pad(last, "src", "capsfilter")?;
    add_ghost_pad(&bin, "sink", &sink)?;
    add_ghost_pad(&bin, "src", &src)?;
    pipeline.add(&bin)?;
    static_pad(&bin, "src", "upload bin")?
        .link(tee_sink)
        .map_err(|e| Error::Gst(format!("cannot link the CUDA upload to the tee: {e:?}")))?;
    let sink = static_pad(&bin, "sink", "upload bin")?;
    Ok((sink, pinned))
}

/// What feeds a bus's tee as it runs: the decoders the source plugged, the caps the tee
/// carries, and which elements on the way work on every frame. For inspection and tests
/// ([`crate::CameraPipeline::feed`]).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Feed {
    /// Factory names of the video decoders inside the source (`nvh264dec`, `avdec_h264`, ...);
    /// empty for raw sources.
    pub decoders: Vec<String>,
    /// The caps at the tee's sink, once negotiated.
    pub caps: Option<String>,
    /// Factory names of the elements between the source's decoder (or raw output) and the tee
    /// that transform every frame rather than pass it through: `videoconvert` (a conversion on
    /// the host), `cudaupload` (an upload copy), `cudadownload` (a download). Empty when the
    /// frames reach the tee as the source made them.
    pub working: Vec<String>,
    /// Whether the source's CUDA decoders work in the bus's shared CUDA context (their answer
    /// to a `gst.cuda.context` query); `None` when it has no CUDA decoder or no context.
    pub decoders_share_context: Option<bool>,
}

/// Every element inside `bin`, at any depth.
fn elements_in(bin: &gst::Bin) -> Vec<gst::Element> {
    bin.iterate_recurse().into_iter().flatten().collect()
}

/// Reads the [`Feed`] of a bus from its source bin, its feed bin (CUDA buses) and its tee.
pub(crate) fn feed(
    source: Option<&gst::Bin>,
    upload: Option<&gst::Bin>,
    tee: &gst::Element,
    shared_context: Option<u64>,
) -> Feed {
    use gst_base::prelude::BaseTransformExt;
    let mut out = Feed {
        caps: tee
            .static_pad("sink")
            .and_then(|p| p.current_caps())
            .map(|c| c.to_string()),
        ..Feed::default()
    };
    let in_source = source.map(elements_in).unwrap_or_default();
    let in_feed = upload.map(elements_in).unwrap_or_default();
    let mut contexts = Vec::new();
    for element in &in_source {
        let Some(factory) = element.factory() else {
            continue;
        };
        let klass = factory.metadata(gst::ELEMENT_METADATA_KLASS).unwrap_or("");
        if !klass.contains("Decoder") || element.is::<gst::Bin>() {
            continue;
        }
        out.decoders.push(factory.name().to_string());
        if decodes_video_to_cuda(&factory) {
            contexts.push(crate::cuda::element_cuda_context(element));
        }
    }
    for element in in_source.iter().chain(&in_feed) {
        let Some(transform) = element.downcast_ref::<gst_base::BaseTransform>() else {
            continue;
        };
        let name = element
            .factory()
            .map(|f| f.name().to_string())
            .unwrap_or_default();
        if name != "capsfilter" && !transform.is_passthrough() {
            out.working.push(name);
        }
    }
    out.working.sort();
    out.decoders_share_context = match (shared_context, contexts.is_empty()) {
        (Some(ours), false) => Some(contexts.iter().all(|c| *c == Some(ours))),
        _ => None,
    };
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::cuda::{allows_cuda, CUDA_MEMORY_FEATURE};

    #[test]
    fn an_nv12_feed_allows_decoded_cuda_memory_and_the_others_do_not() {
        crate::init().unwrap();
        let (host, device) = feed_caps(PixelFormat::Nv12);
        assert_eq!(
            host.to_string(),
            "video/x-raw(memory:CUDAMemory), format=(string)NV12; \
             video/x-raw, format=(string)NV12"
        );
        assert_eq!(
            device.to_string(),
            "video/x-raw(memory:CUDAMemory), format=(string)NV12"
        );
        for f in [PixelFormat::Rgba, PixelFormat::Bgrx] {
            let (host, device) = feed_caps(f);
            assert!(!allows_cuda(&host), "{f}: {host}");
            assert!(allows_cuda(&device), "{f}: {device}");
        }
    }

    /// What a decoder upstream of the feed is told downstream allows (the caps query its
    /// negotiation runs), through the part of the feed that exists without a GPU:
    /// `videoconvert ! capsfilter`. On NV12 it allows CUDA memory in NV12 (passed through) and
    /// system memory in any format (converted); elsewhere system memory only.
    #[test]
    fn a_decoder_before_the_feed_is_offered_cuda_nv12_only_on_an_nv12_bus() {
        crate::init().unwrap();
        for (format, cuda) in [(PixelFormat::Nv12, true), (PixelFormat::Rgba, false)] {
            let convert = make("videoconvert", None).unwrap();
            let filter = make("capsfilter", None).unwrap();
            filter.set_property("caps", feed_caps(format).0);
            let bin = gst::Bin::new();
            bin.add_many([&convert, &filter]).unwrap();
            convert.link(&filter).unwrap();
            let sink = convert.static_pad("sink").unwrap();
            let allowed = sink.query_caps(None);
            assert_eq!(allows_cuda(&allowed), cuda, "{format}: {allowed}");
            let cuda_nv12 = gst::Caps::builder("video/x-raw")
                .features([CUDA_MEMORY_FEATURE])
                .field("format", "NV12")
                .field("width", 1920)
                .field("height", 1080)
                .field("framerate", gst::Fraction::new(30, 1))
                .build();
            assert_eq!(
                allowed.can_intersect(&cuda_nv12),
                cuda,
                "{format}: {allowed}"
            );
            // CUDA memory in another format is not taken as it is (videoconvert cannot touch
            // device memory): on the GPU, cudadownload in front downloads it instead.
            let mut p010 = cuda_nv12.copy();
            p010.make_mut().set("format", "P010_10LE");
            assert!(!allowed.can_intersect(&p010), "{format}: {allowed}");
            // System memory in any format is converted.
            let i420 = gst::Caps::builder("video/x-raw")
                .field("format", "I420")
                .field("width", 1920)
                .field("height", 1080)
                .field("framerate", gst::Fraction::new(30, 1))
                .build();
            assert!(allowed.can_intersect(&i420), "{format}: {allowed}");
        }
    }
}
