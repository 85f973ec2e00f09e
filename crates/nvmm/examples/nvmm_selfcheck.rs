//! GPU self-check and kernel timing for the zero-copy tier, for a machine with a GPU and no
//! Rust toolchain (build here, carry the binary).
//!
//! ```text
//! nvmm_selfcheck [--bench-only] [--iters N] [--json PATH]
//!   1. device + NVRTC           which GPU, which libnvrtc, cubin or PTX
//!   2. correctness table        every photo x format x model input x fp32/fp16: kernel vs the
//!                               CPU reference (fp32 max |err|, fp16 max ULP), and the
//!                               reference vs detect's CPU preprocessing (packed formats)
//!   3. timing                   1920x1080 -> 640x640 NCHW: CUDA events over N launches,
//!                               L2-warm (one frame) and L2-cold (8 frames in rotation), against
//!                               the memory-traffic floor and a copy of as many bytes; the
//!                               launch shapes (pixels per thread, block) against each other;
//!                               detect's CPU preprocessing as baseline
//! ```
//! Prints tables and writes JSON (`--json`, default `$OUT/nvmm_selfcheck.json` when `$OUT` is
//! set). Exits non-zero if any check fails.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use common::{
    detect_format, max_abs_diff, max_ulp_f16, param_sets, surface_of, with_dtype, DevBuf, Packed,
};
use cudarc::driver::{result, sys};
use nvmm::reference::{preprocess, preprocess_f16};
use nvmm::{DType, Gpu, Launch, PixelFormat, PreprocessParams, Preprocessor, Resize, Stream};

struct Args {
    bench_only: bool,
    iters: usize,
    json: Option<std::path::PathBuf>,
}

fn args() -> Args {
    let mut a = Args {
        bench_only: false,
        iters: 1000,
        json: std::env::var_os("OUT").map(|o| std::path::Path::new(&o).join("nvmm_selfcheck.json")),
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--bench-only" => a.bench_only = true,
            "--iters" => a.iters = it.next().and_then(|v| v.parse().ok()).expect("--iters N"),
            "--json" => a.json = it.next().map(Into::into),
            other => panic!("unknown argument {other}"),
        }
    }
    a
}

fn main() {
    let args = args();
    let gpu = match Gpu::open(0) {
        Ok(g) => g,
        Err(e) => {
            println!("SKIP: no CUDA driver ({e})");
            return;
        }
    };
    let nv = nvmm::nvrtc::info().expect("NVRTC");
    println!(
        "device: {} (sm_{}{}), NVRTC {}.{} from {}",
        gpu.name(),
        gpu.compute_capability().0,
        gpu.compute_capability().1,
        nv.version.0,
        nv.version.1,
        nv.path.display()
    );
    let mut json = serde_json::json!({
        "device": gpu.name(),
        "compute_capability": [gpu.compute_capability().0, gpu.compute_capability().1],
        "nvrtc": {"path": nv.path, "version": [nv.version.0, nv.version.1]},
    });
    let mut failures = 0;
    if !args.bench_only {
        failures += correctness(&gpu, &mut json);
    }
    failures += timing(&gpu, args.iters, &mut json);
    if let Some(path) = &args.json {
        std::fs::write(path, serde_json::to_string_pretty(&json).unwrap()).unwrap();
        println!("wrote {}", path.display());
    }
    if failures > 0 {
        println!("FAILED: {failures} checks");
        std::process::exit(1);
    }
    println!("all checks passed");
}

