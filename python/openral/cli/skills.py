"""``openral skills``: list the rSkills the registry finds, and validate manifests.

- ``openral skills list [--dir DIR ...]``: a table of the valid skills (name, kind, role, engine,
  runtime, whether the tier is picked at run time, licence, commercial use).
- ``openral skills validate [PATH ...]``: check manifests (a skill folder, an ``rskill.yaml``, or
  a folder of skill folders; default: the bundled ``rskills/``). Prints every problem of every
  invalid manifest; exits 0 when all are valid, else with the status of ``invalid_manifest``
  (65), or of ``manifest_not_found`` (66) when a path names no manifest at all.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from openral.cli.report import command_group
from openral.engines import tiers_for
from openral.errors import CODES, ManifestError, ManifestProblem
from openral.schemas import (
    MANIFEST_FILENAME,
    AnyManifest,
    DetectorManifest,
    RosActionManifest,
    load_manifest,
)
from openral.skills.registry import SkillRegistry, default_skill_dirs

__all__ = ["skills_app"]

skills_app = command_group("skills", "List and validate rSkill manifests.")


def _console() -> Console:
    # Made per command so it writes to the sys.stdout current at the call (CliRunner swaps it).
    return Console(highlight=False, soft_wrap=True)


def _say(console: Console, text: str, style: str | None = None) -> None:
    console.print(text, markup=False, style=style)


def _engine(m: AnyManifest) -> str:
    return m.resolved_engine if isinstance(m, DetectorManifest) else "-"


def _runtime(m: AnyManifest) -> str:
    if isinstance(m, DetectorManifest):
        return m.runtime
    return "ros2" if isinstance(m, RosActionManifest) else "-"


def _tier(m: AnyManifest) -> str:
    """Whether the detector tier is picked at run time from the machine's capabilities."""
    if not isinstance(m, DetectorManifest):
        return "-"
    tiers = tiers_for(m.engine_spec, m.runtime)
    return f"{'yes' if len(tiers) > 1 else 'no'} ({' / '.join(tiers)})"


@skills_app.command("list")
def list_skills(
    dirs: Annotated[
        list[Path] | None,
        typer.Option(
            "--dir", "-d", help="Folder of skill folders (repeatable); default: bundled rskills."
        ),
    ] = None,
) -> None:
    """List the valid skills."""
    console = _console()
    registry = SkillRegistry.from_dirs(dirs if dirs else default_skill_dirs())
    table = Table(title="rSkills")
    table.add_column("name", no_wrap=True)
    table.add_column("kind")
    table.add_column("role")
    table.add_column("engine")
    table.add_column("runtime")
    table.add_column("tier-agnostic")
    table.add_column("licence")
    table.add_column("commercial")
    for m in registry.list():
        role = getattr(m, "role", None) or "-"
        licence = m.license.weights_license or m.license.spdx
        table.add_row(
            m.name,
            m.kind,
            role,
            _engine(m),
            _runtime(m),
            _tier(m),
            licence,
            "yes" if m.license.commercial_use else "no",
        )
    console.print(table)
    if not len(registry):
        searched = ", ".join(str(d) for d in registry.dirs) or "no folders"
        _say(console, f"no skills found (searched {searched})")
    if registry.errors:
        _say(
            console,
            f"{len(registry.errors)} invalid manifest(s) left out; run `openral skills validate`",
            style="yellow",
        )


def _collect(paths: list[Path]) -> tuple[list[Path], list[ManifestError]]:
    """Manifest files named by ``paths``, and errors for paths that name none."""
    files: list[Path] = []
    errors: list[ManifestError] = []
    for path in paths:
        if path.is_file():
            files.append(path)
        elif (path / MANIFEST_FILENAME).is_file():
            files.append(path / MANIFEST_FILENAME)
        elif path.is_dir():
            found = sorted(path.glob(f"*/{MANIFEST_FILENAME}"))
            if not found:
                errors.append(
                    ManifestError(
                        str(path),
                        [ManifestProblem("", "file_not_found", f"no */{MANIFEST_FILENAME} here")],
                    )
                )
            files.extend(found)
        else:
            errors.append(
                ManifestError(str(path), [ManifestProblem("", "file_not_found", "no such path")])
            )
    return files, errors


@skills_app.command("validate")
def validate(
    paths: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Skill folders, rskill.yaml files or folders of skill folders; "
            "default: bundled rskills.",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Validate manifests; print every problem; exit 1 if any manifest is invalid."""
    console = _console()
    targets = paths if paths else default_skill_dirs()
    if not targets:
        _say(console, "no skill folders to validate (no bundled rskills found)", style="red")
        raise typer.Exit(int(CODES["manifest_not_found"].exit))
    files, errors = _collect(targets)
    valid = 0
    seen: dict[str, Path] = {}
    for file in files:
        try:
            manifest = load_manifest(file)
        except ManifestError as exc:
            errors.append(exc)
            continue
        where = manifest.skill_dir / MANIFEST_FILENAME
        if manifest.name in seen:
            problem = ManifestProblem(
                "name",
                "duplicate_name",
                f"skill name {manifest.name!r} is already defined by {seen[manifest.name]}",
            )
            errors.append(ManifestError(str(where), [problem]))
            continue
        seen[manifest.name] = where
        valid += 1
        _say(console, f"ok    {manifest.name}  ({where})", style="green")
    for err in errors:
        _say(console, f"FAIL  {err.path}: {len(err.errors)} problem(s)", style="red")
        for problem in err.errors:
            _say(console, f"        {problem}")
    _say(console, f"{valid} valid, {len(errors)} invalid")
    if errors:
        raise typer.Exit(max(int(CODES[e.code].exit) for e in errors))
