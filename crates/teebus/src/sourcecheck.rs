//! Checking a [`SourceSpec`] before a pipeline is built from it: sizes, rates, patterns, URIs
//! and paths, each bad value a typed error naming what is wrong.

use crate::element::make;
use crate::{Error, PixelFormat, Result, SourceSpec};
use gst::prelude::*;
use std::path::{Path, PathBuf};

fn check_size(what: &str, width: u32, height: u32) -> Result<()> {
    if width == 0 || height == 0 || width > 16384 || height > 16384 {
        return Err(Error::Spec(format!(
            "{what}: size {width}x{height} is invalid (each side must be 1..=16384)"
        )));
    }
    Ok(())
}

/// A `videotestsrc` pattern must be one of its enum's nicks: GStreamer's own string setter
/// panics on an unknown one.
fn check_pattern(pattern: &str) -> Result<()> {
    let unknown = |known: &str| {
        Error::Spec(format!(
            "test pattern '{pattern}' is unknown (one of: {known})"
        ))
    };
    if pattern.is_empty()
        || !pattern
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(unknown("smpte, snow, black, white, ball, ..."));
    }
    let src = make("videotestsrc", None)?;
    let Some(class) = src
        .find_property("pattern")
        .and_then(|p| p.downcast::<gst::glib::ParamSpecEnum>().ok())
        .map(|p| p.enum_class())
    else {
        return Err(Error::Gst("videotestsrc has no pattern enum".into()));
    };
    if class.value_by_nick(pattern).is_some() {
        return Ok(());
    }
    let known: Vec<&str> = class.values().iter().map(|v| v.nick()).collect();
    Err(unknown(&known.join(", ")))
}

fn check_fps(what: &str, fps: f64) -> Result<()> {
    if !fps.is_finite() || fps <= 0.0 || fps > 1000.0 {
        return Err(Error::Spec(format!(
            "{what}: frame rate {fps} is invalid (must be > 0 and <= 1000)"
        )));
    }
    Ok(())
}

fn check_optional_size(what: &str, width: Option<u32>, height: Option<u32>) -> Result<()> {
    match (width, height) {
        (None, None) => Ok(()),
        (Some(w), Some(h)) => check_size(what, w, h),
        _ => Err(Error::Spec(format!(
            "{what}: give both width and height, or neither"
        ))),
    }
}

impl SourceSpec {
    /// Checks sizes, rates and paths; called when a pipeline is built.
    pub fn validate(&self) -> Result<()> {
        match self {
            SourceSpec::TestPattern {
                width,
                height,
                fps,
                pattern,
                ..
            } => {
                check_size("test pattern", *width, *height)?;
                check_fps("test pattern", *fps)?;
                check_pattern(pattern)
            }
            SourceSpec::Uri { uri, .. } => check_uri(uri),
            SourceSpec::V4l2 {
                device,
                width,
                height,
                fps,
            } => check_v4l2(device, *width, *height, *fps),
            SourceSpec::Images {
                paths,
                fps,
                width,
                height,
                ..
            } => check_images(paths, *fps, *width, *height),
            SourceSpec::Mcap { path, rate, .. } => check_mcap(path, *rate),
            SourceSpec::AppSrc {
                width,
                height,
                fps,
                format,
            } => {
                check_size("appsrc", *width, *height)?;
                check_fps("appsrc", *fps)?;
                check_packed(*format)
            }
        }
    }
}

fn check_uri(uri: &str) -> Result<()> {
    if !uri_is_valid(uri) {
        return Err(Error::Spec(format!("'{uri}' is not a valid URI")));
    }
    if let Some(rest) = uri.strip_prefix("file://") {
        if let Ok((path, _)) = gst::glib::filename_from_uri(uri) {
            if !path.is_file() {
                return Err(Error::SourceNotFound(format!(
                    "file not found: {}",
                    path.display()
                )));
            }
        } else {
            return Err(Error::Spec(format!(
                "'file://{rest}' is not a valid file URI"
            )));
        }
    }
    Ok(())
}

fn check_v4l2(
    device: &str,
    width: Option<u32>,
    height: Option<u32>,
    fps: Option<f64>,
) -> Result<()> {
    if !Path::new(device).exists() {
        return Err(Error::SourceNotFound(format!(
            "V4L2 device not found: {device}"
        )));
    }
    check_optional_size("v4l2", width, height)?;
    if let Some(f) = fps {
        check_fps("v4l2", f)?;
    }
    Ok(())
}

fn check_images(
    paths: &[PathBuf],
    fps: f64,
    width: Option<u32>,
    height: Option<u32>,
) -> Result<()> {
    check_fps("images", fps)?;
    check_optional_size("images", width, height)?;
    if paths.is_empty() {
        return Err(Error::Spec("images: no image paths given".into()));
    }
    for p in paths {
        if !p.is_file() {
            return Err(Error::SourceNotFound(format!(
                "image not found: {}",
                p.display()
            )));
        }
    }
    Ok(())
}

fn check_mcap(path: &Path, rate: f64) -> Result<()> {
    if !rate.is_finite() || rate <= 0.0 || rate > 100.0 {
        return Err(Error::Spec(format!(
            "mcap: rate {rate} is invalid (must be > 0 and <= 100)"
        )));
    }
    if !path.is_file() {
        return Err(Error::SourceNotFound(format!(
            "recording not found: {}",
            path.display()
        )));
    }
    Ok(())
}

/// Pushed frames are copied as packed rows: a planar or encoded format cannot be pushed.
fn check_packed(format: PixelFormat) -> Result<()> {
    if format.channels().is_none() {
        let packed: Vec<&str> = PixelFormat::ALL
            .iter()
            .filter(|f| f.channels().is_some())
            .map(|f| f.as_str())
            .collect();
        return Err(Error::Spec(format!(
            "appsrc: format {format} is not a packed format (planar or encoded); push one of {}",
            packed.join(", ")
        )));
    }
    Ok(())
}

/// RFC 3986 scheme followed by `://` (what GStreamer's URI handlers accept).
fn uri_is_valid(uri: &str) -> bool {
    let Some((scheme, rest)) = uri.split_once("://") else {
        return false;
    };
    let mut chars = scheme.chars();
    chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || "+-.".contains(c))
        && !rest.is_empty()
}
