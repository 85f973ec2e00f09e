"""The zero-copy GPU tier: CUDA frames from the bus → NVRTC preprocessing → engine → detections.

A ``memory="cuda"`` branch delivers :class:`~openral.bus.CudaFrame` s (device pointers, mapped
in place); :class:`GpuZeroCopyDetector` runs the preprocessing kernel (``crates/nvmm``) on them
into a device tensor and hands that tensor, without a copy, to the engine:

* ONNX Runtime with the CUDA or TensorRT execution provider where the installed ONNX Runtime
  has one (IoBinding on the tensor's device pointer; the active providers are checked after the
  session is made — ONNX Runtime would otherwise fall back to the CPU silently), else
* torch, through DLPack (``torch.from_dlpack``), running the ONNX graph as torch operators
  (:class:`~openral.detectors.torch_onnx.TorchOnnxGraph`).

Post-processing (NanoDet's DFL decoding, thresholding, per-class NMS) runs on the device; only
the final detections are copied to the host.

Every choice is reported: :attr:`GpuZeroCopyDetector.engine_name` and
:attr:`GpuZeroCopyDetector.why` say which engine runs and why; nothing falls back silently.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from openral import _native
from openral.detectors.base import Detector, DetectorTier, RawDetection, metadata_from_boxes
from openral.detectors.onnx import _weights_path
from openral.errors import DetectorError, GpuError
from openral.schemas import DetectorManifest, ObjectsMetadata

__all__ = [
    "GpuZeroCopyDetector",
    "decode_nanodet_torch",
    "gpu_tier_unavailable",
    "greedy_nms_torch",
    "ort_gpu_providers",
]

Engine = Literal["auto", "torch", "onnxruntime"]


def ort_gpu_providers() -> list[str]:
    """The CUDA/TensorRT execution providers the installed ``onnxruntime`` package offers."""
    try:
        import onnxruntime as ort
    except Exception:
        return []
    return [
        p
        for p in ort.get_available_providers()
        if p in ("TensorrtExecutionProvider", "CUDAExecutionProvider")
    ]


def gpu_tier_unavailable(engine: str = "nanodet_onnx") -> str | None:
    """``None`` when the zero-copy tier can run ``engine`` here, else why not (one line)."""
    if engine not in ("nanodet_onnx",):
        return f"engine {engine} has no GPU post-processing yet (NanoDet has)"
    if not _native.cuda_driver_present():
        return "no CUDA driver (libcuda.so.1) on this host"
    try:
        _native.gpu_info(0)
    except GpuError as e:
        return str(e)
    try:
        _native.nvrtc_info()
    except GpuError as e:
        return f"NVRTC is missing ({e})"
    if not (_native.has_element("cudaupload") and _native.has_element("cudadownload")):
        return "GStreamer's cudaupload/cudadownload are not registered (nvcodec plugin)"
    if ort_gpu_providers():
        return None
    from openral.detectors.torch_onnx import torch_onnx_available

    why = torch_onnx_available()
    if why is not None:
        return f"no GPU engine: ONNX Runtime here is CPU-only and torch/onnx are missing ({why})"
    import torch

    if not torch.cuda.is_available():
        return "no GPU engine: ONNX Runtime here is CPU-only and torch has no CUDA"
    return None


def _nms_keep(boxes: Any, scores: Any, classes: Any, iou: float) -> Any:
    """Greedy per-class NMS on the device (torchvision's when present); returns kept indices,
    highest score first."""
    try:
        from torchvision.ops import batched_nms

        return batched_nms(boxes, scores, classes, iou)
    except Exception:  # torchvision missing or built for another torch: same rule in torch
        return greedy_nms_torch(boxes, scores, classes, iou)


def greedy_nms_torch(boxes: Any, scores: Any, classes: Any, iou: float) -> Any:
    """``torchvision.ops.batched_nms`` in plain torch, for installs without torchvision: the IoU
    matrix of the candidates is computed on their device, and only its N x N booleans (N = the
    candidates above threshold, tens) reach the host for the greedy pass."""
    import torch

    order = torch.sort(scores, descending=True, stable=True).indices
    b, c = boxes[order], classes[order]
    x1, y1, x2, y2 = b.unbind(1)
    area = (x2 - x1).clamp(min=0) * (y2 - y1).clamp(min=0)
    iw = (torch.minimum(x2[:, None], x2[None]) - torch.maximum(x1[:, None], x1[None])).clamp(min=0)
    ih = (torch.minimum(y2[:, None], y2[None]) - torch.maximum(y1[:, None], y1[None])).clamp(min=0)
    inter = iw * ih
    union = area[:, None] + area[None] - inter
    overlap = (inter / union.clamp(min=1e-12) > iou) & (c[:, None] == c[None])
    overlap = torch.triu(overlap, diagonal=1).cpu().numpy()  # N x N booleans, N = candidates
    keep: list[int] = []
    removed = np.zeros(len(order), bool)
    for i in range(len(order)):
        if removed[i]:
            continue
        keep.append(i)
        removed |= overlap[i]
    return order[torch.as_tensor(keep, device=order.device, dtype=torch.long)]


def decode_nanodet_torch(
    outputs: list[Any],
    *,
    input_size: tuple[int, int],
    num_classes: int,
    transform: tuple[float, float, float, float],
    frame_size: tuple[int, int],
    strides: tuple[int, ...] = (8, 16, 32),
    reg_max: int = 10,
    score_threshold: float = 0.35,
    nms_iou: float = 0.5,
) -> list[RawDetection]:
    """NanoDet's outputs (device tensors ``[1, n, C]`` scores and ``[1, n, 4*(reg_max+1)]``
    boxes per stride) → detections in frame pixels, the same rules as the CPU tier's decoder
    (strict threshold, DFL expectation, clip, drop empty boxes, per-class NMS, by score).
    Everything but the final list stays on the device."""
    import torch

    iw, ih = input_size
    bins = reg_max + 1
    levels: dict[int, dict[str, Any]] = {}
    points = {s: math.ceil(iw / s) * math.ceil(ih / s) for s in strides}
    for t in outputs:
        if t.dim() != 3 or t.shape[0] != 1:
            continue
        n, cols = int(t.shape[1]), int(t.shape[2])
        s = next((s for s, p in points.items() if p == n), None)
        if s is None:
            continue
        key = "scores" if cols == num_classes else "boxes" if cols == 4 * bins else None
        if key is not None:
            levels.setdefault(s, {})[key] = t[0]
    if any(len(levels.get(s, {})) != 2 for s in strides):
        raise DetectorError(
            f"NanoDet outputs do not match: expected [1, n, {num_classes}] and [1, n, {4 * bins}] "
            f"for n in {list(points.values())}, got {[tuple(t.shape) for t in outputs]}",
            code="model_mismatch",
        )
    all_boxes, all_scores, all_cls = [], [], []
    for s in strides:
        sc, bx = levels[s]["scores"].float(), levels[s]["boxes"].float()
        best, cls = sc.max(dim=1)
        idx = torch.nonzero(best > score_threshold).flatten()
        if idx.numel() == 0:
            continue
        cols = math.ceil(iw / s)
        cx = ((idx % cols).float() + 0.5) * s
        cy = (torch.div(idx, cols, rounding_mode="floor").float() + 0.5) * s
        prob = torch.softmax(bx[idx].reshape(-1, 4, bins), dim=-1)
        dist = (prob * torch.arange(bins, device=bx.device, dtype=prob.dtype)).sum(-1) * s
        all_boxes.append(
            torch.stack([cx - dist[:, 0], cy - dist[:, 1], cx + dist[:, 2], cy + dist[:, 3]], 1)
        )
        all_scores.append(best[idx])
        all_cls.append(cls[idx])
    if not all_boxes:
        return []
    boxes, scores, classes = torch.cat(all_boxes), torch.cat(all_scores), torch.cat(all_cls)
    sx, sy, px, py = transform
    fw, fh = frame_size
    boxes = torch.stack(
        [
            ((boxes[:, 0] - px) / sx).clamp(0, fw),
            ((boxes[:, 1] - py) / sy).clamp(0, fh),
            ((boxes[:, 2] - px) / sx).clamp(0, fw),
            ((boxes[:, 3] - py) / sy).clamp(0, fh),
        ],
        1,
    )
    ok = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    boxes, scores, classes = boxes[ok], scores[ok], classes[ok]
    if boxes.shape[0] == 0:
        return []
    keep = _nms_keep(boxes, scores, classes, nms_iou)
    keep = keep[torch.sort(scores[keep], descending=True, stable=True).indices]
    out = torch.cat([classes[keep, None].float(), scores[keep, None], boxes[keep]], 1).cpu()
    return [
        (int(r[0]), float(r[1]), float(r[2]), float(r[3]), float(r[4]), float(r[5]))
        for r in out.tolist()
    ]


class GpuZeroCopyDetector(Detector):
    """A NanoDet ONNX model on the GPU, fed by CUDA frames without a host copy.

    Args:
        manifest: The skill manifest (engine ``nanodet_onnx``).
        weights: Override of the manifest's model file.
        device: CUDA device ordinal.
        engine: ``auto`` (ONNX Runtime's CUDA/TensorRT provider when installed, else torch),
            ``onnxruntime`` or ``torch``.

    Raises:
        GpuError: no GPU, driver or NVRTC.
        DetectorError: the model can't run on the chosen engine (code says why).
    """

    tier = DetectorTier.GPU_ZERO_COPY

    def __init__(
        self,
        manifest: DetectorManifest,
        weights: Path | None = None,
        *,
        device: int = 0,
        engine: Engine = "auto",
    ):
        super().__init__(manifest)
        if manifest.resolved_engine != "nanodet_onnx":
            raise DetectorError(
                f"{manifest.name}: the GPU tier post-processes NanoDet only "
                f"(engine {manifest.resolved_engine}); use the CPU tier",
                code="tier_unavailable",
            )
        pre = manifest.preprocessing
        if pre is None:
            raise DetectorError(f"{manifest.name}: ONNX engines need a preprocessing block")
        self.weights = weights or _weights_path(manifest)
        c = manifest.detector
        self.input_size = tuple(c.input_size)
        self.nms_iou = float(c.nms_iou if c.nms_iou is not None else 1.0)
        self.device = device
        self.pre = _native.GpuPreprocessor(
            self.input_size[0],
            self.input_size[1],
            str(pre.color_order),
            float(pre.scale),
            [float(v) for v in pre.mean],
            [float(v) for v in pre.std],
            str(pre.resize),
            int(pre.pad_value),
            "float32",
            device,
        )
        providers = ort_gpu_providers()
        self._ort: Any = None
        self._graph: Any = None
        if engine == "onnxruntime" or (engine == "auto" and providers):
            self._init_ort(providers)
        else:
            self._init_torch()
        self.timings: dict[str, float] = {}

    # --- engines -------------------------------------------------------------------------
    def _init_ort(self, providers: list[str]) -> None:
        if not providers:
            raise DetectorError(
                "onnxruntime here has no CUDA or TensorRT execution provider "
                "(install onnxruntime-gpu), so it cannot read the device tensor",
                code="engine_unavailable",
            )
        import onnxruntime as ort

        opts = [(p, {"device_id": self.device}) for p in providers]
        sess = ort.InferenceSession(str(self.weights), providers=[*opts, "CPUExecutionProvider"])
        active = sess.get_providers()
        if active[0] not in providers:
            raise DetectorError(
                f"ONNX Runtime made the session on {active} instead of {providers}: refusing to "
                "run the GPU tier on the CPU",
                code="engine_unavailable",
            )
        self._ort = sess
        self.engine_name = f"onnxruntime {active[0]}"
        self.why = (
            f"ONNX Runtime {ort.__version__} with {active[0]} (IoBinding on the device tensor)"
        )

    def _init_torch(self) -> None:
        import torch

        from openral.detectors.torch_onnx import TorchOnnxGraph

        if not torch.cuda.is_available():
            raise GpuError("torch has no CUDA here: the torch engine of the GPU tier needs it")
        self._graph = TorchOnnxGraph(self.weights, f"cuda:{self.device}")
        self.engine_name = f"torch {torch.__version__} (CUDA)"
        self.why = (
            "ONNX Runtime here has no CUDA/TensorRT provider; the ONNX graph runs as torch "
            "operators on the device tensor through DLPack"
        )

    def _stream(self) -> Any:
        """The stream the engine runs on: torch's current one (the object, which the native
        layer reads the handle from), else 0, the default stream."""
        if self._graph is not None:
            import torch

            return torch.cuda.current_stream(self.device)
        return 0

    def _infer(self, tensor: _native.DeviceTensor) -> list[Any]:
        import torch

        if self._graph is not None:
            return list(self._graph(torch.from_dlpack(tensor)))
        sess = self._ort
        binding = sess.io_binding()
        inp = sess.get_inputs()[0]
        binding.bind_input(
            inp.name,
            "cuda",
            self.device,
            np.float16 if tensor.dtype == "float16" else np.float32,
            list(tensor.shape),
            tensor.ptr,
        )
        for o in sess.get_outputs():
            binding.bind_output(o.name, "cuda", self.device)
        sess.run_with_iobinding(binding)
        return [torch.from_dlpack(v) for v in binding.get_outputs()]

    # --- detection -----------------------------------------------------------------------
    def _decode(self, outputs: list[Any], width: int, height: int) -> list[RawDetection]:
        return decode_nanodet_torch(
            outputs,
            input_size=(int(self.input_size[0]), int(self.input_size[1])),
            num_classes=len(self.labels),
            transform=self.pre.transform_for(width, height),
            frame_size=(width, height),
            score_threshold=self.score_threshold,
            nms_iou=self.nms_iou,
        )

    def _run(self, tensor: _native.DeviceTensor, width: int, height: int) -> list[RawDetection]:
        t0 = time.perf_counter()
        outs = self._infer(tensor)
        boxes = self._decode(outs, width, height)  # copies the detections: waits for the GPU
        tensor.release_frame()
        self.timings = {"total_us": (time.perf_counter() - t0) * 1e6}
        return boxes

    def detect_cuda(self, frame: _native.CudaFrame) -> ObjectsMetadata:
        """Detects objects in a CUDA frame (from a ``memory="cuda"`` branch); no frame byte
        leaves the device. Boxes are in the frame's pixels."""
        tensor = self.pre.run(frame, self._stream())
        boxes = self._run(tensor, frame.width, frame.height)
        return metadata_from_boxes(
            boxes,
            self.labels,
            stamp_ns=frame.capture_ns,
            sensor_id=frame.sensor_id,
            model_id=self.model_id,
        )

    def _detect(
        self,
        pixels: np.ndarray[Any, Any],
        *,
        sensor_id: str,
        stamp_ns: int,
        source_size: tuple[int, int] | None,
    ) -> ObjectsMetadata:
        """Detects objects in a host HxWx3 uint8 RGB frame (uploaded once; for checks — the
        bus path is :meth:`detect_cuda`)."""
        if pixels.dtype != np.uint8 or pixels.ndim != 3 or pixels.shape[2] != 3:
            raise DetectorError(
                f"expected an HxWx3 uint8 RGB frame, got {pixels.dtype} {pixels.shape}",
                code="bad_argument",
            )
        h, w = pixels.shape[:2]
        tensor = self.pre.run_host(np.ascontiguousarray(pixels), "RGB", self._stream())
        boxes = self._run(tensor, w, h)
        return metadata_from_boxes(
            boxes, self.labels, stamp_ns=stamp_ns, sensor_id=sensor_id, model_id=self.model_id
        )

    def __repr__(self) -> str:
        return f"GpuZeroCopyDetector({self.model_id}, {self.engine_name}, {self.pre.build})"
