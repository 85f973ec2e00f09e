"""The ZEROSHOT_HF tier: OmDet-Turbo run in process over a fixed vocabulary (the ``hf`` extra).

torch and transformers are imported when a detector is built, never by ``import
openral.detectors``: the base install has neither. The vocabulary is the manifest's labels,
fixed for the life of the detector (``SetDetectorQuery`` retargets the VLM sidecar, not this).

The text side is done once, when the detector is built: the labels and the "Detect a, b, ..."
task prompt are tokenized and embedded once, and every frame reuses those embeddings. They also
fill the model's LRU caches, sized for the vocabulary (``config.cache_size`` defaults to 100; a
266-class vocabulary would evict every entry before it is reused and re-encode all 266 labels
on every frame). Each frame then costs the image processor and the vision side only.

Weights come from a local folder (``weights=`` or a path ``weights_uri``) or from the Hugging
Face cache for ``hf://org/repo`` (looked up without network; nothing is downloaded here).
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from openral._native import CudaFrame, Frame
from openral.detectors.base import Box, Detector, DetectorTier, metadata_from_boxes
from openral.errors import DetectorError
from openral.schemas import DetectorManifest, HfRef, ObjectsMetadata

__all__ = [
    "HF_EXTRA_MODULES",
    "OMDET_MIN_BOX_PX",
    "OmDetTurboDetector",
    "boxes_from_results",
    "find_omdet_weights",
    "metadata_from_results",
    "omdet_available",
]

log = logging.getLogger("openral.detectors")

#: What the ``openral[hf]`` extra must make importable (timm too when the checkpoint's backbone
#: is a timm model, as the Hub's OmDet-Turbo Swin-T is).
HF_EXTRA_MODULES: tuple[str, ...] = ("torch", "transformers", "torchvision", "huggingface_hub")

#: Boxes narrower or lower than this (pixels, after clipping to the frame) are dropped.
OMDET_MIN_BOX_PX = 1.0

# Room in the embedding caches beyond the vocabulary (the task prompt shares the sizing).
_CACHE_HEADROOM = 8


def _as_list(values: Any) -> list[Any]:
    """A tensor, array or sequence as a plain list (``tolist`` when the object has one)."""
    tolist = getattr(values, "tolist", None)
    if callable(tolist):
        out = tolist()
        return out if isinstance(out, list) else [out]
    return list(values)


def boxes_from_results(results: Mapping[str, Any]) -> list[Box]:
    """One image's post-processed detections as :data:`~openral.detectors.base.Box` rows.

    ``results`` has the shape of one entry of transformers'
    ``post_process_grounded_object_detection``: ``scores`` (N), ``labels`` (N class ids into the
    vocabulary) and ``boxes`` (N x 4, ``x1, y1, x2, y2`` in frame pixels), as tensors, arrays or
    plain lists. :func:`~openral.detectors.base.metadata_from_boxes` turns the rows into
    :class:`ObjectsMetadata` (thresholding, clipping to the frame, best first).

    Raises:
        DetectorError: Code ``bad_output`` when the three lengths disagree.

    Example:
        >>> boxes_from_results({"scores": [0.9], "labels": [1], "boxes": [[-5, 10, 50, 40]]})
        [(1, 0.9, -5.0, 10.0, 50.0, 40.0)]
    """
    scores = _as_list(results.get("scores", []))
    class_ids = _as_list(results.get("labels", []))
    boxes = _as_list(results.get("boxes", []))
    if not (len(scores) == len(class_ids) == len(boxes)):
        raise DetectorError(
            f"results hold {len(scores)} scores, {len(class_ids)} labels and {len(boxes)} boxes",
            code="bad_output",
        )
    rows: list[Box] = []
    for score, cid, box in zip(scores, class_ids, boxes, strict=True):
        coords = [float(v) for v in box]
        if len(coords) != 4:
            continue
        rows.append((int(cid), float(score), *coords))  # type: ignore[arg-type]
    return rows


def _is_checkpoint(folder: Path) -> bool:
    if not (folder / "config.json").is_file():
        return False
    return any((folder / f).is_file() for f in ("model.safetensors", "pytorch_model.bin")) or any(
        folder.glob("model-*.safetensors")
    )


def _how_to_provide(repo_id: str) -> str:
    return (
        f"Provide them with `huggingface-cli download {repo_id}` on a machine that reaches the "
        "Hub (then copy its HF cache, or point $HF_HOME / $HF_HUB_CACHE at it), or save the model "
        "and processor to a local folder and set weights_uri to it (or pass weights=)."
    )


def find_omdet_weights(manifest: DetectorManifest, weights: Path | str | None = None) -> Path:
    """The local folder holding the model and processor files, found without network.

    ``weights`` (a folder) wins; else the manifest's ``weights_uri``: a local folder, or
    ``hf://org/repo[@revision][/subfolder]`` looked up in the Hugging Face cache
    (``$HF_HUB_CACHE``, ``$HF_HOME/hub`` or ``~/.cache/huggingface/hub``).

    Raises:
        DetectorError: Code ``weights_missing``, saying where it looked and how to provide them.
    """
    if weights is not None:
        folder = Path(weights)
        if _is_checkpoint(folder):
            return folder
        raise DetectorError(
            f"{manifest.name}: no OmDet-Turbo checkpoint (config.json + model weights) in the "
            f"local folder {folder}",
            code="weights_missing",
        )
    ref = manifest.resolve_weights()
    if isinstance(ref, Path):
        if _is_checkpoint(ref):
            return ref
        raise DetectorError(
            f"{manifest.name}: no OmDet-Turbo checkpoint (config.json + model weights) in the "
            f"local folder {ref} (weights_uri '{manifest.weights_uri}' in "
            f"{manifest.skill_dir / 'rskill.yaml'}). Save the model and processor there "
            "(save_pretrained) or point weights_uri at such a folder.",
            code="weights_missing",
        )
    return _find_in_hf_cache(manifest, ref)


def _find_in_hf_cache(manifest: DetectorManifest, ref: HfRef) -> Path:
    if importlib.util.find_spec("huggingface_hub") is None:
        raise DetectorError(
            f"{manifest.name}: looking up {ref} needs huggingface_hub (pip install 'openral[hf]')",
            code="extra_missing",
        )
    # Imported by name so the module stays typed as Any: huggingface_hub is an optional extra.
    hub: Any = importlib.import_module("huggingface_hub")
    constants: Any = importlib.import_module("huggingface_hub.constants")
    cache_dir = Path(constants.HF_HUB_CACHE)
    where = f"repo {ref.repo_id}" + (f" @ {ref.revision}" if ref.revision else "")
    try:
        snapshot = Path(
            hub.snapshot_download(ref.repo_id, revision=ref.revision, local_files_only=True)
        )
    except Exception as e:  # LocalEntryNotFoundError and kin: not in the cache
        raise DetectorError(
            f"{manifest.name}: weights {ref} are not in the Hugging Face cache ({where} in "
            f"{cache_dir}; nothing is downloaded at run time: {type(e).__name__}). "
            + _how_to_provide(ref.repo_id),
            code="weights_missing",
        ) from None
    folder = snapshot / ref.filename if ref.filename else snapshot
    if not _is_checkpoint(folder):
        raise DetectorError(
            f"{manifest.name}: the cached snapshot {folder} of {ref} lacks config.json or the "
            f"model weights (incomplete download?). " + _how_to_provide(ref.repo_id),
            code="weights_missing",
        )
    return folder


def _needs_timm(folder: Path) -> bool:
    try:
        cfg = json.loads((folder / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    backbone = cfg.get("backbone_config") or {}
    return bool(cfg.get("use_timm_backbone") or (backbone.get("model_type") == "timm_backbone"))


def _missing_modules(folder: Path | None) -> list[str]:
    wanted = list(HF_EXTRA_MODULES)
    if folder is not None and _needs_timm(folder):
        wanted.append("timm")
    return [m for m in wanted if importlib.util.find_spec(m) is None]


def omdet_available(
    manifest: DetectorManifest, weights: Path | str | None = None
) -> tuple[bool, str]:
    """Whether an :class:`OmDetTurboDetector` can be built here, and why (not).

    True when the ``hf`` extra is importable and the weights are present (local folder or HF
    cache); nothing is imported from torch and nothing is downloaded.

    Example:
        >>> from openral.skills import SkillRegistry
        >>> ok, why = omdet_available(SkillRegistry.default().get("omdet-turbo-indoor"))
        >>> isinstance(ok, bool) and bool(why)
        True
    """
    base = [m for m in HF_EXTRA_MODULES if importlib.util.find_spec(m) is None]
    if base:
        return False, (
            f"the hf extra is not installed (missing {', '.join(base)}; pip install 'openral[hf]')"
        )
    try:
        folder = find_omdet_weights(manifest, weights)
    except DetectorError as e:
        return False, str(e)
    missing = _missing_modules(folder)
    if missing:
        return False, f"the checkpoint in {folder} needs {', '.join(missing)} (openral[hf])"
    return True, f"OmDet-Turbo weights found in {folder}"


#: How OmDet-Turbo's post-processed boxes become detections (beyond the frame's identity):
#: tiny boxes dropped, and an index beyond the queries names nothing.
_CONVERSION: dict[str, Any] = {"min_size": OMDET_MIN_BOX_PX, "drop_unknown": True}


def metadata_from_results(
    results: Mapping[str, Any],
    labels: Sequence[str],
    frame_size: tuple[int, int],
    *,
    stamp_ns: int,
    sensor_id: str,
    model_id: str,
) -> ObjectsMetadata:
    """One image's post-processed transformers results as :class:`ObjectsMetadata`: what
    :meth:`OmDetTurboDetector.detect` returns (clipped to ``frame_size`` ``(width, height)``,
    boxes under :data:`OMDET_MIN_BOX_PX` and indices beyond the queries dropped). The score
    threshold is not applied again: the post-processing applied it where the scores were made
    (its ``threshold=``)."""
    return metadata_from_boxes(
        boxes_from_results(results),
        labels,
        stamp_ns=stamp_ns,
        sensor_id=sensor_id,
        model_id=model_id,
        frame_size=frame_size,
        **_CONVERSION,
    )


class OmDetTurboDetector(Detector):
    """OmDet-Turbo over the manifest's fixed vocabulary, in process with transformers.

    Args:
        manifest: An ``engine: zeroshot_hf`` detector manifest.
        weights: A local checkpoint folder; default: the manifest's ``weights_uri``.
        device: A torch device (``"cuda"``, ``"cpu"``); default CUDA when available.

    Raises:
        DetectorError: ``extra_missing`` without the ``hf`` extra, ``weights_missing`` without
            weights (the message says where it looked), ``model_load`` if loading fails.
    """

    tier = DetectorTier.ZEROSHOT_HF

    def __init__(
        self,
        manifest: DetectorManifest,
        weights: Path | str | None = None,
        device: str | None = None,
    ):
        super().__init__(manifest)
        missing = _missing_modules(None)
        if not missing:
            self.weights = find_omdet_weights(manifest, weights)
            missing = _missing_modules(self.weights)
        if missing:
            raise DetectorError(
                f"{manifest.name}: OmDet-Turbo needs {', '.join(missing)}: "
                "pip install 'openral[hf]'",
                code="extra_missing",
            )
        import torch
        from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

        self._torch = torch
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        c = manifest.detector
        self.nms_iou = float(c.nms_iou) if c.nms_iou is not None else 1.0
        vocab = self.labels
        cache_size = len(vocab) + _CACHE_HEADROOM
        try:
            self.processor = AutoProcessor.from_pretrained(self.weights, local_files_only=True)
            model = AutoModelForZeroShotObjectDetection.from_pretrained(
                self.weights,
                local_files_only=True,
                cache_size=cache_size,
            )
        except Exception as e:
            raise DetectorError(
                f"{manifest.name}: cannot load OmDet-Turbo from {self.weights}: {e}",
                code="model_load",
            ) from e
        self.model = model.to(self.device).eval()
        for name in ("language_cache_class", "language_cache_prompt"):
            # from_pretrained's cache_size sizes them; make sure of it (the attribute is theirs).
            cache = getattr(self.model, name, None)
            if cache is not None and getattr(cache, "capacity", cache_size) < cache_size:
                cache.capacity = cache_size
        self.task = f"Detect {', '.join(vocab)}."
        self._text_inputs = self._encode_text(vocab)

    def _encode_text(self, vocab: list[str]) -> dict[str, Any]:
        """Tokenizes and embeds the vocabulary and task once; every frame reuses the result.

        The embeddings fill the model's (resized) LRU caches, and the model's
        ``get_language_embedding`` is answered from them directly for these very inputs: the
        cache lookup alone would hash 266 token tuples per frame (and, on CUDA, copy each back
        to the host). Should a transformers version stop calling that method, the sized caches
        still keep the text encoder idle.
        """
        torch = self._torch
        dummy = np.zeros((32, 32, 3), np.uint8)
        enc = self.processor(images=dummy, text=vocab, task=self.task, return_tensors="pt")
        text = {
            k: v.to(self.device)
            for k, v in enc.items()
            if k.startswith(("classes_", "tasks_")) and hasattr(v, "to")
        }
        model = self.model
        compute = model.get_language_embedding
        with torch.inference_mode():
            embedded = compute(
                text["classes_input_ids"],
                text["classes_attention_mask"],
                text["tasks_input_ids"],
                text["tasks_attention_mask"],
                text["classes_structure"],
            )
        ids = text["classes_input_ids"]

        def language_embedding(classes_input_ids: Any, *args: Any, **kwargs: Any) -> Any:
            if classes_input_ids is ids:
                return embedded
            return compute(classes_input_ids, *args, **kwargs)

        model.get_language_embedding = language_embedding
        return text

    def detect(self, frame: Frame | CudaFrame) -> ObjectsMetadata:
        """Runs the model on an RGB host frame; boxes in that frame's pixels."""
        pixels = self.pixels(frame)
        self.source_size(frame)  # refuses a scaled frame: boxes are in the frame's pixels
        h, w = int(pixels.shape[0]), int(pixels.shape[1])
        if not pixels.flags.writeable:
            # Bus frames are read-only views; torch.from_numpy wants memory it may write.
            pixels = pixels.copy()
        with self._torch.inference_mode():
            inputs = self.processor.image_processor(images=pixels, return_tensors="pt")
            outputs = self.model(
                pixel_values=inputs["pixel_values"].to(self.device), **self._text_inputs
            )
            results = self.processor.post_process_grounded_object_detection(
                outputs,
                threshold=self.score_threshold,
                nms_threshold=self.nms_iou,
                target_sizes=[(h, w)],
            )
        # Thresholded once, by the post-processing above.
        return self.metadata(
            boxes_from_results(results[0]), frame, frame_size=(w, h), **_CONVERSION
        )

    def close(self) -> None:
        """Drops the model (and frees the GPU memory it held)."""
        model = self.__dict__.pop("model", None)
        self._text_inputs = {}
        if model is not None and self.device.startswith("cuda"):
            del model
            self._torch.cuda.empty_cache()