fn correctness(gpu: &Gpu, json: &mut serde_json::Value) -> usize {
    println!(
        "\n{:<13} {:<6} {:<22} {:>12} {:>9} {:>14}",
        "photo", "format", "model input", "fp32 max err", "fp16 ULP", "ref vs detect"
    );
    let mut rows = Vec::new();
    let mut failures = 0;
    let mut build = None;
    for name in common::PHOTOS {
        let (rgb, w, h) = common::photo(name);
        for format in nvmm::KERNEL_FORMATS {
            let p = Packed::new(&rgb, w, h, format, 48);
            let buf = DevBuf::upload(gpu, &p.bytes);
            let surface = surface_of(&p, &buf, gpu.ordinal() as u32);
            for (pname, params) in param_sets() {
                let mut pre = Preprocessor::new(gpu, with_dtype(&params, DType::F32)).unwrap();
                build = Some(pre.build());
                let got = pre
                    .run(&surface, Stream::DEFAULT)
                    .unwrap()
                    .to_host_f32()
                    .unwrap();
                let want = preprocess(&p.host_frame(), &params).unwrap();
                let err = max_abs_diff(&got, &want);
                let mut pre16 = Preprocessor::new(gpu, with_dtype(&params, DType::F16)).unwrap();
                let got16 = pre16
                    .run(&surface, Stream::DEFAULT)
                    .unwrap()
                    .to_host_f16()
                    .unwrap();
                let ulp = max_ulp_f16(&got16, &preprocess_f16(&p.host_frame(), &params).unwrap());
                let vs_detect = detect_format(format).map(|df| {
                    let view = detect::ImageView::new(&p.bytes, w, h, p.pitch[0], df).unwrap();
                    let mut theirs = vec![0f32; params.tensor_len()];
                    detect::preprocess(&view, &params.config, &mut theirs).unwrap();
                    max_abs_diff(&want, &theirs)
                });
                let ok = err <= 1e-5 && ulp <= 1 && vs_detect.is_none_or(|d| d <= 1e-5);
                failures += usize::from(!ok);
                println!(
                    "{name:<13} {:<6} {pname:<22} {err:>12.3e} {ulp:>9} {:>14}{}",
                    format.as_str(),
                    vs_detect.map_or("n/a (NV12)".into(), |d| format!("{d:.3e}")),
                    if ok { "" } else { "  FAIL" }
                );
                rows.push(serde_json::json!({
                    "photo": name, "format": format.as_str(), "input": pname,
                    "fp32_max_abs_err": err, "fp16_max_ulp": ulp, "reference_vs_detect": vs_detect, "ok": ok,
                }));
            }
        }
    }
    println!("kernel build: {build:?}");
    json["correctness"] = serde_json::Value::Array(rows);
    json["kernel_build"] = serde_json::json!(format!("{build:?}"));
    failures
}

/// Mean milliseconds per launch of `f` over `iters` launches, timed with CUDA events.
fn time_launches(gpu: &Gpu, iters: usize, f: impl FnMut(usize)) -> f64 {
    time_launches_host(gpu, iters, f).0
}

/// As [`time_launches`], plus the host's wall-clock milliseconds per submission (when it is
/// close to the device time, the launches were host-bound and the device time is an upper
/// bound of the kernel's).
fn time_launches_host(gpu: &Gpu, iters: usize, mut f: impl FnMut(usize)) -> (f64, f64) {
    gpu.bind().unwrap();
    let flags = sys::CUevent_flags::CU_EVENT_DEFAULT;
    let (start, stop) = (
        result::event::create(flags).unwrap(),
        result::event::create(flags).unwrap(),
    );
    for i in 0..iters.min(100) {
        f(i);
    }
    unsafe {
        result::event::record(start, std::ptr::null_mut()).unwrap();
        let t = Instant::now();
        for i in 0..iters {
            f(i);
        }
        let host_ms = t.elapsed().as_secs_f64() * 1e3 / iters as f64;
        result::event::record(stop, std::ptr::null_mut()).unwrap();
        result::event::synchronize(stop).unwrap();
        let ms = result::event::elapsed(start, stop).unwrap();
        result::event::destroy(start).unwrap();
        result::event::destroy(stop).unwrap();
        (f64::from(ms) / iters as f64, host_ms)
    }
}

/// Achievable bandwidth, bytes/s: a device-to-device copy of 64 MiB (beyond the 50 MB L2);
/// printed beside the floor `traffic` bytes would take at it and at `nominal_bw`.
fn copy_bandwidth(gpu: &Gpu, traffic: f64, nominal_bw: f64) -> f64 {
    let copy_bytes = 64 << 20;
    let a = DevBuf::upload(gpu, &vec![1u8; copy_bytes]);
    let b = DevBuf::upload(gpu, &vec![0u8; copy_bytes]);
    let copy_ms = time_launches(gpu, 50, |_| unsafe {
        result::memcpy_dtod_async(b.ptr, a.ptr, copy_bytes, std::ptr::null_mut()).unwrap();
    });
    let measured_bw = 2.0 * copy_bytes as f64 / (copy_ms * 1e-3);
    drop((a, b));
    println!(
        "memcpy DtoD 64 MiB: {:.1} us -> {:.2} TB/s achievable; floor for {:.1} MB of traffic: {:.2} us nominal ({:.2} TB/s), {:.2} us at the measured rate",
        copy_ms * 1e3,
        measured_bw / 1e12,
        traffic / 1e6,
        traffic / nominal_bw * 1e6,
        nominal_bw / 1e12,
        traffic / measured_bw * 1e6
    );
    measured_bw
}

