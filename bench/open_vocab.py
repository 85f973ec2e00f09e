"""Benchmark: the open-vocabulary tiers.

1. OmDet-Turbo (ZEROSHOT_HF) over the 266-class indoor vocabulary, per frame, on CPU: ours
   (text tokenized and embedded once, embedding caches sized for the vocabulary) against the
   plain transformers recipe, which runs the processor on image *and* text every frame with the
   model's default 100-entry caches (266 labels evict each other: the text encoder re-runs on
   every frame). Also the recipe with the text tokenized once but the default caches (the
   text-encoder share alone). Same frames, same model, same run. The model is the tiny
   OmDet-Turbo the tests build (``tests/fixtures/make_omdet_fixture.py``), or ``--model DIR``
   (e.g. a downloaded ``omlab/omdet-turbo-swin-tiny-hf``), or ``--full-size`` (random weights
   at the real Swin-T / CLIP-B dimensions: the real text/vision cost balance).
2. The VLM sidecar's round trip: ``LocateAnythingDetector.detect`` (fit + JPEG, msgpack, ZMQ,
   the real server process, parse, ObjectsMetadata) against the bare scripted-backend call in
   process, on 1280x720 frames; over ipc and loopback TCP, JPEG and raw RGB.

Target (issue 6): ours ≥ 2x the recipe (p50). Each part asked for (``--parts``) needs its extra:
the hf extra for part 1 (``make bench`` runs this bench in the hf venv), the sidecar extra for
part 2; a part that cannot run leaves its baseline not run, which the tables say and which makes
the exit status non-zero (``--no-baseline`` accepts it).
Run: ``python -m bench.open_vocab [--frames N] [--model DIR | --full-size] [--no-baseline]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import Report, arg_parser, summary
from openral.bus import Frame
from openral.schemas import DetectorManifest, load_manifest
from openral.skills import SkillRegistry

ROOT = Path(__file__).resolve().parent.parent


def frames_720p() -> list[np.ndarray]:
    """Real photos resized to 1280x720 RGB."""
    from PIL import Image

    from openral.bus import default_photos_dir

    return [
        np.asarray(Image.open(p).convert("RGB").resize((1280, 720), Image.Resampling.BILINEAR))
        for p in sorted(default_photos_dir().glob("*.jpg"))
    ]


def _time(fn: Callable[[np.ndarray], Any], frames: list[np.ndarray], n: int) -> list[float]:
    fn(frames[0])  # warm-up
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(frames[i % len(frames)])
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def _interleaved(
    fns: dict[str, Callable[[np.ndarray], Any]], frames: list[np.ndarray], n: int
) -> dict[str, list[float]]:
    """Times each variant on the same frames, taking turns frame by frame (a busy machine's
    slow spells then hit every variant alike)."""
    names = list(fns)
    for fn in fns.values():
        fn(frames[0])  # warm-up
    out: dict[str, list[float]] = {k: [] for k in names}
    for i in range(n):
        frame = frames[i % len(frames)]
        for k in names[i % len(names) :] + names[: i % len(names)]:
            t0 = time.perf_counter()
            fns[k](frame)
            out[k].append((time.perf_counter() - t0) * 1e3)
    return out


def _omdet_manifest(tmp: Path, weights: Path) -> DetectorManifest:
    import shutil

    dst = tmp / "omdet-turbo-indoor"
    shutil.copytree(ROOT / "rskills" / "omdet-turbo-indoor", dst)
    y = (dst / "rskill.yaml").read_text()
    (dst / "rskill.yaml").write_text(y.replace("hf://omlab/omdet-turbo-swin-tiny-hf", str(weights)))
    m = load_manifest(dst)
    assert isinstance(m, DetectorManifest)
    return m


def _build_full_size(out: Path) -> Path:
    """OmDet-Turbo at the Hub model's dimensions (HF Swin-T, CLIP text 512 x 12), random."""
    import torch
    from transformers import (
        CLIPTextConfig,
        OmDetTurboConfig,
        OmDetTurboForObjectDetection,
        OmDetTurboProcessor,
        SwinConfig,
    )

    sys.path.insert(0, str(ROOT / "tests" / "fixtures"))
    from make_omdet_fixture import build_tiny_omdet

    tiny = build_tiny_omdet(out / "tokenizer-donor")
    processor = OmDetTurboProcessor.from_pretrained(tiny)
    processor.image_processor.size = {"height": 640, "width": 640}
    tok = processor.tokenizer
    cfg = OmDetTurboConfig(
        backbone_config=SwinConfig(image_size=640, out_indices=[2, 3, 4]),
        text_config=CLIPTextConfig(
            vocab_size=len(tok),
            bos_token_id=tok.convert_tokens_to_ids("<|startoftext|>"),
            eos_token_id=tok.convert_tokens_to_ids("<|endoftext|>"),
            pad_token_id=tok.convert_tokens_to_ids("<|endoftext|>"),
        ),
        use_timm_backbone=False,
        apply_layernorm_after_vision_backbone=False,
    )
    torch.manual_seed(0)
    model = OmDetTurboForObjectDetection(cfg).eval()
    path = out / "omdet-full-size"
    model.save_pretrained(path)
    processor.save_pretrained(path)
    return path


