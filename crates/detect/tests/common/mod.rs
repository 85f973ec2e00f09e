//! Helpers shared by the integration tests: fixture paths, photos, JSON, the runtime.
#![allow(dead_code, clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

#[path = "../../../../tests/fixtures/detect/fixtures.rs"]
mod fixture_files;
#[allow(unused_imports)] // each test binary uses some of them
pub use fixture_files::{fixtures, json, photo};

/// The bundled NanoDet model (copied into the repository under rskills/).
pub fn nanodet_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../rskills/nanodet-coco/nanodet-g-416-coco.onnx")
}

/// Loads ONNX Runtime from $ORT_DYLIB_PATH, or returns `None` after printing why the caller
/// should skip.
pub fn runtime(test: &str) -> Option<detect::RuntimeInfo> {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if std::path::Path::new(&p).is_file() => {}
        _ => {
            eprintln!(
                "SKIP {test}: ORT_DYLIB_PATH does not name a libonnxruntime (pip install \
                 onnxruntime; export ORT_DYLIB_PATH=.../onnxruntime/capi/libonnxruntime.so.1.*)"
            );
            return None;
        }
    }
    Some(detect::runtime::init(None).expect("ONNX Runtime loads from ORT_DYLIB_PATH"))
}

#[track_caller]
pub fn assert_close(a: f32, b: f32, tol: f32, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b} (tolerance {tol})");
}
