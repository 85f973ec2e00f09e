//! Camera sources: what the bus reads frames from, and how each becomes a source bin.
//!
//! Every source is built as a bin named `openral_src` with one ghost `src` pad that carries raw
//! video in the source's native format (no conversion: branches convert for themselves):
//!
//! ```text
//! test pattern : videotestsrc is-live ! capsfilter ──────────────────────────────► ghost src
//! file / uri   : uridecodebin ─(video pad)─► clocksync (non-live) | queue (live) ─► ghost src
//!                              └(other pads)► fakesink
//! v4l2         : v4l2src ! [capsfilter] ! decodebin ─► queue ─────────────────────► ghost src
//! images, app  : appsrc is-live do-timestamp ────────────────────────────────────► ghost src
//! mcap replay  : appsrc is-live do-timestamp ! decodebin ─► queue ─────────────────► ghost src
//! ```
//!
//! On a CUDA bus (see `upload.rs` for what follows the bin) the test pattern is drawn in the
//! bus's device format and still images are decoded into it once, so that nothing is converted
//! per frame before the upload; and on an NV12 one every decodebin tries the video decoders
//! that output CUDA memory (NVDEC: `nvh264dec`, `nvh265dec`, ...) before the others, whose
//! CUDA NV12 then passes to the tee as it is. (Only there: its feed takes whatever memory and
//! format a decoder settles on, whereas an RGBA feed takes system memory only, and a decoder
//! that negotiated before decodebin exposed its pad may have picked CUDA memory.) Decoders of
//! still images (`nvjpegdec`) are not preferred: NVDEC refuses the 4:2:2 JPEG most cameras
//! send, with no fallback once it is plugged.
//!
//! A bin can be torn down and rebuilt while the rest of the pipeline plays: that is how live
//! sources reconnect and how files loop.

use crate::element::{add_ghost_pad, make, static_pad, PadProbe};
use crate::{PixelFormat, Result, SourceSpec};
use gst::prelude::*;
use std::str::FromStr;

/// Name of the source bin inside the camera pipeline.
pub const SOURCE_BIN: &str = "openral_src";

fn fraction(fps: f64) -> gst::Fraction {
    gst::Fraction::approximate_f64(fps).unwrap_or_else(|| gst::Fraction::new(30, 1))
}

/// A built source bin and the handles the pipeline needs to drive it.
pub(crate) struct BuiltSource {
    pub bin: gst::Bin,
    /// The appsrc of `Images`, `Mcap` and `AppSrc` sources.
    pub appsrc: Option<gst_app::AppSrc>,
    /// The sink pad an offset is applied to when a non-live source restarts mid-run.
    pub offset_pad: Option<gst::Pad>,
    /// The probe on the bin's `src` pad that turns its EOS into a restart (looping and
    /// reconnecting sources); removed with the bin.
    pub eos_probe: Option<PadProbe>,
}

impl BuiltSource {
    /// `bin`, its `src` pad a ghost of `target`'s; no EOS probe yet (the supervisor adds one
    /// where the source loops or reconnects).
    fn ghosted(
        bin: gst::Bin,
        target: &gst::Element,
        appsrc: Option<gst_app::AppSrc>,
        offset_pad: Option<gst::Pad>,
    ) -> Result<BuiltSource> {
        let pad = static_pad(target, "src", "source element")?;
        add_ghost_pad(&bin, "src", &pad)?;
        Ok(BuiltSource {
            bin,
            appsrc,
            offset_pad,
            eos_probe: None,
        })
    }
}

/// Links the first raw video pad a decodebin exposes to `target`; other pads go to fakesinks so
/// that unlinked audio or subtitle streams cannot stop the demuxer.
fn link_decoded_pads(decode: &gst::Element, bin: &gst::Bin, target: &gst::Element) -> Result<()> {
    let sink = static_pad(target, "sink", "target")?;
    let weak_sink = sink.downgrade();
    let weak_bin = bin.downgrade();
    decode.connect_pad_added(move |_, pad| {
        let caps = pad.current_caps().unwrap_or_else(|| pad.query_caps(None));
        let is_video = caps
            .structure(0)
            .is_some_and(|s| s.name().starts_with("video/"));
        if let (true, Some(sink)) = (is_video, weak_sink.upgrade()) {
            if !sink.is_linked() {
                if let Err(e) = pad.link(&sink) {
                    gst::warning!(crate::CAT, obj = pad, "cannot link decoded pad: {e:?}");
                }
                return;
            }
        }
        let Some(bin) = weak_bin.upgrade() else {
            return;
        };
        let Ok(fake) = make("fakesink", None) else {
            return;
        };
        fake.set_property("sync", false);
        fake.set_property("async", false);
        if bin.add(&fake).is_ok() {
            let _ = fake.sync_state_with_parent();
            if let Some(fsink) = fake.static_pad("sink") {
                let _ = pad.link(&fsink);
            }
        }
    });
    Ok(())
}

