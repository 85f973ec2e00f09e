"""Files a skill folder names (manifest, labels, weights), opened without trusting the folder.

A third-party skill is a folder someone else wrote. The files its manifest names are read only
if they are what they claim to be:

- a relative path stays inside the skill folder, after every symlink is resolved (a symlink to
  ``/etc/shadow`` or ``~/.ssh`` is refused, one to a sibling file in the folder is fine);
- the file is a regular file (a folder where a folder is allowed): a FIFO would block the
  loader forever, a device such as ``/dev/zero`` would never end, a socket cannot be read;
- it is no larger than a cap chosen per kind of file, checked before reading and again while
  reading (the file may grow in between).

The type is checked on the path (``lstat`` of the resolved path) before it is opened, so a
device is never opened, and again on the open descriptor (``fstat``), so a file swapped in
between is caught. Problems are :class:`FileProblem` with a stable code; the manifest code turns
them into :class:`openral.ManifestProblem` entries.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from openral.sidecar.protocol import file_type

__all__ = [
    "MAX_LABELS_FILE_BYTES",
    "MAX_MANIFEST_BYTES",
    "MAX_WEIGHTS_FILE_BYTES",
    "FileProblem",
    "check_weights_path",
    "file_type",
    "read_regular_file",
    "resolve_inside",
]

#: Bound on an ``rskill.yaml`` (the bundled ones are about 2 KiB).
MAX_MANIFEST_BYTES = 1 << 20

#: Bound on a labels file (COCO's 80 names are 700 bytes; a 270-phrase vocabulary is 4 KiB).
MAX_LABELS_FILE_BYTES = 1 << 20

#: Bound on a single weights file: larger than any model a skill runs here, so a file over it
#: is a mistake (a disk image, a sparse file), not a model.
MAX_WEIGHTS_FILE_BYTES = 32 << 30

# Opened for reading only, never as a controlling terminal, never through a final symlink (the
# path is already resolved: a symlink there now was swapped in), and without blocking on a
# FIFO that appeared since the check.
_OPEN_FLAGS = os.O_RDONLY | os.O_NOCTTY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC


class FileProblem(Exception):
    """A file a skill names is unusable.

    Attributes:
        code: ``missing``, ``outside_skill_dir``, ``not_a_regular_file``, ``file_too_large``
            or ``unreadable``.
    """

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


def resolve_inside(path: Path, folder: Path, what: str) -> Path:
    """``path`` with every symlink resolved, which must lie inside ``folder`` (also resolved).

    Raises:
        FileProblem: ``missing`` (nothing there, or a dangling symlink), ``outside_skill_dir``
            or ``unreadable`` (a symlink loop, a permission error).
    """
    try:
        real = path.resolve(strict=True)
        root = folder.resolve(strict=True)
    except FileNotFoundError:
        raise FileProblem("missing", f"{what} {str(path)!r} does not exist") from None
    except (OSError, RuntimeError) as e:  # RuntimeError: a symlink loop (Python < 3.13)
        raise FileProblem("unreadable", f"{what} {str(path)!r} cannot be resolved: {e}") from None
    if not real.is_relative_to(root):
        raise FileProblem(
            "outside_skill_dir",
            f"{what} {str(path)!r} resolves to {str(real)!r}, outside the skill folder "
            f"{str(root)!r} (a symlink may only point inside it)",
        )
    return real


def _check_mode(path: Path, mode: int, what: str, *, allow_dir: bool = False) -> None:
    if stat.S_ISREG(mode) or (allow_dir and stat.S_ISDIR(mode)):
        return
    wanted = "a regular file or a folder" if allow_dir else "a regular file"
    raise FileProblem(
        "not_a_regular_file", f"{what} {str(path)!r} is a {file_type(mode)}, not {wanted}"
    )


def _check_size(path: Path, size: int, max_bytes: int, what: str) -> None:
    if size > max_bytes:
        raise FileProblem(
            "file_too_large",
            f"{what} {str(path)!r} is {size} bytes; the limit is {max_bytes}",
        )


def read_regular_file(path: Path, max_bytes: int, what: str) -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (the path may be a symlink to one).

    Raises:
        FileProblem: ``missing``, ``not_a_regular_file``, ``file_too_large`` or
            ``unreadable``.
    """
    try:
        real = path.resolve(strict=True)
        _check_mode(path, real.lstat().st_mode, what)
        fd = os.open(real, _OPEN_FLAGS)
    except FileNotFoundError:
        raise FileProblem("missing", f"{what} {str(path)!r} does not exist") from None
    except (OSError, RuntimeError) as e:
        raise FileProblem("unreadable", f"{what} {str(path)!r} is unreadable: {e}") from None
    try:
        st = os.fstat(fd)
        _check_mode(path, st.st_mode, what)
        _check_size(path, st.st_size, max_bytes, what)
        chunks: list[bytes] = []
        total = 0
        while total <= max_bytes:
            chunk = os.read(fd, min(1 << 16, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        _check_size(path, total, max_bytes, what)
        return b"".join(chunks)
    except OSError as e:
        raise FileProblem("unreadable", f"{what} {str(path)!r} is unreadable: {e}") from None
    finally:
        os.close(fd)


def check_weights_path(path: Path, folder: Path | None, *, relative: bool) -> None:
    """Checks a local weights path that exists: a regular file (or a model folder) in bounds.

    A relative ``weights_uri`` must resolve inside the skill folder ``folder``; an absolute path
    (or ``file://`` URI) names a place on this machine on purpose and may be anywhere. A path
    that does not exist passes: the detector reports missing weights with how to get them.

    Raises:
        FileProblem: ``outside_skill_dir``, ``not_a_regular_file``, ``file_too_large`` or
            ``unreadable``.
    """
    what = "weights"
    if not os.path.lexists(path):
        return
    try:
        if relative and folder is not None:
            real = resolve_inside(path, folder, what)
        else:
            real = path.resolve(strict=True)
        st = real.lstat()
    except FileProblem as e:
        if e.code == "missing":  # a dangling symlink: as good as absent
            return
        raise
    except FileNotFoundError:
        return
    except (OSError, RuntimeError) as e:
        raise FileProblem("unreadable", f"{what} {str(path)!r} cannot be resolved: {e}") from None
    _check_mode(path, st.st_mode, what, allow_dir=True)
    if stat.S_ISREG(st.st_mode):
        _check_size(path, st.st_size, MAX_WEIGHTS_FILE_BYTES, what)
