//! Making GStreamer elements and keeping pad probes: the one element factory of the crate, and
//! the one type that keeps a probe's id beside its pad.

use crate::{Error, Result};
use gst::prelude::*;

/// Makes an element of `factory` (named `name` where given); [`Error::MissingElement`] naming
/// the factory when no installed plugin provides it.
pub(crate) fn make(factory: &str, name: Option<&str>) -> Result<gst::Element> {
    let mut b = gst::ElementFactory::make(factory);
    if let Some(n) = name {
        b = b.name(n);
    }
    b.build()
        .map_err(|_| Error::MissingElement(factory.to_string()))
}

/// `element`'s always-present pad `name`; [`Error::Gst`] "`what` without `name` pad" when it
/// has none (a pipeline built wrong, not a runtime condition).
pub(crate) fn static_pad(
    element: &impl IsA<gst::Element>,
    name: &str,
    what: &str,
) -> Result<gst::Pad> {
    element
        .static_pad(name)
        .ok_or_else(|| Error::Gst(format!("{what} without {name} pad")))
}

/// Adds to `bin` a ghost pad `name` of `target` (how a bin shows its inner chain's ends).
pub(crate) fn add_ghost_pad(bin: &gst::Bin, name: &str, target: &gst::Pad) -> Result<()> {
    let ghost = gst::GhostPad::builder_with_target(target)?
        .name(name)
        .build();
    bin.add_pad(&ghost)?;
    Ok(())
}

/// Whether a GStreamer element factory is installed.
pub fn has_element(factory: &str) -> bool {
    crate::init().is_ok() && gst::ElementFactory::find(factory).is_some()
}

/// A pad probe that stays for the life of its owner: the id kept beside its pad, the probe
/// removed when this is dropped (its owner's teardown). Probes that remove themselves (they
/// return [`gst::PadProbeReturn::Remove`]) and short-lived blocking probes are not kept here:
/// removing an id twice makes GStreamer warn.
pub(crate) struct PadProbe {
    pad: gst::Pad,
    id: Option<gst::PadProbeId>,
}

impl PadProbe {
    /// Adds `func` to `pad` for `mask`; `None` when the pad refused it (a pad being torn down).
    pub(crate) fn add<F>(pad: &gst::Pad, mask: gst::PadProbeType, func: F) -> Option<PadProbe>
    where
        F: Fn(&gst::Pad, &mut gst::PadProbeInfo) -> gst::PadProbeReturn + Send + Sync + 'static,
    {
        let id = pad.add_probe(mask, func)?;
        Some(PadProbe {
            pad: pad.clone(),
            id: Some(id),
        })
    }
}

impl Drop for PadProbe {
    fn drop(&mut self) {
        if let Some(id) = self.id.take() {
            self.pad.remove_probe(id);
        }
    }
}
