//! Without NVRTC the error is typed and says where it looked and how to install it.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[test]
fn missing_nvrtc_is_a_typed_error_listing_the_search() {
    // Alone in this test binary: the variable is read before anything loads NVRTC.
    std::env::set_var(nvmm::nvrtc::NVRTC_ENV, "/nonexistent/openral-nvrtc");
    match nvmm::nvrtc::info() {
        Err(nvmm::Error::NvrtcMissing { searched }) => {
            assert_eq!(
                searched,
                vec![std::path::PathBuf::from("/nonexistent/openral-nvrtc")]
            );
            let msg = nvmm::Error::NvrtcMissing { searched }.to_string();
            assert!(msg.contains("pip install nvidia-cuda-nvrtc"), "{msg}");
            assert!(msg.contains("OPENRAL_NVRTC"), "{msg}");
        }
        other => panic!("expected NvrtcMissing, got {other:?}"),
    }
    assert!(matches!(
        nvmm::nvrtc::compile_cubin((9, 0)),
        Err(nvmm::Error::NvrtcMissing { .. })
    ));
    // The search list without the override names the wheel's folder and the CUDA toolkit.
    std::env::remove_var(nvmm::nvrtc::NVRTC_ENV);
    let paths = nvmm::nvrtc::search_paths();
    assert!(paths
        .iter()
        .any(|p| p.ends_with("targets/x86_64-linux/lib/libnvrtc.so.13")
            || p.ends_with("lib64/libnvrtc.so.13")));
    assert_eq!(
        paths.last().unwrap(),
        &std::path::PathBuf::from("libnvrtc.so.13")
    );
}
