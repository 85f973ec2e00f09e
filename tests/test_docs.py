"""Every docstring example in the package runs. The modules are found from the files
(:func:`helpers.modules_with_examples`), so a new module's examples cannot be left out; the ROS
modules' run in test_ros.py, each in a ROS domain of its own."""

from __future__ import annotations

import importlib.util

import pytest

from helpers import modules_with_examples, run_examples

ROS = "openral.ros"
# Modules whose examples need an extra (the module imports without it): module → (import, extra).
NEEDS = {"openral.record": ("mcap", "record")}


def test_examples_are_found():
    found = modules_with_examples()
    assert {"openral.bus", "openral.schemas.manifest", "openral.detectors.base"} <= set(found)
    assert modules_with_examples(ROS) and set(modules_with_examples(ROS)) < set(found)


_ROS_MODULES = set(modules_with_examples(ROS))


@pytest.mark.parametrize("module", [m for m in modules_with_examples() if m not in _ROS_MODULES])
def test_docstring_examples_run(module: str):
    if module in NEEDS and importlib.util.find_spec(NEEDS[module][0]) is None:
        pytest.skip(f"{module}'s examples need the {NEEDS[module][1]} extra")
    run_examples(module)