/// `items` with those `first` holds for moved to the front, each group in its own order (a
/// stable partition: decodebin's factories stay sorted by rank within each).
pub(crate) fn stable_first<T>(items: Vec<T>, first: impl Fn(&T) -> bool) -> Vec<T> {
    let (mut front, back): (Vec<T>, Vec<T>) = items.into_iter().partition(|i| first(i));
    front.extend(back);
    front
}

/// The installed decoders that output CUDA memory (NVDEC's: `nvh264dec`, `nvh265dec`,
/// `nvjpegdec`, ...), by name; empty where the nvcodec plugin registered none (no NVIDIA
/// driver). An NV12 CUDA bus prefers the video ones among them.
pub fn cuda_decoders() -> Vec<String> {
    if crate::init().is_err() {
        return Vec::new();
    }
    let mut names: Vec<String> =
        gst::ElementFactory::factories_with_type(gst::ElementFactoryType::DECODER, gst::Rank::NONE)
            .into_iter()
            .filter(|f| {
                f.static_pad_templates().iter().any(|t| {
                    t.direction() == gst::PadDirection::Src && crate::cuda::allows_cuda(&t.caps())
                })
            })
            .map(|f| f.name().to_string())
            .collect();
    names.sort();
    names
}

/// The decoder a bus's decodebin would try first for a stream of `caps` (e.g.
/// `video/x-h264, stream-format=avc, alignment=au, profile=high`): the highest-ranked one
/// that takes them, a CUDA-output one first on a CUDA bus of the default device format, NV12
/// (`cuda_bus`); `None` when none is installed or the caps do not parse.
pub fn decoder_for(caps: &str, cuda_bus: bool) -> Option<String> {
    crate::init().ok()?;
    let caps = gst::Caps::from_str(caps).ok()?;
    let all = gst::ElementFactory::factories_with_type(
        gst::ElementFactoryType::DECODER,
        gst::Rank::MARGINAL,
    );
    let mut fits: Vec<gst::ElementFactory> = all
        .into_iter()
        .filter(|f| f.can_sink_any_caps(&caps))
        .collect();
    // decodebin's order: rank, highest first, then name.
    fits.sort_by(|a, b| {
        b.rank()
            .cmp(&a.rank())
            .then_with(|| a.name().cmp(&b.name()))
    });
    let fits = if cuda_bus {
        stable_first(fits, crate::cuda::decodes_video_to_cuda)
    } else {
        fits
    };
    fits.first().map(|f| f.name().to_string())
}

/// Has `decode` (a decodebin or uridecodebin) try the decoders that output CUDA memory before
/// the others: its `autoplug-sort` reorders the rank-sorted factories it is handed. Runs on a
/// streaming thread; never panics (a malformed call keeps decodebin's order).
fn prefer_cuda_decoders(decode: &gst::Element) {
    decode.connect("autoplug-sort", false, |args| {
        let keep = || Some(None::<gst::glib::ValueArray>.to_value());
        let Some(Ok(factories)) = args.get(3).map(|v| v.get::<gst::glib::ValueArray>()) else {
            return keep();
        };
        let values: Vec<gst::glib::Value> = factories.iter().cloned().collect();
        let is_cuda = |v: &gst::glib::Value| {
            v.get::<gst::ElementFactory>()
                .is_ok_and(|f| crate::cuda::decodes_video_to_cuda(&f))
        };
        if !values.iter().any(is_cuda) {
            return keep();
        }
        let sorted = stable_first(values, is_cuda);
        Some(gst::glib::ValueArray::from_values(sorted).to_value())
    });
}

