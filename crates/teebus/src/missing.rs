//! A decoder GStreamer lacks, said the way a user can act on: the stream's caps, the element
//! that would decode it and the Debian package that provides it.
//!
//! decodebin posts a `missing-plugin` element message (fields `type`, `detail`, `name`, as
//! `gst_missing_decoder_message_new` writes them) and then fails with a bare "not-linked" or
//! "missing a plug-in" streaming error; the bus keeps the first and words the second with it.

/// One missing plugin: what it was for and how to get it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MissingPlugin {
    /// `decoder`, `encoder`, `element`, `urisource`, ...
    pub kind: String,
    /// The stream's caps (for a decoder) or the element's name.
    pub detail: String,
    /// GStreamer's description (e.g. "H.264 (High 4:4:4 Profile) decoder").
    pub description: String,
}

/// Media types → (the element that decodes them, the Debian package that has it).
const DECODERS: &[(&str, &str, &str)] = &[
    ("video/x-h264", "avdec_h264", "gstreamer1.0-libav"),
    ("video/x-h265", "avdec_h265", "gstreamer1.0-libav"),
    (
        "video/mpeg",
        "avdec_mpeg4 / avdec_mpeg2video",
        "gstreamer1.0-libav",
    ),
    ("video/x-divx", "avdec_mpeg4", "gstreamer1.0-libav"),
    ("video/x-xvid", "avdec_mpeg4", "gstreamer1.0-libav"),
    ("video/x-msmpeg", "avdec_msmpeg4", "gstreamer1.0-libav"),
    ("video/x-wmv", "avdec_wmv3", "gstreamer1.0-libav"),
    ("video/x-prores", "avdec_prores", "gstreamer1.0-libav"),
    ("video/x-dnxhd", "avdec_dnxhd", "gstreamer1.0-libav"),
    ("video/x-av1", "dav1ddec", "gstreamer1.0-plugins-bad"),
    ("video/x-vp8", "vp8dec", "gstreamer1.0-plugins-good"),
    ("video/x-vp9", "vp9dec", "gstreamer1.0-plugins-good"),
    ("image/jpeg", "jpegdec", "gstreamer1.0-plugins-good"),
    ("image/png", "pngdec", "gstreamer1.0-plugins-good"),
];

/// The elements openral makes → the Debian package that provides each.
const ELEMENTS: &[(&str, &str)] = &[
    ("tee", "libgstreamer1.0-0"),
    ("queue", "libgstreamer1.0-0"),
    ("capsfilter", "libgstreamer1.0-0"),
    ("filesrc", "libgstreamer1.0-0"),
    ("filesink", "libgstreamer1.0-0"),
    ("identity", "libgstreamer1.0-0"),
    ("appsrc", "gstreamer1.0-plugins-base"),
    ("appsink", "gstreamer1.0-plugins-base"),
    ("videoconvert", "gstreamer1.0-plugins-base"),
    ("videoscale", "gstreamer1.0-plugins-base"),
    ("videoconvertscale", "gstreamer1.0-plugins-base"),
    ("videorate", "gstreamer1.0-plugins-base"),
    ("videotestsrc", "gstreamer1.0-plugins-base"),
    ("decodebin", "gstreamer1.0-plugins-base"),
    ("uridecodebin", "gstreamer1.0-plugins-base"),
    ("uridecodebin3", "gstreamer1.0-plugins-base"),
    ("jpegenc", "gstreamer1.0-plugins-good"),
    ("jpegdec", "gstreamer1.0-plugins-good"),
    ("pngenc", "gstreamer1.0-plugins-good"),
    ("pngdec", "gstreamer1.0-plugins-good"),
    ("qtdemux", "gstreamer1.0-plugins-good"),
    ("mp4mux", "gstreamer1.0-plugins-good"),
    ("v4l2src", "gstreamer1.0-plugins-good"),
    ("rtspsrc", "gstreamer1.0-plugins-good"),
    ("h264parse", "gstreamer1.0-plugins-bad"),
    ("cudaupload", "gstreamer1.0-plugins-bad"),
    ("cudadownload", "gstreamer1.0-plugins-bad"),
    ("cudaconvertscale", "gstreamer1.0-plugins-bad"),
    ("nvh264dec", "gstreamer1.0-plugins-bad"),
    ("x264enc", "gstreamer1.0-plugins-ugly"),
];