/// One row per kernel configuration: L2-warm and L2-cold times against the floor at
/// `measured_bw` and a copy of as many bytes (and, for two of them, every launch shape).
fn kernel_rows(
    gpu: &Gpu,
    iters: usize,
    rgb: &[u8],
    (w, h): (usize, usize),
    measured_bw: f64,
) -> Vec<serde_json::Value> {
    // What a copy moving the same bytes costs at this size, L2-cold (8 sources in rotation):
    // the floor a kernel of this size can reach, launch and ramp-up included.
    let same_bytes = |traffic: f64| -> f64 {
        let n = (traffic / 2.0) as usize;
        let src: Vec<DevBuf> = (0..8).map(|_| DevBuf::upload(gpu, &vec![1u8; n])).collect();
        let dst = DevBuf::upload(gpu, &vec![0u8; n]);
        time_launches(gpu, iters, |i| unsafe {
            result::memcpy_dtod_async(dst.ptr, src[i % 8].ptr, n, std::ptr::null_mut()).unwrap();
        })
    };

    let mut rows = Vec::new();
    for (format, resize, dtype) in [
        (PixelFormat::Rgba, Resize::Stretch, DType::F32),
        (PixelFormat::Rgba, Resize::Letterbox, DType::F32),
        (PixelFormat::Rgba, Resize::Stretch, DType::F16),
        (PixelFormat::Bgrx, Resize::Stretch, DType::F32),
        (PixelFormat::Rgb, Resize::Stretch, DType::F32),
        (PixelFormat::Nv12, Resize::Stretch, DType::F32),
    ] {
        let p = Packed::new(rgb, w, h, format, 0);
        // 8 copies of the frame (8 x 8.3 MB > 50 MB L2) so rotating through them reads DRAM.
        let bufs: Vec<DevBuf> = (0..8).map(|_| DevBuf::upload(gpu, &p.bytes)).collect();
        let surfaces: Vec<_> = bufs.iter().map(|b| surface_of(&p, b, 0)).collect();
        let mut params = PreprocessParams::rtdetr_640();
        params.resize = resize;
        params.dtype = dtype;
        // This format's traffic: its frame read once, the tensor written once.
        let moved = (p.bytes.len() + 3 * 640 * 640 * dtype.size()) as f64;
        let floor_us = moved / measured_bw * 1e6;
        let copy_us = same_bytes(moved) * 1e3;
        let mut pre = Preprocessor::new(gpu, params.clone()).unwrap();
        let warm = time_launches(gpu, iters, |_| {
            pre.run(&surfaces[0], Stream::DEFAULT).unwrap();
        });
        let (cold, submit) = time_launches_host(gpu, iters, |i| {
            pre.run(&surfaces[i % 8], Stream::DEFAULT).unwrap();
        });
        println!(
            "{:<8} {:<10} {:<5} {:>10.2} {:>10.2} {:>10.2} {:>12.2} {:>11.2} {:>10.2}",
            format.as_str(),
            format!("{resize:?}"),
            format!("{dtype:?}"),
            moved / 1e6,
            warm * 1e3,
            cold * 1e3,
            floor_us,
            cold * 1e3 / floor_us,
            copy_us,
        );
        let mut row = serde_json::json!({
            "format": format.as_str(), "resize": format!("{resize:?}"), "dtype": format!("{dtype:?}"),
            "bytes_moved": moved, "floor_us_measured_bw": floor_us, "copy_same_bytes_us": copy_us,
            "l2_warm_us": warm * 1e3, "l2_cold_us": cold * 1e3, "host_submit_us": submit * 1e3,
            "cold_over_floor": cold * 1e3 / floor_us, "target_1_2x_floor_met": cold * 1e3 / floor_us <= 1.2,
        });
        if resize == Resize::Stretch
            && dtype == DType::F32
            && matches!(format, PixelFormat::Rgba | PixelFormat::Nv12)
        {
            row["launches"] = launches(gpu, iters, &params, &surfaces, floor_us);
        }
        rows.push(row);
    }
    rows
}

