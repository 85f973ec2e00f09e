"""The skill registry: every ``*/rskill.yaml`` under a set of folders, kept up to date on demand.

A registry scans its folders once when built and again on :meth:`SkillRegistry.refresh`, which
reports what was added, changed or removed. An invalid manifest does not break the registry: it
is left out of :meth:`~SkillRegistry.list` and kept in :attr:`~SkillRegistry.errors` as the
:class:`openral.ManifestError` that loading it raised.

Example:
    >>> reg = SkillRegistry.from_dirs(default_skill_dirs())
    >>> "nanodet-coco" in reg.names()
    True
    >>> reg.get("nanodet-coco").kind
    'detector'
"""

from __future__ import annotations

import builtins
import hashlib
import os
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import openral
from openral.errors import ManifestError, ManifestProblem, SkillNotFound
from openral.schemas import MANIFEST_FILENAME, AnyManifest, DetectorManifest, load_manifest
from openral.schemas.files import (
    MAX_LABELS_FILE_BYTES,
    MAX_MANIFEST_BYTES,
    FileProblem,
    read_regular_file,
)

__all__ = ["RegistryChanges", "SkillRegistry", "default_skill_dirs"]


def default_skill_dirs() -> list[Path]:
    """The folders holding the bundled rSkills.

    ``<package>/rskills`` when the installed package ships them, else the repository's
    ``rskills/`` (two levels above ``python/openral``, for a source checkout). Empty if neither
    exists.
    """
    package = Path(openral.__file__).resolve().parent
    for candidate in (package / "rskills", package.parent.parent / "rskills"):
        if candidate.is_dir():
            return [candidate]
    return []


@dataclass(frozen=True)
class RegistryChanges:
    """What a :meth:`SkillRegistry.refresh` found.

    Attributes:
        added: Names of skills that appeared (new manifests, or fixed broken ones).
        changed: Names of skills whose manifest (or labels file) now says something different.
        removed: Names of skills that are gone (deleted, or now invalid).
        errors: Manifests that failed to load and were not failing the same way before.
    """

    added: tuple[str, ...] = ()
    changed: tuple[str, ...] = ()
    removed: tuple[str, ...] = ()
    errors: tuple[ManifestError, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.added or self.changed or self.removed or self.errors)


@dataclass(frozen=True)
class _Entry:
    """One manifest file as last loaded."""

    path: Path
    digest: str  # sha256 of the manifest bytes plus its labels file, if any
    result: AnyManifest | ManifestError


def _digest(manifest: Path, extra: Path | None) -> str | None:
    """Content hash of the manifest (and the labels file it names); ``None`` if unreadable.

    Read with the loader's own checks (regular files, size caps): a FIFO or a device in a skill
    folder must not hang or flood the scan before the loader gets to refuse it.
    """
    h = hashlib.sha256()
    try:
        h.update(read_regular_file(manifest, MAX_MANIFEST_BYTES, "manifest"))
        if extra is not None:
            h.update(b"\0")
            h.update(read_regular_file(extra, MAX_LABELS_FILE_BYTES, "labels file"))
    except FileProblem:
        return None
    return h.hexdigest()


def _labels_file(result: AnyManifest | ManifestError) -> Path | None:
    if isinstance(result, DetectorManifest):
        return result.detector.labels_file
    return None


