"""One error model: every error carries a code from one table, every code in the table is raised,
the table's document is generated from it, and every command ends bad input with one line.

The command-line cases run the real console script (``openral``, as pip installs it) in a
subprocess, as a person or an agent starts it.
"""

from __future__ import annotations

import ast
import importlib
import os
import pkgutil
import re
import shutil
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

import openral
from helpers import REPO
from openral import _native
from openral import errors as E

PACKAGE = REPO / "python" / "openral"
CODE = re.compile(r"[a-z][a-z0-9_]*")
# Calls whose first argument is an error code: the sidecar protocol's errors and replies, and
# the sidecar client's ``fail(code, message)``.
CODE_FIRST = {"ProtocolError", "ErrorResponse", "fail"}


def _literals(v: ast.expr) -> list[str]:
    """The code literals an expression can give: itself, or either side of ``a if x else b`` and
    ``a or b`` (not strings inside calls or subscripts)."""
    if isinstance(v, ast.Constant) and isinstance(v.value, str):
        return [v.value]
    if isinstance(v, ast.IfExp):
        return _literals(v.body) + _literals(v.orelse)
    if isinstance(v, ast.BoolOp):
        return [x for e in v.values for x in _literals(e)]
    return []


def _raised_codes() -> dict[str, set[str]]:
    """Every code literal in python/openral: a ``code=`` keyword's value, what is assigned to a
    name ``code`` (a class's default, ``code = "a" if x else "b"``), and the first argument of
    the calls in ``CODE_FIRST``; code → files. A manifest's problem codes
    (``ManifestProblem``, made in ``openral.schemas``) are its fields', not error codes."""
    found: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        where = str(path.relative_to(REPO))
        problems_here = path.parent.name == "schemas"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            values: list[ast.expr] = []
            if isinstance(node, ast.Call):
                f = node.func
                name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", None)
                if name in ("ManifestProblem", "FileProblem"):
                    continue
                values += [k.value for k in node.keywords if k.arg == "code"]
                if name in CODE_FIRST and node.args:
                    values.append(node.args[0])
            elif isinstance(node, ast.Assign | ast.AnnAssign) and node.value is not None:
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                named = any(
                    isinstance(t, ast.Name) and t.id in ("code", "missing_code") for t in targets
                )
                if named and not problems_here:
                    values.append(node.value)
            for v in values:
                for c in _literals(v):
                    found.setdefault(c, set()).add(where)
    return found


def _native_codes() -> set[str]:
    return {exc.code for _, _, exc in _native._core_error_samples()} | {"internal"}


def _error_classes() -> Iterator[type[E.OpenralError]]:
    """Every subclass of OpenralError in the package (its modules imported first)."""
    for info in pkgutil.walk_packages([str(PACKAGE)], "openral."):
        if info.name.startswith(("openral.ros.", "openral._")) or info.name == "openral.ros":
            continue  # needs ROS 2 (tested in test_ros)
        try:
            importlib.import_module(info.name)
        except ImportError:
            continue  # an extra this venv lacks
    todo = [E.OpenralError]
    while todo:
        cls = todo.pop()
        yield cls
        todo.extend(cls.__subclasses__())


def test_every_code_raised_is_in_the_table_and_every_row_is_raised() -> None:
    raised = _raised_codes()
    native = _native_codes()
    assert raised and native
    unknown = {c: sorted(w) for c, w in raised.items() if c not in E.CODES}
    assert not unknown, f"codes raised but not in openral.errors.CODES: {unknown}"
    assert native <= set(E.CODES), native - set(E.CODES)
    dead = set(E.CODES) - set(raised) - native
    assert not dead, f"codes in the table that nothing raises: {sorted(dead)}"
    for row in E.CODES.values():
        assert CODE.fullmatch(row.code) and row.meaning.endswith(".") and row.fix, row
        assert row.area and isinstance(row.exit, E.Exit), row


