//! Helpers shared by the integration tests: fixture paths, photos, JSON, the runtime.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

#[path = "../../../../tests/fixtures/detect/fixtures.rs"]
mod fixture_files;
#[allow(unused_imports)] // each test binary uses some of them
pub use fixture_files::{assert_matches_case, fixtures, json, photo, skip};

/// The bundled NanoDet model (copied into the repository under rskills/).
pub fn nanodet_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../rskills/nanodet-coco/nanodet-g-416-coco.onnx")
}

/// Set (to anything but `0` or empty) where ONNX Runtime must be present: `make check-rust`
/// sets it, so a missing or wrong `ORT_DYLIB_PATH` fails the run instead of skipping its tests.
pub const REQUIRE_ORT: &str = "OPENRAL_REQUIRE_ORT";

/// Whether `var` is set to something other than `""` or `0`.
pub fn required(var: &str) -> bool {
    std::env::var_os(var).is_some_and(|v| !v.is_empty() && v != "0")
}

/// Loads ONNX Runtime from `$ORT_DYLIB_PATH`. Without one: `None` after a visible SKIP line, or
/// a failure where [`REQUIRE_ORT`] says the runtime is required.
pub fn runtime(test: &str) -> Option<detect::RuntimeInfo> {
    let path = std::env::var_os("ORT_DYLIB_PATH");
    if !path
        .as_ref()
        .is_some_and(|p| std::path::Path::new(p).is_file())
    {
        let why = format!(
            "ORT_DYLIB_PATH ({path:?}) does not name a libonnxruntime (pip install onnxruntime; \
             export ORT_DYLIB_PATH=.../onnxruntime/capi/libonnxruntime.so.1.*)"
        );
        assert!(
            !required(REQUIRE_ORT),
            "{test}: ONNX Runtime is required here ({REQUIRE_ORT} is set) but {why}"
        );
        skip(test, &why);
        return None;
    }
    Some(detect::runtime::init(None).expect("ONNX Runtime loads from ORT_DYLIB_PATH"))
}

#[track_caller]
pub fn assert_close(a: f32, b: f32, tol: f32, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b} (tolerance {tol})");
}