class SkillRegistry:
    """The rSkills found under a list of folders, by name.

    Each folder is searched for ``*/rskill.yaml`` (one skill per sub-folder). Folders that do not
    exist count as empty, so a registry can watch a folder that appears later. If two manifests
    declare the same name, the first one (in folder order, then path order) wins and the other is
    reported in :attr:`errors`.

    Change detection hashes each manifest and its labels file on every refresh (they are small);
    failing manifests are reloaded each time, so fixing a missing labels file is picked up too.
    Methods are safe to call from several threads.
    """

    def __init__(self, dirs: Iterable[str | os.PathLike[str]]) -> None:
        """Scan ``dirs``.

        Args:
            dirs: Folders holding one sub-folder per skill.
        """
        self._dirs = tuple(Path(d).absolute() for d in dirs)
        self._lock = threading.Lock()
        self._entries: dict[Path, _Entry] = {}
        self._by_name: dict[str, AnyManifest] = {}
        self._errors: builtins.list[ManifestError] = []
        self.refresh()

    @classmethod
    def from_dirs(cls, dirs: Iterable[str | os.PathLike[str]]) -> SkillRegistry:
        """Build a registry over ``dirs`` (see the class docs)."""
        return cls(dirs)

    @classmethod
    def default(cls) -> SkillRegistry:
        """A registry over :func:`default_skill_dirs`."""
        return cls(default_skill_dirs())

    @property
    def dirs(self) -> tuple[Path, ...]:
        """The folders this registry scans."""
        return self._dirs

    @property
    def errors(self) -> builtins.list[ManifestError]:
        """The manifests that failed to load at the last refresh, in path order."""
        with self._lock:
            return builtins.list(self._errors)

    def list(self) -> builtins.list[AnyManifest]:
        """The valid manifests, sorted by name."""
        with self._lock:
            return [self._by_name[name] for name in sorted(self._by_name)]

    def names(self) -> builtins.list[str]:
        """The skill names, sorted."""
        with self._lock:
            return sorted(self._by_name)

    def get(self, name: str) -> AnyManifest:
        """The manifest of skill ``name``.

        Raises:
            openral.SkillNotFound: No valid skill has that name; the message lists the known ones.
        """
        with self._lock:
            manifest = self._by_name.get(name)
            if manifest is not None:
                return manifest
            known = ", ".join(sorted(self._by_name)) or "none"
            broken = [e.path for e in self._errors if Path(e.path).parent.name == name]
        hint = f" ({name!r} is in an invalid manifest: {broken[0]})" if broken else ""
        raise SkillNotFound(f"no skill named {name!r}{hint}; known skills: {known}")

    def __contains__(self, name: object) -> bool:
        with self._lock:
            return name in self._by_name

    def __len__(self) -> int:
        with self._lock:
            return len(self._by_name)

    def __iter__(self) -> Iterator[AnyManifest]:
        return iter(self.list())

    def __repr__(self) -> str:
        return f"SkillRegistry(dirs={[str(d) for d in self._dirs]!r}, skills={self.names()!r})"

    def _manifest_paths(self) -> builtins.list[Path]:
        paths: builtins.list[Path] = []
        for folder in self._dirs:
            if folder.is_dir():
                paths.extend(sorted(folder.glob(f"*/{MANIFEST_FILENAME}")))
        return paths

    def refresh(self) -> RegistryChanges:
        """Rescan the folders and reload what changed.

        Returns:
            What was added, changed, removed, and which manifests newly fail.
        """
        with self._lock:
            return self._refresh_locked()

    def _refresh_locked(self) -> RegistryChanges:
        old_entries = self._entries
        old_by_name = self._by_name
        old_errors = {e.path: str(e) for e in self._errors}

        entries: dict[Path, _Entry] = {}
        for path in self._manifest_paths():
            old = old_entries.get(path)
            if old is not None and not isinstance(old.result, ManifestError):
                digest = _digest(path, _labels_file(old.result))
                if digest is not None and digest == old.digest:
                    entries[path] = old
                    continue
            entries[path] = self._load(path)

        by_name: dict[str, AnyManifest] = {}
        errors: builtins.list[ManifestError] = []
        for path, entry in entries.items():
            result = entry.result
            if isinstance(result, ManifestError):
                errors.append(result)
                continue
            if result.name in by_name:
                first = by_name[result.name].skill_dir / MANIFEST_FILENAME
                errors.append(
                    ManifestError(
                        str(path),
                        [
                            ManifestProblem(
                                "name",
                                "duplicate_name",
                                f"skill name {result.name!r} is already defined by {first}",
                            )
                        ],
                    )
                )
                continue
            by_name[result.name] = result

        self._entries = entries
        self._by_name = by_name
        self._errors = errors
        return RegistryChanges(
            added=tuple(sorted(set(by_name) - set(old_by_name))),
            changed=tuple(
                sorted(
                    name
                    for name in set(by_name) & set(old_by_name)
                    if by_name[name] is not old_by_name[name] and by_name[name] != old_by_name[name]
                )
            ),
            removed=tuple(sorted(set(old_by_name) - set(by_name))),
            errors=tuple(e for e in errors if old_errors.get(e.path) != str(e)),
        )

    @staticmethod
    def _load(path: Path) -> _Entry:
        before = _digest(path, None)
        try:
            manifest = load_manifest(path)
        except ManifestError as exc:
            return _Entry(path=path, digest="", result=exc)
        digest = _digest(path, _labels_file(manifest)) or ""
        if _digest(path, None) != before:
            digest = ""  # rewritten while we read it: reload on the next refresh
        return _Entry(path=path, digest=digest, result=manifest)