def test_every_error_class_has_its_own_default_code() -> None:
    classes = list(_error_classes())
    names = {c.__name__ for c in classes}
    assert {"SkillError", "ToolCallError", "SkillNotFound", "ManifestError"} <= names
    assert {"RecordingError", "CalibrationError", "RequestRefused", "CliError"} <= names
    for cls in classes:
        assert "code" in vars(cls), f"{cls.__name__} has no default code of its own"
        assert cls.code in E.CODES, (cls.__name__, cls.code)
    # A code given at the raise site wins over the default.
    assert E.SkillError("x").code == "skill_error"
    assert E.SkillError("x", code="camera_lost").code == "camera_lost"
    assert E.ToolCallError("T", ["p"]).code == "invalid_arguments"
    assert E.ToolCallError("T", ["p"], code="invalid_goal").code == "invalid_goal"
    assert E.SkillNotFound("no skill named 'x'").code == "unknown_skill"
    missing = E.ManifestError("/x", [E.ManifestProblem("", "file_not_found", "no such file")])
    bad = E.ManifestError("/x", [E.ManifestProblem("name", "missing", "required")])
    assert (missing.code, bad.code) == ("manifest_not_found", "invalid_manifest")


def test_the_document_is_generated_from_the_table() -> None:
    doc = REPO / "docs" / "errors.md"
    assert doc.read_text(encoding="utf-8") == E.error_code_table(), (
        "docs/errors.md is out of date: python tools/error_codes.py"
    )
    r = subprocess.run(
        [sys.executable, str(REPO / "tools" / "error_codes.py"), "--check"], timeout=60
    )
    assert r.returncode == 0
    for code in E.CODES:
        assert f"| `{code}` |" in doc.read_text(encoding="utf-8")


def test_hints_and_codes_come_from_the_table() -> None:
    assert E.fix_for("licence_refused", allow="--allow-noncommercial").endswith(
        "(--allow-noncommercial)"
    )
    assert E.fix_for("no_such_code") == E.CODES["error"].fix
    assert E.error_code(ValueError("a bug")) == "internal"
    try:
        try:
            raise E.DetectorError("no weights", code="weights_missing")
        except E.DetectorError as inner:
            raise RuntimeError("wrapped") from inner
    except RuntimeError as outer:
        assert E.error_code(outer) == "weights_missing"  # a foreign error raised from ours
    assert E.CODES["internal"].exit == E.Exit.SOFTWARE == 70


# -- the command line: bad input ends in one line on stderr, a distinct status, no traceback -----


