"""OmDet-Turbo in process (ZEROSHOT_HF): tier selection, result conversion, and its real loading
and inference code on a tiny checkpoint the project builds from a config
(``tests/fixtures/make_omdet_fixture.py``); those need the ``hf`` extra (torch, transformers,
torchvision) and skip without it.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from helpers import wait_for
from open_vocab_helpers import (
    FIXTURES,
    HAS_HF,
    RECORDED,
    manifest_of,
    needs_hf,
    skill_copy,
)
from openral.bus import Frame
from openral.detectors import (
    CallbackSink,
    DetectorRunner,
    DetectorTier,
    build_manifest_detector,
    omdet_available,
    select_tier,
)
from openral.errors import DetectorError
from openral.schemas import DetectorManifest, ObjectsMetadata
from openral.skills import SkillRegistry
from photos import photo

# ----------------------------------------------------------------------------------------------
# Import hygiene and tier selection (base install)
# ----------------------------------------------------------------------------------------------


def test_importing_detectors_imports_no_heavy_extra():
    code = (
        "import sys, openral.detectors, openral.sidecar, openral.sidecar.grounding, "
        "openral.detectors.omdet, openral.detectors.locateanything\n"
        "heavy = ('torch', 'transformers', 'torchvision', 'timm', 'huggingface_hub', 'zmq', "
        "'msgpack')\n"
        "print(sorted(m for m in heavy if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def test_open_vocab_engines_get_their_tiers(registry: SkillRegistry):
    assert select_tier(manifest_of(registry, "omdet-turbo-indoor"))[0] is DetectorTier.ZEROSHOT_HF
    tier = select_tier(manifest_of(registry, "locateanything-3b-nf4"))[0]
    assert tier is DetectorTier.VLM_SIDECAR


def test_omdet_availability_says_why(registry: SkillRegistry, tmp_path: Path):
    ok, why = omdet_available(manifest_of(registry, "omdet-turbo-indoor"), tmp_path)
    assert not ok
    assert ("hf extra" in why) if not HAS_HF else (str(tmp_path) in why)


@pytest.mark.skipif(HAS_HF, reason="checks the message given without the hf extra")
def test_omdet_without_the_extra_is_a_typed_error(registry: SkillRegistry):
    with pytest.raises(DetectorError, match="openral\\[hf\\]") as e:
        build_manifest_detector(manifest_of(registry, "omdet-turbo-indoor"))
    assert e.value.code == "extra_missing"


# ----------------------------------------------------------------------------------------------
# OmDet-Turbo: result conversion (pure, no torch)
# ----------------------------------------------------------------------------------------------


def _convert(results: dict[str, Any], labels: list[str], w: int, h: int, thr: float) -> Any:
    """OmDetTurboDetector's own conversion of transformers' post-processed results, after the
    one score filter the post-processing applies (its ``threshold=``: scores above it)."""
    from openral.detectors.omdet import metadata_from_results

    keep = np.asarray(results["scores"], np.float64) > thr
    kept = {k: np.asarray(v)[keep] for k, v in results.items()}
    return metadata_from_results(
        kept, labels, (w, h), stamp_ns=5, sensor_id="cam0", model_id="omdet@1"
    )


def test_conversion_of_recorded_outputs(registry: SkillRegistry):
    rec = json.loads(RECORDED.read_text())
    labels = manifest_of(registry, "omdet-turbo-indoor").detector.resolved_labels
    assert rec["num_labels"] == len(labels) == 266
    res, w, h = rec["results"], rec["frame_w"], rec["frame_h"]
    thr = 0.95
    meta = _convert(res, labels, w, h, thr)
    want = sorted((s for s in res["scores"] if s > thr), reverse=True)
    assert [d.confidence for d in meta.detections] == pytest.approx(want)
    assert meta.model_id == "omdet@1" and meta.stamp_ns == 5 and meta.frame_id == "cam0"
    by_score = {round(s, 6): (c, b) for s, c, b in zip(*res.values(), strict=True)}
    for d in meta.detections:
        cid, box = by_score[round(d.confidence, 6)]
        assert d.class_id == cid and d.label == labels[cid]
        assert d.bbox.xyxy == pytest.approx(tuple(box), abs=1e-3)
    assert len(_convert(res, labels, w, h, 0.0).detections) == len(res["scores"])
    assert _convert(res, labels, w, h, 1.0).detections == []


def test_conversion_clips_reorders_and_drops():
    labels = ["cup", "jar", "pan"]
    res = {
        "scores": [0.9, 0.8, 0.7, 0.6, 0.95, float("nan"), 0.5, 0.99],
        "labels": [0, 1, 2, 0, 7, 1, 1, -1],
        "boxes": [
            [-10.0, -5.0, 50.0, 40.0],  # clipped to the frame
            [90.0, 70.0, 30.0, 20.0],  # inverted: reordered
            [99.5, 10.0, 130.0, 20.0],  # clipped to 0.5 px wide: degenerate
            [10.0, 10.0, 10.0, 30.0],  # zero width
            [0.0, 0.0, 10.0, 10.0],  # unknown class id
            [0.0, 0.0, 10.0, 10.0],  # NaN score
            [0.0, 0.0, float("inf"), 10.0],  # non-finite box
            [0.0, 0.0, 10.0, 10.0],  # negative class id
        ],
    }
    meta = _convert(res, labels, 100, 80, 0.3)
    got = [(d.label, d.class_id, d.confidence, d.bbox.xyxy) for d in meta.detections]
    assert got == [
        ("cup", 0, 0.9, (0.0, 0.0, 50.0, 40.0)),
        ("jar", 1, 0.8, (30.0, 20.0, 90.0, 70.0)),
    ]
    np_res = {k: np.asarray(v) for k, v in res.items()}
    assert _convert(np_res, labels, 100, 80, 0.3) == meta
    from openral.detectors.omdet import metadata_from_results

    with pytest.raises(DetectorError) as e:
        metadata_from_results(
            {"scores": [0.5], "labels": [], "boxes": []},
            labels,
            (10, 10),
            stamp_ns=5,
            sensor_id="cam0",
            model_id="omdet@1",
        )
    assert e.value.code == "bad_output"


# ----------------------------------------------------------------------------------------------
# OmDet-Turbo: the real model code on a tiny checkpoint (hf extra)
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def omdet_tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny OmDet-Turbo checkpoint, saved locally with save_pretrained."""
    sys.path.insert(0, str(FIXTURES))
    try:
        from make_omdet_fixture import build_tiny_omdet
    finally:
        sys.path.remove(str(FIXTURES))
    return build_tiny_omdet(tmp_path_factory.mktemp("omdet") / "omdet-tiny")


