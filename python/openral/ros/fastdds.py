"""The Fast DDS profile openral applies so that camera images travel through shared memory.

Fast DDS reads ``FASTDDS_DEFAULT_PROFILES_FILE`` once per process, when its first participant is
created (``rclpy.init``). With its defaults a 1280x720 rgb8 image does not fit the implicit
512 KiB shared-memory segment, goes out as fragmented UDP, and best-effort delivery loses almost
every frame; with a segment holding a few frames, 720p30 arrives whole in a few ms.

:func:`apply_fastdds_profile` points the variable at the profile shipped beside this file
(``fastdds_profile.xml``, 16 MiB) or, for frames that need more, at a generated one; a profile the
user chose (the variable already set) is left alone.

Who can read the frames. Fast DDS creates its shared-memory segments in ``/dev/shm`` with mode
0644 whatever the umask (checked: a umask of 077 changes only the lock files), so any local user
could map a segment and read the camera frames in it. :func:`restrict_own_segments` makes the
segments of its user that this process maps 0600 after the bridge starts (processes of the
same user, the usual ROS set-up, are unaffected; another user's node then gets nothing through
shared memory; the bridge repeats this every few seconds, for segments of peers discovered later);
``RosBridgeConfig(shm_private=False)`` leaves them as Fast DDS made them. And a
participant killed with SIGKILL leaves its segments behind: :func:`clean_stale_segments`
removes this user's segments no live participant holds (each holds a ``flock`` on its
``*_el`` file), as ``fastdds shm clean`` does, before the bridge starts.

Example:
    >>> segment_bytes_for(1280 * 720 * 3) == SHIPPED_SEGMENT_BYTES
    True
    >>> segment_bytes_for(3840 * 2160 * 3) // MIB
    96
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import stat
import tempfile
import threading
from pathlib import Path

__all__ = [
    "MIB",
    "PROFILE_ENV",
    "PROFILE_VARS",
    "SHIPPED_PROFILE",
    "SHIPPED_SEGMENT_BYTES",
    "apply_fastdds_profile",
    "clean_stale_segments",
    "profile_xml",
    "restrict_own_segments",
    "segment_bytes_for",
    "use_profile_file",
]

log = logging.getLogger("openral.ros")

MIB = 1024 * 1024
PROFILE_ENV = "FASTDDS_DEFAULT_PROFILES_FILE"
# Fast DDS 2.x (ROS 2 Jazzy's 2.14) reads only this name, 3.x (Kilted's) the one above: openral
# sets both, and a user who set either chose a profile.
_LEGACY_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
PROFILE_VARS = (PROFILE_ENV, _LEGACY_ENV)
"""Every environment variable through which a Fast DDS version reads its profile file."""
SHIPPED_PROFILE = Path(__file__).with_name("fastdds_profile.xml")
SHIPPED_SEGMENT_BYTES = 16 * MIB
# Frames a segment must hold at once: the one being written, ones subscribers still read, slack.
_FRAMES_IN_FLIGHT = 4
_MIN_SEGMENT_BYTES = 12 * MIB

_lock = threading.Lock()
# What this process pointed Fast DDS at (once set, Fast DDS may have loaded it: it reads the
# variable only once), and that profile's segment size (None for a file the caller chose).
_applied: Path | None = None
_applied_segment: int | None = None


def segment_bytes_for(frame_bytes: int) -> int:
    """The shared-memory segment size for frames of ``frame_bytes``: room for four in flight,
    whole MiB, at least 12 MiB; the shipped 16 MiB whenever that suffices."""
    need = _FRAMES_IN_FLIGHT * max(0, frame_bytes) + MIB
    need = max(_MIN_SEGMENT_BYTES, -(-need // MIB) * MIB)
    return SHIPPED_SEGMENT_BYTES if need <= SHIPPED_SEGMENT_BYTES else need


def profile_xml(segment_bytes: int) -> str:
    """The shipped profile with another shared-memory segment size."""
    text = SHIPPED_PROFILE.read_text(encoding="utf-8")
    old = f"<segment_size>{SHIPPED_SEGMENT_BYTES}</segment_size>"
    if old not in text:  # the shipped file and this module must agree
        raise RuntimeError(f"{SHIPPED_PROFILE} has no {old}")
    return text.replace(old, f"<segment_size>{int(segment_bytes)}</segment_size>")


def apply_fastdds_profile(frame_bytes: int | None = None) -> Path | None:
    """Points ``FASTDDS_DEFAULT_PROFILES_FILE`` at a profile whose segment fits ``frame_bytes``.

    Call it before ROS 2 creates its first participant in this process (``rclpy.init``); later
    calls cannot change what Fast DDS loaded and only warn when frames have outgrown it.

    Args:
        frame_bytes: Size of the largest message expected (an image's ``step * height``);
            ``None`` for the shipped profile.

    Returns:
        The profile file in effect, or ``None`` when the user set their own (left untouched).
    """
    global _applied, _applied_segment
    segment = SHIPPED_SEGMENT_BYTES if frame_bytes is None else segment_bytes_for(frame_bytes)
    with _lock:
        if _applied is not None:
            if _applied_segment is not None and segment > _applied_segment:
                log.warning(
                    "frames of %s bytes want a %d MiB shared-memory segment, but Fast DDS "
                    "already has a %d MiB one in this process; large images may be dropped",
                    frame_bytes,
                    segment // MIB,
                    _applied_segment // MIB,
                )
            return _applied
        for var in PROFILE_VARS:
            chosen = os.environ.get(var)
            if chosen:
                log.info("Fast DDS profile from %s=%s (left as set)", var, chosen)
                return None
        if segment == SHIPPED_SEGMENT_BYTES:
            path = SHIPPED_PROFILE
        else:
            path = Path(tempfile.gettempdir()) / f"openral-fastdds-{segment // MIB}mib.xml"
            tmp = path.with_name(f"{path.name}.{os.getpid()}")
            tmp.write_text(profile_xml(segment), encoding="utf-8")
            tmp.replace(path)
        os.environ[PROFILE_ENV] = os.environ[_LEGACY_ENV] = str(path)
        _applied, _applied_segment = path, segment
        log.info("Fast DDS profile %s (%d MiB shared-memory segment)", path, segment // MIB)
        return path


def use_profile_file(path: Path) -> Path:
    """Points ``FASTDDS_DEFAULT_PROFILES_FILE`` at ``path`` (a profile of the caller's choice),
    overriding the environment; same timing rule as :func:`apply_fastdds_profile`."""
    global _applied, _applied_segment
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"Fast DDS profile {path} does not exist")
    with _lock:
        if _applied is not None:
            if _applied != path:
                log.warning("Fast DDS already has %s in this process, not %s", _applied, path)
            return _applied
        os.environ[PROFILE_ENV] = os.environ[_LEGACY_ENV] = str(path)
        _applied, _applied_segment = path, None
        return path


SHM_DIR = Path("/dev/shm")
# Fast DDS 2.x names its files fastrtps_*, 3.x fastdds_*.
_SEGMENT_PREFIXES = ("fastrtps_", "fastdds_")


def _ours(path: Path) -> bool:
    try:
        st = path.lstat()
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid()


def clean_stale_segments(shm_dir: Path = SHM_DIR) -> list[str]:
    """Removes this user's Fast DDS segments that no live participant holds.

    A participant keeps an exclusive ``flock`` on each segment's ``<name>_el`` file while it
    uses the segment; one killed without cleaning up leaves both files (and a port's
    ``sem.<name>_mutex``). Only regular files of this user are touched.

    Returns:
        The names removed.
    """
    removed: list[str] = []
    for el in sorted(shm_dir.glob("*_el")):
        name = el.name.removesuffix("_el")
        if not name.startswith(_SEGMENT_PREFIXES) or not _ours(el):
            continue
        try:
            fd = os.open(el, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # held: a live participant uses it
            for victim in (shm_dir / name, shm_dir / f"sem.{name}_mutex", el):
                if _ours(victim):
                    with contextlib.suppress(OSError):
                        victim.unlink()
                        removed.append(victim.name)
        finally:
            os.close(fd)
    if removed:
        log.info("Fast DDS: removed %d stale shared-memory file(s)", len(removed))
    return removed


def restrict_own_segments(shm_dir: Path = SHM_DIR) -> list[str]:
    """Makes the Fast DDS segments this process has mapped that belong to its user readable by
    that user only (0600): the camera frames in them are then out of other local users' reach
    (the user's own other processes, peers of this one, keep their access).

    Returns:
        The names changed.
    """
    changed: list[str] = []
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return changed
    seen: set[str] = set()
    for line in maps.splitlines():
        path = line.split(maxsplit=5)[-1] if line.count(" ") >= 5 else ""
        p = Path(path)
        if p.parent != shm_dir or not p.name.startswith(_SEGMENT_PREFIXES) or path in seen:
            continue
        seen.add(path)
        if _ours(p) and stat.S_IMODE(p.stat().st_mode) & 0o077:
            with contextlib.suppress(OSError):
                p.chmod(0o600)
                changed.append(p.name)
    return changed
