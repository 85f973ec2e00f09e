//! The crate's one error type.

use std::path::PathBuf;

/// Everything that can go wrong in the GPU tier.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No CUDA driver (`libcuda.so.1`) could be loaded, or it has no usable device.
    #[error("no CUDA driver: {0}")]
    NoDriver(String),
    /// NVRTC (`libnvrtc.so.13`) was not found in any of the places searched.
    #[error(
        "NVRTC (libnvrtc.so.13) not found; searched: {}. Install it with \
         `pip install nvidia-cuda-nvrtc==13.*` or point OPENRAL_NVRTC at the file or its folder",
        searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    NvrtcMissing {
        /// Every file and folder that was tried, in order.
        searched: Vec<PathBuf>,
    },
    /// NVRTC rejected the kernel (or an option) for this architecture.
    #[error("NVRTC could not compile the kernel for sm_{}{}: {log}", arch.0, arch.1)]
    Compile {
        /// The target compute capability (major, minor).
        arch: (u32, u32),
        /// NVRTC's compile log, or the failing call's error.
        log: String,
    },
    /// A CUDA driver call failed (the message names the call).
    #[error("CUDA error: {0}")]
    Cuda(String),
    /// A frame description (GpuSurface, NvBufSurface, host image) is inconsistent or unusable.
    #[error("bad surface: {0}")]
    BadSurface(String),
    /// A valid request this crate does not handle (format, layout, memory type, parameter).
    #[error("unsupported: {0}")]
    Unsupported(String),
}

impl Error {
    /// A stable, machine-readable name of the variant (the Python exception's `.code`).
    pub fn code(&self) -> &'static str {
        match self {
            Error::NoDriver(_) => "no_driver",
            Error::NvrtcMissing { .. } => "nvrtc_missing",
            Error::Compile { .. } => "compile_failed",
            Error::Cuda(_) => "cuda",
            Error::BadSurface(_) => "bad_surface",
            Error::Unsupported(_) => "unsupported",
        }
    }
}

/// `Result` with [`enum@Error`].
pub type Result<T> = std::result::Result<T, Error>;