@pytest.fixture(scope="module")
def omdet_manifest(tmp_path_factory: pytest.TempPathFactory, omdet_tiny: Path) -> DetectorManifest:
    """omdet-turbo-indoor with weights_uri pointing at the tiny checkpoint's folder."""
    return skill_copy(
        tmp_path_factory.mktemp("skills"),
        "omdet-turbo-indoor",
        **{"hf://omlab/omdet-turbo-swin-tiny-hf": str(omdet_tiny)},
    )


class _TextEncoderCalls:
    """Counts forward calls of OmDet-Turbo's language backbone, in every model instance."""

    def __init__(self) -> None:
        import torch
        from transformers.models.omdet_turbo import modeling_omdet_turbo as m

        self.n = 0
        self._cls = m.OmDetTurboLanguageBackbone
        self._handle = torch.nn.modules.module.register_module_forward_hook(self._hook)

    def _hook(self, module: Any, args: Any, out: Any) -> None:
        if isinstance(module, self._cls):
            self.n += 1

    def close(self) -> None:
        self._handle.remove()


@pytest.fixture
def text_calls() -> Iterator[_TextEncoderCalls]:
    calls = _TextEncoderCalls()
    yield calls
    calls.close()


@needs_hf
def test_omdet_loads_from_a_local_folder_and_detects_on_a_photo(omdet_manifest: DetectorManifest):
    ok, why = omdet_available(omdet_manifest)
    assert ok, why
    det = build_manifest_detector(omdet_manifest)
    try:
        assert det.tier is DetectorTier.ZEROSHOT_HF
        assert det.device == "cpu" or det.device.startswith("cuda")
        frame = photo("coffee")
        h, w = frame.shape[:2]
        meta = det.detect(Frame(frame, sensor_id="kitchen"))
        assert isinstance(meta, ObjectsMetadata)
        assert meta.sensor_id == "kitchen" and meta.model_id == "omdet-turbo-indoor@1.0.0"
        assert ObjectsMetadata.from_json_line(meta.to_json_line()) == meta
        assert meta.detections, "the perturbed tiny model scores above 0.3 somewhere"
        labels = omdet_manifest.detector.resolved_labels
        thr = omdet_manifest.detector.score_threshold
        assert thr is not None
        confidences = [d.confidence for d in meta.detections]
        assert confidences == sorted(confidences, reverse=True)
        for d in meta.detections:
            assert d.label == labels[d.class_id]
            assert thr <= d.confidence <= 1.0
            x1, y1, x2, y2 = d.bbox.xyxy
            assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h
        assert not hasattr(det, "set_query"), "the vocabulary is fixed"
        # The recorded outputs were made by the same checkpoint through the plain transformers
        # recipe (text encoded with the frame): converted, they are what the detector returns.
        rec = json.loads(RECORDED.read_text())
        want = _convert(rec["results"], labels, rec["frame_w"], rec["frame_h"], thr).detections
        assert [d.class_id for d in meta.detections] == [d.class_id for d in want]
        for got, exp in zip(meta.detections, want, strict=True):
            assert got.confidence == pytest.approx(exp.confidence, abs=1e-4)
            assert got.bbox.xyxy == pytest.approx(exp.bbox.xyxy, abs=0.05)
        # Same frame, same answer.
        assert det.detect(Frame(frame, sensor_id="kitchen")).detections == meta.detections
    finally:
        det.close()