/// Baseline: the CPU tier's preprocessing of the same frame (RGBA -> 640x640 fp32), which
/// the zero-copy tier replaces (and which would still need the tensor uploaded); median us.
fn cpu_baseline_us(rgb: &[u8], w: usize, h: usize) -> f64 {
    let p = Packed::new(rgb, w, h, PixelFormat::Rgba, 0);
    let view =
        detect::ImageView::new(&p.bytes, w, h, p.pitch[0], detect::PixelFormat::Rgba).unwrap();
    let cfg = PreprocessParams::rtdetr_640().config;
    let mut cpu = detect::Preprocessor::new(cfg).unwrap();
    let mut out = vec![0f32; 3 * 640 * 640];
    let mut times: Vec<f64> = (0..30)
        .map(|_| {
            let t = Instant::now();
            cpu.run(&view, &mut out).unwrap();
            t.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    times.sort_by(f64::total_cmp);
    teebus::percentile(&times, 0.5).unwrap_or(f64::NAN)
}

fn timing(gpu: &Gpu, iters: usize, json: &mut serde_json::Value) -> usize {
    let (w, h) = (1920usize, 1080usize);
    let rgb = common::noise(w * h * 3, 42);
    // Memory traffic of one launch: the whole RGBA frame read once (every cache line holds
    // sampled pixels) plus the fp32 tensor written once.
    let tensor_bytes = 3 * 640 * 640 * 4;
    let frame_bytes = w * h * 4;
    let traffic = (frame_bytes + tensor_bytes) as f64;
    // Nominal DRAM bandwidth: H200 HBM3e 4.8 TB/s, H100 PCIe 2.0 TB/s, H100 SXM HBM3 3.35 TB/s.
    let nominal_bw = match gpu.name() {
        n if n.contains("H200") => 4.8e12,
        n if n.contains("H100") && n.contains("PCIe") => 2.0e12,
        _ => 3.35e12,
    };
    println!("\ntiming: {w}x{h} -> 640x640 NCHW, {iters} launches each (CUDA events)");

    let measured_bw = copy_bandwidth(gpu, traffic, nominal_bw);
    println!(
        "{:<8} {:<10} {:<5} {:>10} {:>10} {:>10} {:>12} {:>11} {:>10}",
        "format",
        "resize",
        "dtype",
        "MB moved",
        "L2-warm us",
        "L2-cold us",
        "floor us",
        "cold/floor",
        "copy us"
    );
    let rows = kernel_rows(gpu, iters, &rgb, (w, h), measured_bw);
    let cpu_us = cpu_baseline_us(&rgb, w, h);
    let gpu_us = rows[0]["l2_cold_us"].as_f64().unwrap();
    println!(
        "baseline: detect CPU preprocessing RGBA 1080p -> 640x640 fp32: {cpu_us:.0} us (median of 30, one core); GPU kernel {gpu_us:.2} us -> {:.0}x",
        cpu_us / gpu_us
    );
    json["timing"] = serde_json::json!({
        "frame": [w, h], "output": [640, 640], "iters": iters,
        "traffic_bytes": traffic, "nominal_TBs": nominal_bw / 1e12, "floor_us_nominal": traffic / nominal_bw * 1e6,
        "memcpy_dtod_TBs": measured_bw / 1e12, "floor_us_measured_bw": traffic / measured_bw * 1e6,
        "kernels": rows, "cpu_detect_preprocess_us": cpu_us, "speedup_vs_cpu": cpu_us / gpu_us,
    });
    // A launch shape that computes anything else is a failure (they must agree bit for bit).
    rows.iter()
        .filter_map(|r| r["launches"].as_array())
        .flatten()
        .filter(|l| l["same_as_default"] != serde_json::Value::Bool(true))
        .count()
}

/// Every [`Launch::CANDIDATES`] shape on the same frames: identical output to the default
/// launch, bit for bit (a mismatch is printed as FAIL and fails the run's correctness
/// verdict in the JSON), and its L2-cold time.
fn launches(
    gpu: &Gpu,
    iters: usize,
    params: &PreprocessParams,
    surfaces: &[nvmm::GpuSurface],
    floor_us: f64,
) -> serde_json::Value {
    // The first shape is the default: every other one is compared with its output.
    assert_eq!(Launch::CANDIDATES[0], Launch::DEFAULT);
    let mut want: Option<Vec<f32>> = None;
    let mut out = Vec::new();
    for launch in Launch::CANDIDATES {
        let mut pre = Preprocessor::with_launch(gpu, params.clone(), launch).unwrap();
        let got = pre
            .run(&surfaces[0], Stream::DEFAULT)
            .unwrap()
            .to_host_f32()
            .unwrap();
        let want = want.get_or_insert_with(|| got.clone());
        let same = got.len() == want.len()
            && got
                .iter()
                .zip(want.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits());
        let cold = time_launches(gpu, iters, |i| {
            pre.run(&surfaces[i % surfaces.len()], Stream::DEFAULT)
                .unwrap();
        }) * 1e3;
        println!(
            "    launch px {} block {:>3}x{:<2} L2-cold {cold:>6.2} us  {:>5.2}x floor{}",
            launch.px,
            launch.block.0,
            launch.block.1,
            cold / floor_us,
            if same {
                ""
            } else {
                "  FAIL: differs from the default launch"
            }
        );
        out.push(serde_json::json!({
            "px": launch.px, "block": [launch.block.0, launch.block.1], "l2_cold_us": cold,
            "cold_over_floor": cold / floor_us, "same_as_default": same,
        }));
    }
    serde_json::Value::Array(out)
}
