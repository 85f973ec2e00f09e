//! [`SourceSpec`], where the bus reads frames from; building one: one constructor per kind, each
//! filling what it is not given from [`crate::defaults::source`] (the Python API's `Source.*`
//! methods are these, converted), and [`SourceSpec::parse`], the command line's source syntax.
//! Its checks are in `sourcecheck.rs`, the bins built from it in `source.rs`.

use crate::defaults::source as d;
use crate::{Error, PixelFormat, Result};
use std::path::{Path, PathBuf};

const IMAGE_EXTENSIONS: [&str; 7] = ["png", "jpg", "jpeg", "bmp", "ppm", "pnm", "webp"];

/// Where the bus reads frames from.
#[derive(Clone, Debug, PartialEq)]
pub enum SourceSpec {
    /// GStreamer's live test pattern.
    TestPattern {
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// Frames per second.
        fps: f64,
        /// `videotestsrc` pattern name (`smpte`, `ball`, `black`, ...).
        pattern: String,
        /// Pixel format produced (on a CUDA bus: the bus's device format instead, drawn as it
        /// is uploaded).
        format: PixelFormat,
    },
    /// A media file or URI, decoded with `uridecodebin`.
    Uri {
        /// The URI (`file:///...`, `rtsp://...`, `http://...`).
        uri: String,
        /// Start again from the beginning at end of stream.
        looping: bool,
        /// Whether the URI is a live camera (no clock sync, reconnect on loss); `None` infers
        /// it from the scheme (rtsp, udp, srt, ... are live).
        live: Option<bool>,
    },
    /// A V4L2 capture device.
    V4l2 {
        /// Device node, e.g. `/dev/video0`.
        device: String,
        /// Requested width, if any.
        width: Option<u32>,
        /// Requested height, if any.
        height: Option<u32>,
        /// Requested frame rate, if any.
        fps: Option<f64>,
    },
    /// Still images played as a live stream.
    Images {
        /// Image files, in play order.
        paths: Vec<PathBuf>,
        /// Frames per second.
        fps: f64,
        /// Scale every image to this width (and height); `None` keeps each image's size.
        width: Option<u32>,
        /// See `width`.
        height: Option<u32>,
        /// Start again after the last image (otherwise end of stream).
        looping: bool,
    },
    /// The images of one topic of an MCAP recording, played with their recorded timing
    /// (see [`crate::replay`]).
    Mcap {
        /// The recording.
        path: PathBuf,
        /// The image topic; `None`: the first `sensor_msgs` image topic in the file.
        topic: Option<String>,
        /// Start again after the last image (otherwise end of stream).
        looping: bool,
        /// Playback speed: 2.0 plays twice as fast as recorded.
        rate: f64,
        /// Frames keep their recorded capture time (the header stamp); `false`: stamped when
        /// replayed.
        recorded_stamps: bool,
        /// Hold before the first frame until [`crate::CameraPipeline::set_replay_paused`]
        /// lets it go (`ros2 bag play --start-paused`): consumers attached meanwhile see every
        /// frame.
        start_paused: bool,
    },
    /// Frames pushed by the application (`CameraPipeline::push`).
    AppSrc {
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
        /// Nominal frames per second.
        fps: f64,
        /// Pixel format of pushed frames.
        format: PixelFormat,
    },
}

impl SourceSpec {
    /// A file path: checked to exist, turned into a `file://` URI.
    pub fn file(path: impl AsRef<Path>, looping: bool) -> Result<SourceSpec> {
        let path = path.as_ref();
        if !path.is_file() {
            return Err(Error::SourceNotFound(format!(
                "file not found: {}",
                path.display()
            )));
        }
        let abs = path
            .canonicalize()
            .map_err(|e| Error::Source(format!("{}: {e}", path.display())))?;
        let uri = gst::glib::filename_to_uri(&abs, None)
            .map_err(|e| Error::Source(format!("{}: {e}", abs.display())))?;
        Ok(SourceSpec::Uri {
            uri: uri.to_string(),
            looping,
            live: Some(false),
        })
    }