@needs_hf
def test_omdet_encodes_the_vocabulary_once(
    omdet_manifest: DetectorManifest, omdet_tiny: Path, text_calls: _TextEncoderCalls
):
    from openral.detectors import OmDetTurboDetector

    det = OmDetTurboDetector(omdet_manifest, weights=omdet_tiny)
    try:
        built = text_calls.n
        assert built == 2, "one batch for the 266 class names, one for the task prompt"
        assert det.model.language_cache_class.capacity >= 266
        frames = [photo("coffee"), photo("astronaut"), photo("coffee")]
        for f in frames * 2:
            det.detect(Frame(f))
        assert text_calls.n == built, "no text encoding per frame"
    finally:
        det.close()


@needs_hf
def test_the_models_default_cache_would_re_encode_every_frame(
    omdet_tiny: Path, registry: SkillRegistry, text_calls: _TextEncoderCalls
):
    """Why the detector sizes the caches: 266 labels through a 100-entry LRU all miss."""
    import torch
    from transformers import AutoModelForZeroShotObjectDetection, AutoProcessor

    labels = manifest_of(registry, "omdet-turbo-indoor").detector.resolved_labels
    processor = AutoProcessor.from_pretrained(omdet_tiny)
    model = AutoModelForZeroShotObjectDetection.from_pretrained(omdet_tiny).eval()
    assert model.config.cache_size == 100
    inputs = processor(images=photo("coffee").copy(), text=labels, return_tensors="pt")
    per_frame = []
    with torch.inference_mode():
        for _ in range(3):
            before = text_calls.n
            model(**inputs)
            per_frame.append(text_calls.n - before)
    # Class names and task prompt on the first frame; all 266 class names again every frame.
    assert per_frame == [2, 1, 1]


@needs_hf
def test_omdet_missing_weights_say_where_and_how(
    registry: SkillRegistry, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    m = manifest_of(registry, "omdet-turbo-indoor")
    with pytest.raises(DetectorError) as e:
        build_manifest_detector(m)
    msg = str(e.value)
    assert e.value.code == "weights_missing"
    assert "omlab/omdet-turbo-swin-tiny-hf" in msg and str(tmp_path / "hub") in msg
    assert "huggingface-cli download omlab/omdet-turbo-swin-tiny-hf" in msg
    assert not omdet_available(m)[0]
    with pytest.raises(DetectorError) as e:
        build_manifest_detector(m, weights=tmp_path / "nowhere")
    assert e.value.code == "weights_missing" and str(tmp_path / "nowhere") in str(e.value)


@needs_hf
def test_omdet_finds_weights_in_the_hf_cache_offline(
    registry: SkillRegistry, omdet_tiny: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """A Hub snapshot laid out as huggingface_hub caches it is found without network."""
    from huggingface_hub import constants

    from openral.detectors.omdet import find_omdet_weights

    repo = tmp_path / "hub" / "models--omlab--omdet-turbo-swin-tiny-hf"
    commit = "0123456789abcdef0123456789abcdef01234567"
    shutil.copytree(omdet_tiny, repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    m = manifest_of(registry, "omdet-turbo-indoor")
    assert find_omdet_weights(m) == repo / "snapshots" / commit
    assert omdet_available(m)[0]


@needs_hf
def test_omdet_runs_as_a_branch_on_the_bus(omdet_manifest: DetectorManifest):
    from openral.bus import CameraBus, Source, default_photos_dir

    det = build_manifest_detector(omdet_manifest)
    got: list[ObjectsMetadata] = []
    with CameraBus(Source.images(default_photos_dir(), fps=10), sensor_id="cam0") as bus:
        runner = DetectorRunner(bus, det, [CallbackSink(got.append)], max_fps=5)
        with runner:
            wait_for(lambda: len(got) >= 3, timeout=60, what="three OmDet results")
        st = runner.stats()
    det.close()
    assert st.last_error is None and st.frames_processed >= 3
    assert all(m.model_id == "omdet-turbo-indoor@1.0.0" for m in got)
