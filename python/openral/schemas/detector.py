"""The detector manifest (``kind: detector``): an object detector that publishes
``ObjectsMetadata`` and returns no action.

What each engine allows is read from the engine table (:mod:`openral.engines`): the runtimes it
runs on, the output format it decodes, whether it takes a ``preprocessing`` block, labels or a
``default_query``, ``sidecar`` settings, ``scores: none``. :meth:`DetectorManifest._cross_check`
applies those rules once every field is valid on its own, each reported with the path of the
field to fix.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Self

from pydantic import (
    Field,
    PositiveFloat,
    PositiveInt,
    PrivateAttr,
    StringConstraints,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import InitErrorDetails

from openral.engines import (
    DETECTOR_RUNTIMES,
    ENGINE_NAMES,
    ENGINES,
    OUTPUT_FORMATS,
    DetectorRuntime,
    EngineSpec,
    engine_spec,
    implied_engines,
    names_where,
)
from openral.schemas.fields import (
    HfRef,
    NonEmptyStr,
    StrictModel,
    context_dir,
    custom_error,
    error_detail,
    parse_weights_uri,
)
from openral.schemas.files import (
    MAX_LABELS_FILE_BYTES,
    FileProblem,
    read_regular_file,
    resolve_inside,
)
from openral.schemas.skill import WeightsManifest

if TYPE_CHECKING:
    from openral import _native

    # The engine table's names, as strings to the type checker.
    DetectorEngine = str
    OutputFormat = str
else:
    # Literals built from the engine table, so pydantic's errors and the JSON schema list them.
    DetectorEngine = Literal[ENGINE_NAMES]
    OutputFormat = Literal[OUTPUT_FORMATS]

__all__ = [
    "DETECTOR_ENGINES",
    "DETECTOR_RUNTIMES",
    "OUTPUT_FORMATS",
    "ColorOrder",
    "DetectorContract",
    "DetectorEngine",
    "DetectorManifest",
    "DetectorRuntime",
    "OutputFormat",
    "Preprocessing",
    "ResizeMode",
    "SidecarConfig",
    "resolve_engine",
]

ColorOrder = Literal["RGB", "BGR"]
ResizeMode = Literal["stretch", "letterbox"]

DETECTOR_ENGINES: tuple[DetectorEngine, ...] = ENGINE_NAMES


def _read_labels_file(path: Path, skill_dir: Path | None) -> list[str]:
    """One label per line; blank lines and lines starting with ``#`` are skipped.

    The file must be a regular file inside the skill folder (symlinks resolved) of at most
    :data:`~.files.MAX_LABELS_FILE_BYTES`.
    """
    what = "labels file"
    try:
        resolve_inside(path, skill_dir if skill_dir is not None else Path.cwd(), what)
        raw = read_regular_file(path, MAX_LABELS_FILE_BYTES, what)
    except FileProblem as e:
        code = "labels_file_missing" if e.code in {"missing", "unreadable"} else e.code
        raise custom_error(code, str(e)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise custom_error(
            "labels_file_missing", f"labels file {str(path)!r} is unreadable: {exc}"
        ) from None
    labels = [
        line.strip() for line in text.splitlines() if line.strip() and not line.startswith("#")
    ]
    if not labels:
        raise custom_error("labels_empty", f"labels file {str(path)!r} holds no labels")
    seen: dict[str, int] = {}
    for number, label in enumerate(labels):
        if label in seen:
            raise custom_error(
                "duplicate_label",
                f"labels file {str(path)!r}: label {label!r} appears twice "
                f"(entries {seen[label]} and {number})",
            )
        seen[label] = number
    return labels


def _labels_path(name: str, skill_dir: Path | None) -> Path:
    rel = PurePosixPath(name)
    if rel.is_absolute() or ".." in rel.parts or not name.strip():
        raise custom_error(
            "bad_value",
            f"labels file {name!r} must be a relative path inside the skill folder",
        )
    return (skill_dir if skill_dir is not None else Path.cwd()) / rel


class DetectorContract(StrictModel):
    """What the model takes and emits.

    Attributes:
        labels: The class names, inline (a list, class id = index) or the name of a labels file in
            the skill folder (one label per line; blank lines and ``#`` comments skipped). Required
            except for ``vlm_sidecar``, whose labels are the query.
        input_size: The model input ``[width, height]`` in pixels.
        output_format: What the model outputs, i.e. which decoder applies.
        score_threshold: Detections below this confidence are dropped. Required when the model
            emits scores; not allowed when it does not (``scores: none``).
        nms_iou: IoU for per-class non-maximum suppression; ``null`` disables NMS (RT-DETR needs
            none). Ignored when the model emits no scores.
        engine: Which engine runs the model; when absent it is derived from ``runtime`` and
            ``output_format`` (see :func:`resolve_engine`).
        scores: ``model`` when the model emits confidences; ``none`` when it does not (a grounding
            VLM): detections then carry confidence 1.0 and no threshold applies.
        default_query: For the retargetable ``vlm_sidecar`` engine only: what to look for until
            a ``SetDetectorQuery`` arrives (short noun phrases).
    """

    labels: list[str] | str | None = None
    input_size: Annotated[list[PositiveInt], Field(min_length=2, max_length=2)]
    output_format: OutputFormat
    score_threshold: Annotated[float, Field(ge=0.0, le=1.0)] | None = None
    nms_iou: Annotated[float, Field(gt=0.0, le=1.0)] | None = 0.5
    engine: DetectorEngine | None = None
    scores: Literal["model", "none"] = "model"
    default_query: Annotated[list[NonEmptyStr], Field(min_length=1)] | None = None

    _resolved_labels: list[str] = PrivateAttr(default_factory=list)
    _labels_file: Path | None = PrivateAttr(default=None)

    @field_validator("labels", mode="before")
    @classmethod
    def _check_labels_shape(cls, value: Any) -> Any:
        # One clear error instead of one per member of ``list[str] | str``.
        if value is None or isinstance(value, str):
            return value
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            if not value or not all(v.strip() for v in value):
                raise custom_error(
                    "bad_value", "labels must be a non-empty list of non-blank names"
                )
            return value
        raise custom_error(
            "wrong_type", "labels must be a list of strings or the name of a labels file"
        )

    @field_validator("labels")
    @classmethod
    def _check_labels(cls, value: list[str] | str | None, info: ValidationInfo) -> Any:
        if isinstance(value, str):
            _read_labels_file(_labels_path(value, context_dir(info)), context_dir(info))
        elif value is not None:
            _check_unique(value, "labels")
        return value

    @field_validator("default_query")
    @classmethod
    def _check_query(cls, value: list[str] | None) -> list[str] | None:
        if value is not None:
            _check_unique(value, "default_query")
        return value

    @model_validator(mode="after")
    def _load_labels(self, info: ValidationInfo) -> Self:
        if isinstance(self.labels, str):
            path = _labels_path(self.labels, context_dir(info))
            self._labels_file = path
            self._resolved_labels = _read_labels_file(path, context_dir(info))
        elif self.labels is not None:
            self._resolved_labels = list(self.labels)
        elif self.default_query is not None:
            self._resolved_labels = list(self.default_query)
        return self

    @property
    def resolved_labels(self) -> list[str]:
        """The class names (class id = index), read from the labels file if one is named.

        For a ``vlm_sidecar`` model without labels this is the default query.
        """
        return list(self._resolved_labels)

    @property
    def labels_file(self) -> Path | None:
        """The labels file's path, or ``None`` when labels are inline."""
        return self._labels_file


def _check_unique(values: list[str], what: str) -> None:
    seen: set[str] = set()
    for value in values:
        if value in seen:
            raise custom_error("duplicate_label", f"{what}: {value!r} appears more than once")
        seen.add(value)


class Preprocessing(StrictModel):
    """How a frame becomes the model's input tensor (ONNX engines).

    Per channel, in ``color_order``: ``x = (pixel * scale - mean) / std``, laid out NCHW.

    Attributes:
        color_order: Channel order the model expects.
        scale: Applied to 0..255 pixel values first (``1.0``, or ``1/255``; the string form
            ``"1/255"`` is accepted and read as a fraction).
        mean: Three values subtracted after scaling, in ``color_order``.
        std: Three positive divisors, in ``color_order``.
        resize: ``stretch`` to ``input_size``, or ``letterbox`` (keep aspect, pad).
        pad_value: Pixel value (0..255, before scaling) of letterbox padding.
    """

    color_order: ColorOrder
    scale: PositiveFloat
    mean: Annotated[list[float], Field(min_length=3, max_length=3)]
    std: Annotated[list[PositiveFloat], Field(min_length=3, max_length=3)]
    resize: ResizeMode
    pad_value: Annotated[int, Field(ge=0, le=255)] = 114

    @field_validator("scale", mode="before")
    @classmethod
    def _parse_fraction(cls, value: Any) -> Any:
        if isinstance(value, str):
            try:
                return float(Fraction(value.strip()))
            except (ValueError, ZeroDivisionError):
                raise custom_error(
                    "bad_value", f"scale {value!r} is not a number or a fraction like 1/255"
                ) from None
        return value

    def native(self, input_size: Sequence[int]) -> _native.Preprocess:
        """The block for a model input of ``input_size`` ``(width, height)``, as every native
        preprocessor takes it (``OnnxDetector``, ``GpuPreprocessor``, ``preprocess``): a
        :class:`openral._native.Preprocess`, checked by the Rust core (``DetectorError``
        naming the field it refuses)."""
        from openral import _native

        w, h = (int(v) for v in input_size)
        return _native.Preprocess(
            width=w,
            height=h,
            color_order=str(self.color_order),
            scale=float(self.scale),
            mean=[float(v) for v in self.mean],
            std=[float(v) for v in self.std],
            resize=str(self.resize),
            pad_value=int(self.pad_value),
        )


class SidecarConfig(StrictModel):
    """How to reach and run a ``vlm_sidecar`` model (its own process and venv).

    Attributes:
        endpoint: ZMQ endpoint of the sidecar (``tcp://127.0.0.1:5557``); ``None`` = client default.
        quantization: Weight quantization the sidecar loads the model with.
        timeout_s: How long one request may take before the client gives up.
        trust_remote_code: Whether the sidecar runs the Python code in the model's repository
            (LocateAnything needs it). Only from a ``weights_uri`` pinned to a commit
            (``hf://org/repo@<40-hex commit>``) or a local folder: a branch or tag could be
            re-pointed at other code.
    """

    endpoint: Annotated[str, StringConstraints(pattern=r"^(tcp|ipc|inproc)://.+$")] | None = None
    quantization: Literal["nf4", "int8", "fp16", "bf16", "fp32"] | None = None
    timeout_s: PositiveFloat | None = None
    trust_remote_code: bool = False


def resolve_engine(
    runtime: DetectorRuntime, output_format: OutputFormat, engine: DetectorEngine | None = None
) -> DetectorEngine:
    """The engine a detector runs on.

    Rule: an explicit ``engine`` is used as is (it must suit ``runtime`` and ``output_format``).
    Without one, the engine table's engines that ``runtime`` implies (``implied`` entries of
    :mod:`openral.engines`) pick by output format: runtime ``onnx`` or ``tensorrt`` gives
    ``nanodet_onnx`` for ``nanodet_dfl`` and ``rtdetr_onnx`` for ``rtdetr_deploy``, runtime
    ``pytorch`` means ``zeroshot_hf``. The ``vlm_sidecar`` engine is never implied: name it.

    Args:
        runtime: The manifest's ``runtime``.
        output_format: The contract's ``output_format``.
        engine: The contract's ``engine``, if given.

    Returns:
        The engine.

    Raises:
        ValueError: If the combination is contradictory or no engine follows from it.

    Examples:
        >>> resolve_engine("onnx", "rtdetr_deploy")
        'rtdetr_onnx'
        >>> resolve_engine("pytorch", "hf_zeroshot")
        'zeroshot_hf'
    """
    problem = _engine_problem(runtime, output_format, engine)
    if problem is not None:
        raise ValueError(problem[2])
    if engine is not None:
        return engine
    return next(e.name for e in implied_engines(runtime) if e.output_format == output_format)


def _engine_problem(
    runtime: DetectorRuntime, output_format: OutputFormat, engine: DetectorEngine | None
) -> tuple[tuple[str, ...], str, str] | None:
    """``(loc, code, message)`` of what makes the combination invalid, or ``None``."""
    if engine is not None:
        spec = engine_spec(engine)
        if runtime not in spec.runtimes:
            return (
                ("runtime",),
                "incompatible",
                f"engine {engine} runs on runtime {' or '.join(spec.runtimes)}, not {runtime}",
            )
        if output_format != spec.output_format:
            return (
                ("detector", "output_format"),
                "incompatible",
                f"engine {engine} decodes output_format {spec.output_format}, not {output_format}",
            )
        return None
    implied = implied_engines(runtime)
    if any(e.output_format == output_format for e in implied):
        return None
    if len(implied) == 1:
        only = implied[0]
        named = ", ".join(
            f"{e.name} for {e.output_format}"
            for e in ENGINES
            if runtime in e.runtimes and not e.implied
        )
        hint = f"; name the engine ({named})" if named else ""
        return (
            ("detector", "engine"),
            "incompatible",
            f"runtime {runtime} implies engine {only.name} (output_format "
            f"{only.output_format}), but output_format is {output_format}{hint}",
        )
    return (
        ("detector", "engine"),
        "incompatible",
        f"no {runtime} engine decodes output_format {output_format}",
    )


#: One problem: ``(loc, code, message, value)``, as :func:`error_detail` takes it.
_Problem = tuple[tuple[str, ...], str, str, Any]


class DetectorManifest(WeightsManifest):
    """An object detector: its step publishes ``ObjectsMetadata`` and returns no action.

    Attributes:
        role: ``s1`` puts the skill in the reasoner's palette. A detector has no actuation
            authority either way.
        runtime: What runs the model: ``onnx`` (ONNX Runtime, CPU or CUDA), ``tensorrt``
            (ONNX Runtime's TensorRT provider) or ``pytorch`` (transformers / a sidecar venv).
        weights_uri: Where the weights are (see :func:`parse_weights_uri`). ONNX engines need a
            file: a local path or ``hf://org/repo/file.onnx``.
        detector: The model's input/output contract.
        preprocessing: Frame → tensor; required by ONNX engines, not allowed for the others
            (their processor does it).
        latency_budget_ms: Per-frame inference time the skill is expected to meet.
        max_fps: Cap on frames fed to the detector (overrides the engine default).
        sidecar: Sidecar settings; only for engine ``vlm_sidecar``.
        fp16: Whether the model's detections hold in half precision, so the GPU tier runs it
            there: TensorRT builds an fp16 engine (``runtime: tensorrt``); on ``runtime:
            onnx`` the GPU tier's torch engine runs it in fp16 (heads in fp32) with
            channels-last convolutions. The CPU tier runs fp32 either way. Only for the
            engines the Rust core runs (NanoDet, RT-DETR); say it where a GPU run showed the
            same boxes as fp32 (tests/test_gpu_live.py does for the bundled NanoDet).
    """

    _FORBIDDEN: ClassVar[Mapping[str, str]] = {
        "model_family": "model_family belongs to kind 'vla'; a detector names its engine in "
        "detector.engine and its runtime in runtime",
        "action": "a detector publishes ObjectsMetadata and emits no action; remove the "
        "action contract",
    }

    kind: Literal["detector"]
    role: Literal["s1"] | None = None
    runtime: DetectorRuntime
    detector: DetectorContract
    preprocessing: Preprocessing | None = None
    latency_budget_ms: PositiveFloat
    max_fps: PositiveFloat | None = None
    sidecar: SidecarConfig | None = None
    fp16: bool = False

    @property
    def resolved_engine(self) -> DetectorEngine:
        """``detector.engine`` if given, else derived by :func:`resolve_engine`."""
        return resolve_engine(self.runtime, self.detector.output_format, self.detector.engine)

    @property
    def engine_spec(self) -> EngineSpec:
        """The engine table's entry of :attr:`resolved_engine` (see :mod:`openral.engines`)."""
        return engine_spec(self.resolved_engine)

    @property
    def is_open_vocabulary(self) -> bool:
        """Whether the detector's vocabulary is text (``zeroshot_hf`` or ``vlm_sidecar``)."""
        return self.engine_spec.open_vocabulary

    @property
    def is_retargetable(self) -> bool:
        """Whether ``SetDetectorQuery`` can change what it looks for (``vlm_sidecar`` only)."""
        return self.engine_spec.retargetable

    def _cross_check(self) -> list[InitErrorDetails]:
        problems = super()._cross_check()  # the weights licence
        contract = self.detector
        engine_problem = _engine_problem(self.runtime, contract.output_format, contract.engine)
        if engine_problem is not None:
            loc, code, message = engine_problem
            problems.append(error_detail(loc, code, message, contract.engine or self.runtime))
            return problems
        spec = self.engine_spec
        for rules in (self._input_rules, self._score_rules, self._weights_rules):
            problems.extend(
                error_detail(loc, code, message, value) for loc, code, message, value in rules(spec)
            )
        return problems

    def _input_rules(self, spec: EngineSpec) -> list[_Problem]:
        """What the engine needs of the preprocessing block, the labels, the query and the
        sidecar settings."""
        engine, contract = spec.name, self.detector
        problems: list[_Problem] = []
        if spec.native and self.preprocessing is None:
            problems.append(
                (
                    ("preprocessing",),
                    "missing",
                    f"engine {engine} needs a preprocessing block",
                    None,
                )
            )
        if not spec.native and self.preprocessing is not None:
            why = (
                f"engine {engine} preprocesses frames with the model's own processor; remove "
                "the preprocessing block"
            )
            problems.append((("preprocessing",), "incompatible", why, None))
        if contract.labels is None and not spec.retargetable:
            problems.append(
                (("detector", "labels"), "missing", f"engine {engine} needs labels", None)
            )
        if spec.retargetable and contract.default_query is None:
            why = f"engine {engine} needs a default_query (what to look for at start)"
            problems.append((("detector", "default_query"), "missing", why, None))
        if not spec.retargetable and contract.default_query is not None:
            why = (
                f"engine {engine} has a fixed vocabulary (labels); default_query is for "
                + names_where(lambda e: e.retargetable)
            )
            problems.append(
                (("detector", "default_query"), "incompatible", why, contract.default_query)
            )
        if not spec.sidecar and self.sidecar is not None:
            why = "sidecar settings are for engine " + names_where(lambda e: e.sidecar)
            problems.append((("sidecar",), "incompatible", why, None))
        return problems

    def _score_rules(self, spec: EngineSpec) -> list[_Problem]:
        """``scores`` against the engine, and ``score_threshold`` against ``scores``."""
        contract = self.detector
        if contract.scores != "none":
            if contract.score_threshold is not None:
                return []
            why = "score_threshold is required when the model emits scores"
            return [(("detector", "score_threshold"), "missing", why, None)]
        problems: list[_Problem] = []
        if not spec.scoreless:
            why = f"engine {spec.name} emits scores; scores: none is for " + names_where(
                lambda e: e.scoreless
            )
            problems.append((("detector", "scores"), "incompatible", why, "none"))
        if contract.score_threshold is not None:
            why = (
                "the model emits no scores (confidence is 1.0), so no threshold applies; "
                "remove score_threshold"
            )
            problems.append(
                (("detector", "score_threshold"), "incompatible", why, contract.score_threshold)
            )
        return problems

    def _weights_rules(self, spec: EngineSpec) -> list[_Problem]:
        """``fp16`` against the runtime; the weights a sidecar or a native engine may load."""
        problems: list[_Problem] = []
        if self.fp16 and not spec.native:
            why = (
                f"fp16 is the GPU tier's half precision for the engines the Rust core runs; "
                f"engine {spec.name} runs on {self.runtime} (its own settings choose a dtype)"
            )
            problems.append((("fp16",), "incompatible", why, True))
        sidecar = self.sidecar
        if spec.sidecar and sidecar is not None and sidecar.trust_remote_code:
            ref = parse_weights_uri(self.weights_uri)
            if isinstance(ref, HfRef) and not ref.is_pinned:
                why = (
                    f"sidecar.trust_remote_code runs the Python code of {ref.repo_id}: pin it to "
                    f"a commit, hf://{ref.repo_id}@<40-hex commit> ("
                    f"{ref.revision or 'the default branch'} can move to other code)"
                )
                problems.append((("weights_uri",), "unpinned_revision", why, self.weights_uri))
        if spec.native:
            ref = parse_weights_uri(self.weights_uri, self.skill_dir)
            if isinstance(ref, HfRef) and ref.filename is None:
                why = (
                    f"engine {spec.name} loads one ONNX file: write hf://{ref.repo_id}/<file>.onnx "
                    "or a local path"
                )
                problems.append((("weights_uri",), "bad_uri", why, self.weights_uri))
        return problems