    /// Expands a list of files and folders into the image files they name, sorted per folder.
    pub fn expand_images(inputs: &[PathBuf]) -> Result<Vec<PathBuf>> {
        let mut out = Vec::new();
        for p in inputs {
            if p.is_dir() {
                let mut found: Vec<PathBuf> = std::fs::read_dir(p)
                    .map_err(|e| Error::Source(format!("{}: {e}", p.display())))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|f| {
                        f.is_file()
                            && f.extension().and_then(|x| x.to_str()).is_some_and(|x| {
                                IMAGE_EXTENSIONS.contains(&x.to_lowercase().as_str())
                            })
                    })
                    .collect();
                found.sort();
                if found.is_empty() {
                    return Err(Error::Source(format!(
                        "no images ({}) in folder {}",
                        IMAGE_EXTENSIONS.join(", "),
                        p.display()
                    )));
                }
                out.extend(found);
            } else if p.is_file() {
                out.push(p.clone());
            } else {
                return Err(Error::SourceNotFound(format!(
                    "image not found: {}",
                    p.display()
                )));
            }
        }
        if out.is_empty() {
            return Err(Error::Spec("images: no image paths given".into()));
        }
        Ok(out)
    }

    /// Whether the source produces frames in real time on its own (and so should reconnect).
    pub fn is_live(&self) -> bool {
        match self {
            SourceSpec::TestPattern { .. }
            | SourceSpec::V4l2 { .. }
            | SourceSpec::Images { .. }
            | SourceSpec::Mcap { .. }
            | SourceSpec::AppSrc { .. } => true,
            SourceSpec::Uri {
                live: Some(live), ..
            } => *live,
            SourceSpec::Uri { uri, .. } => {
                let scheme = uri.split(':').next().unwrap_or("").to_ascii_lowercase();
                matches!(
                    scheme.as_str(),
                    "rtsp" | "rtsps" | "rtspt" | "udp" | "rtp" | "srt" | "v4l2"
                )
            }
        }
    }

    /// Whether end of stream restarts the source.
    pub fn loops(&self) -> bool {
        matches!(
            self,
            SourceSpec::Uri { looping: true, .. } | SourceSpec::Images { looping: true, .. }
        )
    }

    /// A short description for logs and events.
    pub fn describe(&self) -> String {
        match self {
            SourceSpec::TestPattern {
                width,
                height,
                fps,
                pattern,
                format,
            } => format!("test pattern {pattern} {width}x{height}@{fps} {format}"),
            SourceSpec::Uri { uri, .. } => uri.clone(),
            SourceSpec::V4l2 { device, .. } => format!("v4l2 {device}"),
            SourceSpec::Images { paths, fps, .. } => match paths.first().and_then(|p| p.parent()) {
                Some(dir) => format!("{} image(s) in {} @{fps} fps", paths.len(), dir.display()),
                None => format!("{} image(s) @{fps} fps", paths.len()),
            },
            SourceSpec::Mcap {
                path, topic, rate, ..
            } => format!(
                "mcap {} {}x{rate}",
                path.display(),
                topic.as_deref().unwrap_or("(first image topic)")
            ),
            SourceSpec::AppSrc {
                width,
                height,
                format,
                ..
            } => format!("appsrc {width}x{height} {format}"),
        }
    }
}

impl SourceSpec {
    /// GStreamer's live test pattern.
    pub fn test_pattern(
        width: Option<u32>,
        height: Option<u32>,
        fps: Option<f64>,
        pattern: Option<&str>,
        format: Option<PixelFormat>,
    ) -> SourceSpec {
        SourceSpec::TestPattern {
            width: width.unwrap_or(d::TEST_PATTERN_SIZE.0),
            height: height.unwrap_or(d::TEST_PATTERN_SIZE.1),
            fps: fps.unwrap_or(d::FPS),
            pattern: pattern.unwrap_or(d::TEST_PATTERN).to_owned(),
            format: format.unwrap_or(d::FORMAT),
        }
    }

    /// A URI GStreamer decodes; `live: None` infers liveness from the scheme.
    pub fn uri(uri: impl Into<String>, looping: bool, live: Option<bool>) -> SourceSpec {
        SourceSpec::Uri {
            uri: uri.into(),
            looping,
            live,
        }
    }

    /// A V4L2 device (`/dev/video0` unless named).
    pub fn v4l2(
        device: Option<&str>,
        width: Option<u32>,
        height: Option<u32>,
        fps: Option<f64>,
    ) -> SourceSpec {
        SourceSpec::V4l2 {
            device: device.unwrap_or(d::V4L2_DEVICE).to_owned(),
            width,
            height,
            fps,
        }
    }