/// What to install for a missing element: the Debian package when known.
pub(crate) fn install_hint(element: &str) -> String {
    match ELEMENTS.iter().find(|(e, _)| *e == element) {
        Some((_, package)) => format!("install the Debian package {package}"),
        None => "install the GStreamer plugin that provides it".to_string(),
    }
}

impl MissingPlugin {
    /// Reads a `missing-plugin` element message; `None` for any other message.
    pub fn from_message(msg: &gst::Message) -> Option<MissingPlugin> {
        let gst::MessageView::Element(e) = msg.view() else {
            return None;
        };
        let s = e.structure()?;
        if s.name() != "missing-plugin" {
            return None;
        }
        let detail = s
            .get::<gst::Caps>("detail")
            .map(|c| c.to_string())
            .or_else(|_| s.get::<String>("detail"))
            .unwrap_or_default();
        Some(MissingPlugin {
            kind: s.get::<String>("type").unwrap_or_default(),
            description: s.get::<String>("name").unwrap_or_default(),
            detail,
        })
    }

    /// Whether it concerns video or images (an audio decoder missing does not stop the bus).
    pub fn is_visual(&self) -> bool {
        self.detail.starts_with("video/") || self.detail.starts_with("image/")
    }

    /// `(element, Debian package)` that would fix it, when known.
    pub fn fix(&self) -> Option<(&'static str, &'static str)> {
        let media = self.detail.split([',', ' ']).next().unwrap_or_default();
        DECODERS
            .iter()
            .find(|(m, _, _)| *m == media)
            .map(|(_, element, package)| (*element, *package))
    }

    /// One sentence: what is missing and what to install.
    pub fn explain(&self) -> String {
        let what = if self.description.is_empty() {
            format!("a GStreamer {}", self.kind)
        } else {
            self.description.clone()
        };
        let install = match self.fix() {
            Some((element, package)) => {
                format!("install the Debian package {package} (it provides {element})")
            }
            None => "install the GStreamer plugin that provides it (gstreamer1.0-libav has most \
                     decoders; gstreamer1.0-plugins-bad and -ugly the rest)"
                .to_string(),
        };
        format!(
            "{what} is missing for the stream {}; {install}",
            self.detail
        )
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn message(detail: &gst::Caps, name: &str) -> gst::Message {
        let s = gst::Structure::builder("missing-plugin")
            .field("type", "decoder")
            .field("detail", detail)
            .field("name", name)
            .build();
        gst::message::Element::new(s)
    }

    #[test]
    fn a_missing_element_names_its_package() {
        let e = crate::Error::MissingElement("x264enc".into());
        assert_eq!(e.code(), "missing_element");
        assert!(e.to_string().contains("gstreamer1.0-plugins-ugly"), "{e}");
        let e = crate::Error::MissingElement("nosuchelement".into());
        assert!(e.to_string().contains("the GStreamer plugin"), "{e}");
    }

    #[test]
    fn a_missing_decoder_names_caps_element_and_package() {
        crate::init().unwrap();
        let caps = gst::Caps::builder("video/x-h264")
            .field("profile", "high-4:4:4")
            .build();
        let m = MissingPlugin::from_message(&message(&caps, "H.264 (High 4:4:4 Profile) decoder"))
            .unwrap();
        assert!(m.is_visual());
        assert_eq!(m.fix(), Some(("avdec_h264", "gstreamer1.0-libav")));
        let text = m.explain();
        for part in [
            "H.264 (High 4:4:4 Profile) decoder",
            "video/x-h264",
            "high-4:4:4",
        ] {
            assert!(text.contains(part), "{text}");
        }
        assert!(
            text.contains("gstreamer1.0-libav") && text.contains("avdec_h264"),
            "{text}"
        );
        let audio = MissingPlugin::from_message(&message(
            &gst::Caps::builder("audio/x-opus").build(),
            "Opus decoder",
        ))
        .unwrap();
        assert!(!audio.is_visual() && audio.fix().is_none());
        assert!(audio
            .explain()
            .contains("gstreamer1.0-libav has most decoders"));
        let other = gst::message::Element::new(gst::Structure::new_empty("something-else"));
        assert!(MissingPlugin::from_message(&other).is_none());
    }
}