/// Builds the source bin; `device_format` is the bus's device format on a CUDA bus (see the module
/// docs), `None` on a system-memory bus.
pub(crate) fn build_source(
    spec: &SourceSpec,
    device_format: Option<PixelFormat>,
) -> Result<BuiltSource> {
    let bin = gst::Bin::with_name(SOURCE_BIN);
    // The bin completes its children's asynchronous state changes itself: a source rebuilt
    // while the pipeline plays must not make the whole pipeline re-preroll (which would pause
    // the policy leg's sink until the new decoder is ready).
    bin.set_property("async-handling", true);
    match spec {
        SourceSpec::TestPattern {
            width,
            height,
            fps,
            pattern,
            format,
        } => {
            let src = make("videotestsrc", None)?;
            src.set_property("is-live", true);
            src.set_property_from_str("pattern", pattern);
            let filter = make("capsfilter", None)?;
            let format = device_format.unwrap_or(*format);
            filter.set_property("caps", raw_caps(format, *width, *height, *fps));
            bin.add_many([&src, &filter])?;
            src.link(&filter)?;
            BuiltSource::ghosted(bin, &filter, None, None)
        }
        SourceSpec::Uri { uri, .. } => build_uri(bin, uri, spec.is_live(), device_format),
        SourceSpec::V4l2 {
            device,
            width,
            height,
            fps,
        } => {
            let src = make("v4l2src", None)?;
            src.set_property("device", device);
            let filter = make("capsfilter", None)?;
            filter.set_property("caps", v4l2_caps(*width, *height, *fps));
            let decode = decoder("decodebin", device_format)?;
            let out = make("queue", None)?;
            bin.add_many([&src, &filter, &decode, &out])?;
            gst::Element::link_many([&src, &filter, &decode])?;
            link_decoded_pads(&decode, &bin, &out)?;
            BuiltSource::ghosted(bin, &out, None, None)
        }
        SourceSpec::Mcap { .. } => {
            // Caps are set per message by the replay thread (JPEG, PNG or raw, any size).
            let appsrc = live_appsrc().build();
            let decode = decoder("decodebin", device_format)?;
            let out = make("queue", None)?;
            bin.add_many([appsrc.upcast_ref(), &decode, &out])?;
            appsrc.link(&decode)?;
            link_decoded_pads(&decode, &bin, &out)?;
            BuiltSource::ghosted(bin, &out, Some(appsrc), None)
        }
        SourceSpec::Images { .. } => build_appsrc(bin, None),
        SourceSpec::AppSrc {
            width,
            height,
            fps,
            format,
        } => build_appsrc(bin, Some(raw_caps(*format, *width, *height, *fps))),
    }
}

/// `video/x-raw` of one format, size and rate.
fn raw_caps(format: PixelFormat, width: u32, height: u32, fps: f64) -> gst::Caps {
    gst::Caps::builder("video/x-raw")
        .field("format", format.as_str())
        .field("width", width as i32)
        .field("height", height as i32)
        .field("framerate", fraction(fps))
        .build()
}

/// What a V4L2 device may give: raw video or JPEG, of the requested size and rate if any.
fn v4l2_caps(width: Option<u32>, height: Option<u32>, fps: Option<f64>) -> gst::Caps {
    let mut jpeg = gst::Structure::new_empty("image/jpeg");
    let mut raw = gst::Structure::new_empty("video/x-raw");
    for s in [&mut raw, &mut jpeg] {
        if let (Some(w), Some(h)) = (width, height) {
            s.set("width", w as i32);
            s.set("height", h as i32);
        }
        if let Some(f) = fps {
            s.set("framerate", fraction(f));
        }
    }
    gst::Caps::builder_full()
        .structure(raw)
        .structure(jpeg)
        .build()
}

/// A `decodebin` or `uridecodebin` (`factory`), trying CUDA decoders first where the bus's
/// device format takes decoded CUDA memory.
fn decoder(factory: &str, device_format: Option<PixelFormat>) -> Result<gst::Element> {
    let decode = make(factory, None)?;
    if device_format.is_some_and(crate::cuda::takes_decoded_cuda) {
        prefer_cuda_decoders(&decode);
    }
    Ok(decode)
}

/// The live, timestamping, leaky appsrc that `Images`, `Mcap` and `AppSrc` sources push into.
fn live_appsrc<'a>() -> gst_app::app_src::AppSrcBuilder<'a> {
    gst_app::AppSrc::builder()
        .is_live(true)
        .format(gst::Format::Time)
        .do_timestamp(true)
        .block(false)
        .max_buffers(4)
        .leaky_type(gst_app::AppLeakyType::Downstream)
}

fn build_uri(
    bin: gst::Bin,
    uri: &str,
    live: bool,
    device_format: Option<PixelFormat>,
) -> Result<BuiltSource> {
    let decode = decoder("uridecodebin", device_format)?;
    decode.set_property("uri", uri);
    if let Some(dbin) = decode.downcast_ref::<gst::Bin>() {
        dbin.connect_deep_element_added(move |_, _, element| {
            let factory = element.factory().map(|f| f.name().to_string());
            match factory.as_deref() {
                // Without this, multipartdemux (MJPEG over HTTP) announces its pads only at
                // end of stream, and decodebin holds every frame until then.
                Some("multipartdemux") => element.set_property("single-stream", true),
                // A live camera over HTTP: timestamp on arrival.
                Some("souphttpsrc") if live => element.set_property("is-live", true),
                _ => {}
            }
        });
    }
    let out = if live {
        make("queue", None)?
    } else {
        make("clocksync", None)?
    };
    bin.add_many([&decode, &out])?;
    link_decoded_pads(&decode, &bin, &out)?;
    BuiltSource::ghosted(bin, &out, None, out.static_pad("sink"))
}