    /// Still images: files and folders, expanded now ([`SourceSpec::expand_images`]).
    ///
    /// # Errors
    /// [`Error::SourceNotFound`] for a path that is not there; [`Error::Source`] for a folder
    /// without images.
    pub fn images(
        inputs: &[PathBuf],
        fps: Option<f64>,
        width: Option<u32>,
        height: Option<u32>,
        looping: Option<bool>,
    ) -> Result<SourceSpec> {
        Ok(SourceSpec::Images {
            paths: SourceSpec::expand_images(inputs)?,
            fps: fps.unwrap_or(d::IMAGES_FPS),
            width,
            height,
            looping: looping.unwrap_or(d::IMAGES_LOOP),
        })
    }

    /// The embedded default: the bundled photos in `photos` played as a camera.
    ///
    /// # Errors
    /// As [`SourceSpec::images`].
    pub fn default_photos(photos: &Path, fps: Option<f64>) -> Result<SourceSpec> {
        SourceSpec::images(
            &[photos.to_path_buf()],
            Some(fps.unwrap_or(d::DEFAULT_SOURCE_FPS)),
            None,
            None,
            None,
        )
    }

    /// One image topic of an MCAP recording.
    pub fn mcap(
        path: impl Into<PathBuf>,
        topic: Option<String>,
        looping: bool,
        rate: Option<f64>,
        recorded_stamps: Option<bool>,
        start_paused: bool,
    ) -> SourceSpec {
        SourceSpec::Mcap {
            path: path.into(),
            topic,
            looping,
            rate: rate.unwrap_or(d::MCAP_RATE),
            recorded_stamps: recorded_stamps.unwrap_or(d::MCAP_RECORDED_STAMPS),
            start_paused,
        }
    }

    /// Frames pushed by the application.
    pub fn appsrc(
        width: u32,
        height: u32,
        fps: Option<f64>,
        format: Option<PixelFormat>,
    ) -> SourceSpec {
        SourceSpec::AppSrc {
            width,
            height,
            fps: fps.unwrap_or(d::FPS),
            format: format.unwrap_or(d::FORMAT),
        }
    }

