"""Runs an ONNX detector graph with torch operators, on the GPU, fed in place by DLPack.

The GPU tier's engine where ONNX Runtime has no CUDA or TensorRT provider (the PyPI
``onnxruntime`` wheel is CPU-only). The graph is read with ``onnx`` and checked before anything
runs: its default-domain opset must lie in :data:`OPSETS`, every operator must be one of
:data:`SUPPORTED_OPS` and every attribute one that operator's implementation reads (an unknown
operator, domain, opset or attribute, or an attribute value outside what is implemented, is a
:class:`DetectorError` naming it: ``unsupported_op``, ``unsupported_attribute``,
``unsupported_opset``). Each operator follows the ONNX specification of the opset the model
imports (``Softmax`` before 13 flattens to 2-D, ``Split`` by ``num_outputs`` rounds up, ``Resize``
honours every coordinate transformation and ``nearest_mode``, ...); the test suite checks each
against ONNX Runtime on ONNX's own node test cases (``tests/test_torch_engine.py``).

The graph is specialised to the input shapes it is built for: every value that does not depend
on the pixels (weights, their casts, and all shape arithmetic: ``Shape``, ``Range``,
``ConstantOfShape``, ...) is computed once at load (in fp16, the weights autocast would cast
on every run too: :func:`~openral.detectors.torch_onnx.plan.autocast_weights`), and every
shape-like operand (a ``Reshape`` target, ``Resize`` sizes, ``Slice`` bounds, ``TopK``'s k)
becomes a Python value. What is left per
frame is device work only, with no host read-back, so it can be captured: on a CUDA device the
frame's work is recorded once into a CUDA graph and replayed (``capture="cuda_graph"``, the
default there), or traced by ``torch.compile`` (``capture="compile"``); ``capture="none"`` runs the
operators eagerly (the CPU device's default, for checks).

``torch`` and ``onnx`` are imported lazily (the ``hf`` extra, or a host that has them).


The package: :mod:`.spec` (what is implemented, without torch), :mod:`.graph` (load, specialise,
run), :mod:`.plan` (the per-frame steps and what is decided about them at load: rewrites, fp16
heads, last uses), and the operators by family: :mod:`.ops_math`, :mod:`.ops_nn`,
:mod:`.ops_tensor`, :mod:`.ops_reduce`.
"""

from openral.detectors.torch_onnx.graph import TorchOnnxGraph, _ops, full_fp32
from openral.detectors.torch_onnx.plan import LINEAR, autocast_weights, heads
from openral.detectors.torch_onnx.spec import (
    _HOST_FROM,
    _STATIC_ONLY,
    OPSETS,
    SUPPORTED_OPS,
    Capture,
    torch_onnx_available,
)

__all__ = [
    "LINEAR",
    "OPSETS",
    "SUPPORTED_OPS",
    "Capture",
    "TorchOnnxGraph",
    "autocast_weights",
    "full_fp32",
    "heads",
    "torch_onnx_available",
]
# Read by the tests: the operator table and the host-read rules.
_ = (_HOST_FROM, _STATIC_ONLY, _ops)