fn build_appsrc(bin: gst::Bin, caps: Option<gst::Caps>) -> Result<BuiltSource> {
    let mut b = live_appsrc();
    if let Some(c) = &caps {
        b = b.caps(c);
    }
    let appsrc = b.build();
    bin.add(&appsrc)?;
    let out = appsrc.clone().upcast::<gst::Element>();
    BuiltSource::ghosted(bin, &out, Some(appsrc), None)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gst::subclass::prelude::*;
    use std::sync::{Arc, Mutex};

    /// A stand-in for an NVDEC decoder where there is none: an element registered (at the
    /// lowest rank decodebin still tries) as an H.264 video decoder with a CUDA-memory src
    /// template. It is never given data: the tests below skip it when decodebin offers it.
    mod fake_nvdec {
        use super::*;
        use gst::glib;

        #[derive(Default)]
        pub struct Imp;

        #[glib::object_subclass]
        impl ObjectSubclass for Imp {
            const NAME: &'static str = "OpenralFakeNvdec";
            type Type = FakeNvdec;
            type ParentType = gst::Element;
        }
        impl ObjectImpl for Imp {}
        impl GstObjectImpl for Imp {}
        impl ElementImpl for Imp {
            fn metadata() -> Option<&'static gst::subclass::ElementMetadata> {
                static META: std::sync::LazyLock<gst::subclass::ElementMetadata> =
                    std::sync::LazyLock::new(|| {
                        gst::subclass::ElementMetadata::new(
                            "fake NVDEC",
                            "Codec/Decoder/Video/Hardware",
                            "test stand-in",
                            "openral",
                        )
                    });
                Some(&META)
            }
            fn pad_templates() -> &'static [gst::PadTemplate] {
                static TEMPLATES: std::sync::LazyLock<Vec<gst::PadTemplate>> =
                    std::sync::LazyLock::new(|| {
                        let sink = gst::Caps::builder("video/x-h264").build();
                        let src = gst::Caps::builder("video/x-raw")
                            .features([crate::cuda::CUDA_MEMORY_FEATURE])
                            .field("format", "NV12")
                            .build();
                        vec![
                            gst::PadTemplate::new(
                                "sink",
                                gst::PadDirection::Sink,
                                gst::PadPresence::Always,
                                &sink,
                            )
                            .unwrap(),
                            gst::PadTemplate::new(
                                "src",
                                gst::PadDirection::Src,
                                gst::PadPresence::Always,
                                &src,
                            )
                            .unwrap(),
                        ]
                    });
                TEMPLATES.as_ref()
            }
        }

        glib::wrapper! {
            pub struct FakeNvdec(ObjectSubclass<Imp>) @extends gst::Element, gst::Object;
        }

        pub fn register() {
            static ONCE: std::sync::Once = std::sync::Once::new();
            ONCE.call_once(|| {
                gst::Element::register(
                    None,
                    "openralfakenvdec",
                    gst::Rank::MARGINAL,
                    FakeNvdec::static_type(),
                )
                .unwrap();
            });
        }
    }

    #[test]
    fn the_decoder_a_bus_would_pick_is_named() {
        crate::init().unwrap();
        fake_nvdec::register();
        assert!(cuda_decoders().iter().any(|n| n == "openralfakenvdec"));
        assert!(!cuda_decoders().iter().any(|n| n == "avdec_h264"));
        let h264 = "video/x-h264, stream-format=avc, alignment=au, profile=high";
        if gst::ElementFactory::find("avdec_h264").is_some() {
            assert_eq!(decoder_for(h264, false).as_deref(), Some("avdec_h264"));
        }
        assert_eq!(decoder_for(h264, true).as_deref(), Some("openralfakenvdec"));
        assert_eq!(decoder_for("not caps((", true), None);
        assert_eq!(decoder_for("video/x-nothing-decodes-this", true), None);
    }

    #[test]
    fn stable_first_keeps_each_groups_order() {
        let v = stable_first(vec![1, 2, 3, 4, 5, 6], |x| x % 3 == 0);
        assert_eq!(v, vec![3, 6, 1, 2, 4, 5]);
        assert_eq!(stable_first(Vec::<u8>::new(), |_| true), Vec::<u8>::new());
    }

    #[test]
    fn only_video_decoders_into_cuda_memory_count_as_nvdec() {
        crate::init().unwrap();
        fake_nvdec::register();
        let find = |n: &str| gst::ElementFactory::find(n).unwrap();
        assert!(crate::cuda::decodes_video_to_cuda(&find(
            "openralfakenvdec"
        )));
        for cpu in ["avdec_h264", "jpegdec", "videoconvert"] {
            if gst::ElementFactory::find(cpu).is_some() {
                assert!(!crate::cuda::decodes_video_to_cuda(&find(cpu)), "{cpu}");
            }
        }
    }

    /// The order decodebin offers H.264 decoders in (its `autoplug-select`), with or without
    /// the CUDA bus's preference; every decoder but the CPU one is skipped so the file plays.
    fn decoders_offered(prefer: bool, file: &std::path::Path) -> Vec<String> {
        let pipeline = gst::Pipeline::new();
        let src = make("filesrc", None).unwrap();
        src.set_property("location", file.to_str().unwrap());
        let decode = make("decodebin", None).unwrap();
        if prefer {
            prefer_cuda_decoders(&decode);
        }
        let offered = Arc::new(Mutex::new(Vec::<String>::new()));
        let seen = offered.clone();
        let select = gst::glib::EnumClass::with_type(
            gst::glib::Type::from_name("GstAutoplugSelectResult").unwrap(),
        )
        .unwrap();
        decode.connect("autoplug-select", false, move |args| {
            let f = args[3].get::<gst::ElementFactory>().unwrap();
            let klass = f.metadata(gst::ELEMENT_METADATA_KLASS).unwrap_or("");
            let name = f.name().to_string();
            let try_it = !klass.contains("Decoder") || name == "avdec_h264";
            if klass.contains("Decoder") {
                seen.lock().unwrap().push(name);
            }
            Some(select.to_value(if try_it { 0 } else { 2 }).unwrap())
        });
        let sink = make("fakesink", None).unwrap();
        pipeline.add_many([&src, &decode, &sink]).unwrap();
        src.link(&decode).unwrap();
        let sinkpad = sink.static_pad("sink").unwrap();
        decode.connect_pad_added(move |_, pad| {
            let _ = pad.link(&sinkpad);
        });
        pipeline.set_state(gst::State::Playing).unwrap();
        let bus = pipeline.bus().unwrap();
        let msg = bus
            .timed_pop_filtered(
                gst::ClockTime::from_seconds(20),
                &[gst::MessageType::Eos, gst::MessageType::Error],
            )
            .expect("the file played to its end");
        assert!(matches!(msg.view(), gst::MessageView::Eos(_)), "{msg:?}");
        pipeline.set_state(gst::State::Null).unwrap();
        let v = offered.lock().unwrap().clone();
        v
    }

    #[test]
    fn on_a_cuda_bus_decodebin_offers_cuda_decoders_before_higher_ranked_cpu_ones() {
        crate::init().unwrap();
        if gst::ElementFactory::find("x264enc").is_none()
            || gst::ElementFactory::find("avdec_h264").is_none()
        {
            println!("SKIP: x264enc or avdec_h264 missing");
            return;
        }
        fake_nvdec::register();
        let dir = std::env::temp_dir().join(format!("openral-prefer-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("h264.mp4");
        let encode = gst::parse::launch(&format!(
            "videotestsrc num-buffers=5 ! video/x-raw,format=I420,width=64,height=48 ! x264enc \
             ! h264parse ! mp4mux ! filesink location={}",
            file.display()
        ))
        .unwrap();
        encode.set_state(gst::State::Playing).unwrap();
        let _ = encode.bus().unwrap().timed_pop_filtered(
            gst::ClockTime::from_seconds(20),
            &[gst::MessageType::Eos, gst::MessageType::Error],
        );
        encode.set_state(gst::State::Null).unwrap();
        // By rank (avdec_h264 primary, the stand-in marginal) the CPU decoder comes first ...
        let plain = decoders_offered(false, &file);
        assert_eq!(
            plain.first().map(String::as_str),
            Some("avdec_h264"),
            "{plain:?}"
        );
        // ... on a CUDA bus the CUDA one, and the CPU one still follows as the fallback.
        let cuda = decoders_offered(true, &file);
        assert_eq!(
            cuda.first().map(String::as_str),
            Some("openralfakenvdec"),
            "{cuda:?}"
        );
        assert!(cuda.iter().any(|n| n == "avdec_h264"), "{cuda:?}");
        let _ = std::fs::remove_dir_all(dir);
    }
}