    /// The kind's name: `test_pattern`, `uri`, `v4l2`, `images`, `mcap` or `appsrc`.
    pub fn kind(&self) -> &'static str {
        match self {
            SourceSpec::TestPattern { .. } => "test_pattern",
            SourceSpec::Uri { .. } => "uri",
            SourceSpec::V4l2 { .. } => "v4l2",
            SourceSpec::Images { .. } => "images",
            SourceSpec::Mcap { .. } => "mcap",
            SourceSpec::AppSrc { .. } => "appsrc",
        }
    }

    /// A command-line source: `default` (or empty: the photos in `photos`), `test[:WxH@FPS]`,
    /// `v4l2:/dev/video0` (or `/dev/videoN` itself), `images:DIR[@FPS]`, a URI, an `.mcap` recording
    /// (`FILE.mcap[#TOPIC]`), a folder of images, or a file.
    ///
    /// # Errors
    /// [`Error::Spec`] naming the text and the syntax it breaks; the file and image errors of
    /// [`SourceSpec::file`] and [`SourceSpec::images`].
    pub fn parse(text: &str, photos: &Path) -> Result<SourceSpec> {
        if text.is_empty() || text == "default" {
            return SourceSpec::default_photos(photos, None);
        }
        if text == "test" || text == "test:" {
            return Ok(SourceSpec::test_pattern(None, None, None, None, None));
        }
        if let Some(spec) = text.strip_prefix("test:") {
            let bad = || Error::Spec(format!("source '{text}': expected test:WIDTHxHEIGHT@FPS"));
            let (size, fps) = spec.split_once('@').unwrap_or((spec, ""));
            let (w, h) = size.split_once('x').ok_or_else(bad)?;
            let w: u32 = w.parse().map_err(|_| bad())?;
            let h: u32 = h.parse().map_err(|_| bad())?;
            let fps = if fps.is_empty() {
                None
            } else {
                Some(fps.parse::<f64>().map_err(|_| bad())?)
            };
            return Ok(SourceSpec::test_pattern(Some(w), Some(h), fps, None, None));
        }
        if let Some(device) = text.strip_prefix("v4l2:") {
            return Ok(SourceSpec::v4l2(Some(device), None, None, None));
        }
        if text.starts_with("/dev/video") {
            // A V4L2 device node named as a path is the device, not a file to decode.
            return Ok(SourceSpec::v4l2(Some(text), None, None, None));
        }
        if let Some(rest) = text.strip_prefix("images:") {
            let (dir, fps) = rest.split_once('@').unwrap_or((rest, ""));
            let fps = if fps.is_empty() {
                None
            } else {
                Some(fps.parse::<f64>().map_err(|_| {
                    Error::Spec(format!("source '{text}': expected images:DIR@FPS"))
                })?)
            };
            return SourceSpec::images(&[PathBuf::from(dir)], fps, None, None, None);
        }
        if text.contains("://") {
            return Ok(SourceSpec::uri(text, false, None));
        }
        let (path, topic) = text.split_once('#').unwrap_or((text, ""));
        if path.to_lowercase().ends_with(".mcap") {
            let topic = (!topic.is_empty()).then(|| topic.to_owned());
            return Ok(SourceSpec::mcap(path, topic, false, None, None, false));
        }
        if Path::new(text).is_dir() {
            return SourceSpec::images(&[PathBuf::from(text)], None, None, None, None);
        }
        SourceSpec::file(text, false)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_syntax_builds_each_kind_with_the_defaults() {
        crate::init().unwrap();
        let here = Path::new(env!("CARGO_MANIFEST_DIR"));
        let p = |t: &str| SourceSpec::parse(t, here);
        assert_eq!(
            p("test").unwrap(),
            SourceSpec::test_pattern(None, None, None, None, None)
        );
        let SourceSpec::TestPattern {
            width,
            height,
            fps,
            pattern,
            ..
        } = p("test:64x48@15").unwrap()
        else {
            panic!("not a test pattern");
        };
        assert_eq!(
            (width, height, fps, pattern.as_str()),
            (64, 48, 15.0, d::TEST_PATTERN)
        );
        assert!(
            matches!(p("test:64x48").unwrap(), SourceSpec::TestPattern { fps, .. } if fps == d::FPS)
        );
        for bad in ["test:64", "test:axb", "test:64x48@x"] {
            let Err(Error::Spec(m)) = p(bad) else {
                panic!("{bad} parsed");
            };
            assert!(m.contains(bad) && m.contains("WIDTHxHEIGHT"), "{m}");
        }
        assert_eq!(p("v4l2:/dev/video3").unwrap().kind(), "v4l2");
        assert_eq!(
            p("/dev/video2").unwrap(),
            SourceSpec::v4l2(Some("/dev/video2"), None, None, None)
        );
        assert_eq!(
            p("rtsp://cam/1").unwrap(),
            SourceSpec::uri("rtsp://cam/1", false, None)
        );
        let SourceSpec::Mcap { topic, .. } = p("run.MCAP#/cam/image").unwrap() else {
            panic!("not a recording");
        };
        assert_eq!(topic.as_deref(), Some("/cam/image"));
        assert!(matches!(
            p("run.mcap").unwrap(),
            SourceSpec::Mcap { topic: None, .. }
        ));
        assert!(matches!(
            p("/no/such/file.mp4"),
            Err(Error::SourceNotFound(_))
        ));
        assert!(matches!(
            p("images:/no/such/dir"),
            Err(Error::SourceNotFound(_))
        ));
        assert!(matches!(p("images:.@fast"), Err(Error::Spec(_))));
        // Only `test` and `test:...` are the pattern: other names that start with it are paths.
        assert!(matches!(
            p("test_run.mcap").unwrap(),
            SourceSpec::Mcap { .. }
        ));
        assert!(matches!(
            p("test.mcap#/cam").unwrap(),
            SourceSpec::Mcap { topic: Some(_), .. }
        ));
        let dir = std::env::temp_dir().join(format!("testimages-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("a.png"), b"not really a png").unwrap();
        assert!(matches!(
            p(dir.to_str().unwrap()).unwrap(),
            SourceSpec::Images { .. }
        ));
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(matches!(p("testvideo.mp4"), Err(Error::SourceNotFound(_))));
    }
}