def _openral() -> str:
    exe = shutil.which("openral", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("no openral console script beside this Python (pip install -e .)")
    return exe


@pytest.fixture(scope="module")
def bad_manifest(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("skills") / "broken"
    d.mkdir()
    (d / "rskill.yaml").write_text("schema_version: '0.1'\nkind: detector\nname: Broken!\n")
    return d


@pytest.fixture(scope="module")
def taken_port() -> Iterator[int]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        yield int(s.getsockname()[1])


def _cases(bad_manifest: Path, port: int, out: Path) -> list[tuple[list[str], str, int, str]]:
    """(arguments, code, exit status, what the line must name)."""
    run = ["run", "--no-preview", "--out", str(out), "--source", "test:320x240@10"]
    missing = "/nonexistent/missing.mp4"
    return [
        (["mcp", "--source", missing], "source_not_found", 66, missing),
        (["run", "--no-preview", "--out", str(out), "--source", missing], "source_not_found", 66,
         missing),
        (["run", "--no-preview", "--out", str(out), "--source", "http://"], "invalid_spec", 2,
         "http://"),
        ([*run, "--skill", "no-such-skill"], "unknown_skill", 2, "no-such-skill"),
        (["mcp", "--source", "test:320x240@10", "--skill", "no-such-skill"], "unknown_skill", 2,
         "no-such-skill"),
        ([*run, "--skill", str(bad_manifest)], "invalid_manifest", 65, "rskill.yaml"),
        ([*run, "--skill", "locateanything-3b-nf4"], "licence_refused", 77,
         "--allow-noncommercial"),
        ([*run, "--serve", str(port)], "address_in_use", 71, str(port)),
        (["mcp", "--http", str(port)], "address_in_use", 71, str(port)),
        ([*run, "--serve", "localhost:99999"], "bad_address", 2, "99999"),
        (["mcp", "--http", "0.0.0.0:0", "--token", "short"], "weak_token", 78, "16"),
        ([*run, "--camera-info", "/nonexistent.yaml", "--record", str(out / "r.mcap")],
         "file_not_found", 66, "/nonexistent.yaml"),
        (["sidecar", "serve", "--python", "/nonexistent/python"], "sidecar_missing", 69,
         "openral sidecar provision"),
        (["sidecar", "provision", "--lock", "/nonexistent.lock"], "lock_missing", 66,
         "/nonexistent.lock"),
    ]  # fmt: skip


def test_bad_input_ends_in_one_line_and_a_distinct_status(
    bad_manifest: Path, taken_port: int, tmp_path: Path
) -> None:
    exe = _openral()
    env = {k: v for k, v in os.environ.items() if k != "OPENRAL_TOKEN"}
    for args, code, status, names in _cases(bad_manifest, taken_port, tmp_path / "out"):
        r = subprocess.run(
            [exe, *args],
            capture_output=True,
            text=True,
            timeout=120,
            stdin=subprocess.DEVNULL,
            env={**env, "COLUMNS": "80"},
        )
        assert "Traceback" not in r.stderr + r.stdout, (args, r.stderr)
        assert r.returncode == status, (args, r.returncode, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert lines, args
        last = lines[-1]
        assert last.startswith("openral ") and f"[{code}] — " in last, (args, last)
        assert names in last, (args, last)
        assert last.endswith(E.fix_for(code, allow="--allow-noncommercial")), (args, last)
        assert r.stdout == "" or args[0] != "mcp", (args, r.stdout)  # stdout: protocol only


def test_skills_validate_and_doctor_take_bad_manifests_without_a_traceback(
    bad_manifest: Path, tmp_path: Path
) -> None:
    exe = _openral()
    r = subprocess.run(
        [exe, "skills", "validate", str(bad_manifest), str(tmp_path / "nothing")],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert "Traceback" not in r.stdout + r.stderr
    assert r.returncode == 66 and "FAIL" in r.stdout and "file_not_found" in r.stdout, r.stdout
    r = subprocess.run(
        [exe, "skills", "validate", str(bad_manifest)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 65 and "Traceback" not in r.stdout + r.stderr, r.stdout
    r = subprocess.run([exe, "doctor"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stdout + r.stderr, r.stderr


def test_a_bug_is_one_line_too_and_its_traceback_is_there_when_asked(tmp_path: Path) -> None:
    """An exception that is no OpenralError is a bug: one line with code ``internal``, status
    70; with OPENRAL_DEBUG=1 the traceback. No bad input reaches one, so a command that raises
    one is added to the real app in a second process."""
    code = (
        "import sys, typer\n"
        "from openral.cli import app\n"
        "@app.command('boom')\n"
        "def boom() -> None:\n"
        "    raise KeyError('the bug')\n"
        "sys.argv = ['openral', 'boom']\n"
        "from openral.cli import main\n"
        "main()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 70 and "Traceback" not in r.stderr, r.stderr
    assert "internal error (a bug in openral): KeyError" in r.stderr and "[internal]" in r.stderr
    env = {**os.environ, "OPENRAL_DEBUG": "1"}
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env
    )
    assert r.returncode == 1 and "Traceback" in r.stderr and "the bug" in r.stderr


def test_the_package_exports_the_error_model() -> None:
    for name in ("CODES", "ErrorCode", "Exit", "RequestRefused", "error_code", "fix_for"):
        assert hasattr(E, name), name
    assert openral.OpenralError is E.OpenralError