def bench_omdet(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    import torch
    from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

    from openral.detectors import OmDetTurboDetector

    if args.model:
        weights, which = Path(args.model), f"checkpoint {args.model}"
    elif args.full_size:
        weights, which = _build_full_size(tmp), "full-size OmDet-Turbo Swin-T (random weights)"
    else:
        sys.path.insert(0, str(ROOT / "tests" / "fixtures"))
        from make_omdet_fixture import build_tiny_omdet

        weights, which = build_tiny_omdet(tmp / "omdet-tiny"), "tiny OmDet-Turbo (test fixture)"
    manifest = _omdet_manifest(tmp, weights)
    labels = manifest.detector.resolved_labels
    thr = float(manifest.detector.score_threshold or 0.3)
    frames = frames_720p()
    n = args.frames

    dev = args.device
    ours = OmDetTurboDetector(manifest, weights=weights, device=dev)

    processor = AutoProcessor.from_pretrained(weights)
    plain = AutoModelForZeroShotObjectDetection.from_pretrained(weights).eval().to(dev)
    task = f"Detect {', '.join(labels)}."

    def done(res: Any) -> Any:
        # Results on the host, as ours returns them (a GPU run is otherwise still queued).
        return [{k: v.tolist() if hasattr(v, "tolist") else v for k, v in r.items()} for r in res]

    def recipe(frame: np.ndarray) -> Any:
        with torch.inference_mode():
            inputs = processor(images=frame.copy(), text=labels, task=task, return_tensors="pt")
            out = plain(**inputs.to(dev))
            return done(processor.post_process_grounded_object_detection(
                out, text_labels=labels, threshold=thr, nms_threshold=0.3,
                target_sizes=[frame.shape[:2]],
            ))  # fmt: skip

    text = dict(ours._text_inputs)

    def pretokenized(frame: np.ndarray) -> Any:
        with torch.inference_mode():
            pix = processor.image_processor(images=frame.copy(), return_tensors="pt")
            out = plain(pixel_values=pix["pixel_values"].to(dev), **text)
            return done(
                processor.post_process_grounded_object_detection(
                    out, threshold=thr, nms_threshold=0.3, target_sizes=[frame.shape[:2]]
                )
            )

    ms = _interleaved({"ours": ours.detect, "recipe": recipe, "pretok": pretokenized}, frames, n)
    ours_ms, recipe_ms, pretok_ms = ms["ours"], ms["recipe"], ms["pretok"]
    ours.close()
    res = {
        "model": which,
        "device": dev if dev == "cpu" else torch.cuda.get_device_name(),
        "torch_threads": torch.get_num_threads(),
        "classes": len(labels),
        "frames": n,
        "frame_size": "1280x720 RGB",
        "ours_ms": summary(ours_ms),
        "recipe_ms": summary(recipe_ms),
        "pretokenized_default_cache_ms": summary(pretok_ms),
    }
    res["speedup_p50"] = res["recipe_ms"]["p50"] / res["ours_ms"]["p50"]
    res["speedup_vs_pretokenized_p50"] = (
        res["pretokenized_default_cache_ms"]["p50"] / res["ours_ms"]["p50"]
    )
    return res


def bench_sidecar(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    from openral.detectors import LocateAnythingDetector
    from openral.sidecar import protocol

    sys.path.insert(0, str(ROOT / "tests"))
    from scripted_sidecar import SCRIPT, ScriptedBackend

    m = SkillRegistry.default().get("locateanything-3b-nf4")
    assert isinstance(m, DetectorManifest)
    answer = (
        "<ref>mug</ref><box><100><200><300><400></box><ref>bread</ref><box><5><5><90><80></box>"
    )
    script = tmp / "answers.json"
    script.write_text(json.dumps([answer]))
    frames = frames_720p()
    n = args.sidecar_frames

    backend = ScriptedBackend(script)
    query = list(m.detector.default_query or [])
    req = protocol.DetectRequest(
        id=1, image=b"", encoding="jpeg", width=640, height=360, query=query
    )
    bare_ms = _time(lambda _f: backend.detect(req), frames, n)

    res: dict[str, Any] = {"frames": n, "frame_size": "1280x720 RGB", "bare_ms": summary(bare_ms)}
    variants = [
        ("ipc_jpeg", f"ipc://{tmp}/sock/la.sock", "jpeg"),
        ("ipc_rgb8", f"ipc://{tmp}/sock/la.sock", "rgb8"),
        ("tcp_jpeg", "tcp://127.0.0.1:57157", "jpeg"),
    ]
    for name, endpoint, enc in variants:
        det = LocateAnythingDetector(
            m,
            endpoint=endpoint,
            backend=f"scripted:{script}",
            image_encoding=enc,
            python=sys.executable,
            server_script=SCRIPT,
        )
        try:
            ms = _time(lambda f, d=det: d.detect(Frame(f)), frames, n)
            assert det.detect(Frame(frames[0])).detections, "the scripted answer parses"
            if name == "ipc_jpeg":
                res["fit_and_jpeg_ms"] = summary(_time(det._prepare_image, frames, n))
        finally:
            det.close()
        res[f"{name}_ms"] = summary(ms)
        res[f"{name}_overhead_p50_ms"] = res[f"{name}_ms"]["p50"] - res["bare_ms"]["p50"]
    return res


def main() -> int:
    ap = arg_parser(__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=30, help="OmDet frames per variant")
    ap.add_argument("--sidecar-frames", type=int, default=300, help="sidecar requests per variant")
    ap.add_argument("--model", default=None, help="an OmDet-Turbo checkpoint folder")
    ap.add_argument("--full-size", action="store_true", help="random weights, real dimensions")
    ap.add_argument("--device", default="cpu", help="torch device for OmDet (cpu, cuda)")
    ap.add_argument("--parts", default="omdet,sidecar", help="which parts to run (comma separated)")
    args = ap.parse_args()
    rep = Report.of("open_vocab", args)
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        parts = {p.strip() for p in args.parts.split(",")}
        if "omdet" not in parts:
            out["omdet"] = {"skipped": "not asked for (--parts)"}
        else:
            hf = all(importlib.util.find_spec(x) for x in ("torch", "transformers", "torchvision"))
            missing = None if hf else "the hf extra (torch, transformers, torchvision) is missing"
            recipe = "the transformers recipe"
            if rep.baseline(recipe, missing):
                out["omdet"] = bench_omdet(args, tmp)
            else:
                out["omdet"] = {"skipped": missing}
            o = out["omdet"]
            rep.table(
                f"OmDet-Turbo, {o.get('classes', '-')} classes, {o.get('model', '-')}, "
                f"{o.get('device', '-')} ({o.get('torch_threads', '-')} CPU threads), per frame",
                ["variant", "p50 ms", "p99 ms", "ours speedup (p50)"],
                [
                    ["ours: text once, caches sized",
                     *_p50_p99(o, "ours_ms"), 1.0 if "ours_ms" in o else "-"],
                    ["recipe: processor(image, text) every frame, default cache",
                     *_p50_p99(o, "recipe_ms"), o.get("speedup_p50", "-")],
                    ["text tokenized once, default cache (text encoder every frame)",
                     *_p50_p99(o, "pretokenized_default_cache_ms"),
                     o.get("speedup_vs_pretokenized_p50", "-")],
                ],
                of=[recipe],
            )  # fmt: skip
            rep.target("OmDet ours ÷ recipe speed (p50)", o.get("speedup_p50"), 2.0, ">=", "x")
        if "sidecar" not in parts:
            out["sidecar"] = {"skipped": "not asked for (--parts)"}
        else:
            zmq = all(importlib.util.find_spec(x) for x in ("zmq", "msgpack"))
            missing = None if zmq else "the sidecar extra (pyzmq, msgpack) is missing"
            bare = "the bare backend call in process"
            if rep.baseline(bare, missing):
                out["sidecar"] = s = bench_sidecar(args, tmp)
                fit = s["fit_and_jpeg_ms"]
                rows = [["bare scripted backend call (in process)", s["bare_ms"]["p50"],
                         s["bare_ms"]["p99"], 0.0],
                        ["(client part: fit 1280x720 into 640x480 + JPEG)", fit["p50"],
                         fit["p99"], fit["p50"]]]  # fmt: skip
                for name, label in (
                    ("ipc_jpeg", "client.detect over ipc, JPEG"),
                    ("ipc_rgb8", "client.detect over ipc, raw RGB"),
                    ("tcp_jpeg", "client.detect over tcp 127.0.0.1, JPEG"),
                ):
                    ms = s[f"{name}_ms"]
                    rows.append([label, ms["p50"], ms["p99"], s[f"{name}_overhead_p50_ms"]])
            else:
                out["sidecar"] = {"skipped": missing}
                rows = [["all", "-", "-", "-"]]
            rep.table(
                "VLM sidecar round trip (scripted backend, 1280x720 frames sent at 640x360)",
                ["variant", "p50 ms", "p99 ms", "overhead p50 ms"],
                rows,
                of=[bare],
            )
    return rep.finish(out)


def _p50_p99(part: dict[str, Any], key: str) -> list[Any]:
    """p50 and p99 of ``part[key]``, dashes where the part did not run."""
    return [part[key]["p50"], part[key]["p99"]] if key in part else ["-", "-"]


if __name__ == "__main__":
    raise SystemExit(main())
