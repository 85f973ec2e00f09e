"""The sidecar venv and the server's command line: what ``openral sidecar provision | serve`` do.

The grounding model pins its own stack (transformers 4.57 for its remote code, bitsandbytes for
NF4), which must not meet the main venv's, so it gets a venv of its own, created from PyPI::

    openral sidecar provision [--venv PATH]      # python -m venv PATH; pip install the pins
    openral sidecar serve [--socket ...]         # exec PATH/bin/python server.py ...

The server runs from this checkout's ``server.py`` file under the sidecar venv's python, with
``PYTHONPATH`` and ``PYTHONHOME`` dropped from its environment (so nothing of the main venv
leaks in). Everything here builds commands; only :func:`provision` and :func:`exec_server` run
them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

from openral.errors import SidecarError
from openral.schemas import DetectorManifest, HfRef
from openral.sidecar.protocol import DEFAULT_MAX_MESSAGE_BYTES

__all__ = [
    "DEFAULT_MODEL",
    "SIDECAR_REQUIREMENTS",
    "default_endpoint",
    "default_venv",
    "exec_server",
    "model_args",
    "provision",
    "provision_commands",
    "server_command",
    "server_env",
    "server_script",
    "sidecar_python",
]

DEFAULT_MODEL = "nvidia/LocateAnything-3B"

#: The sidecar venv's requirements. The model's remote code is written against transformers
#: 4.57 (its model card's pin); torch / torchvision / bitsandbytes / accelerate are the releases
#: of that time that support it, with NF4 on CUDA 12.x.
SIDECAR_REQUIREMENTS: tuple[str, ...] = (
    "transformers==4.57.1",
    "torch==2.9.1",
    "torchvision==0.24.1",
    "bitsandbytes==0.48.2",
    "accelerate==1.11.0",
    "pillow>=10,<14",
    "pyzmq>=26,<28",
    "msgpack>=1.0,<2",
)

# Environment variables that would let the main venv's packages leak into the sidecar's.
_DROPPED_ENV = ("PYTHONPATH", "PYTHONHOME")


def _error(code: str, message: str) -> SidecarError:
    e = SidecarError(message)
    e.code = code
    return e


def default_venv() -> Path:
    """``$OPENRAL_SIDECAR_VENV``, else ``$XDG_DATA_HOME/openral/sidecar-venv``
    (``~/.local/share/openral/sidecar-venv``)."""
    env = os.environ.get("OPENRAL_SIDECAR_VENV")
    if env:
        return Path(env)
    data = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(data) / "openral" / "sidecar-venv"


def sidecar_python(venv: Path | None = None) -> Path:
    """The sidecar venv's interpreter (it may not exist yet)."""
    return (venv or default_venv()) / "bin" / "python"


def server_script() -> Path:
    """The server file the sidecar venv's python runs."""
    return Path(__file__).resolve().with_name("server.py")


def default_endpoint() -> str:
    """``ipc://<runtime dir>/openral-sidecar-<uid>/locateanything.sock``: a per-user private
    folder in ``$XDG_RUNTIME_DIR`` (or the temp folder)."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) if runtime and Path(runtime).is_dir() else Path(tempfile.gettempdir())
    return f"ipc://{base / f'openral-sidecar-{os.getuid()}' / 'locateanything.sock'}"


def provision_commands(
    venv: Path | None = None,
    *,
    python: str | None = None,
    extra: Sequence[str] = (),
) -> list[list[str]]:
    """The commands that create the sidecar venv and install its pinned requirements.

    Example:
        >>> cmds = provision_commands(Path("/opt/sc"), python="/usr/bin/python3")
        >>> cmds[0]
        ['/usr/bin/python3', '-m', 'venv', '/opt/sc']
        >>> cmds[-1][:4], "transformers==4.57.1" in cmds[-1]
        (['/opt/sc/bin/python', '-m', 'pip', 'install'], True)
    """
    venv = venv or default_venv()
    py = str(sidecar_python(venv))
    return [
        [python or sys.executable, "-m", "venv", str(venv)],
        [py, "-m", "pip", "install", "--upgrade", "pip"],
        [py, "-m", "pip", "install", *SIDECAR_REQUIREMENTS, *extra],
    ]


def provision(
    venv: Path | None = None,
    *,
    extra: Sequence[str] = (),
    run: Callable[..., Any] = subprocess.run,
) -> Path:
    """Creates the sidecar venv (from PyPI; downloads several GB) and returns its python.

    Raises:
        SidecarError: Code ``provision_failed`` if a step fails.
    """
    venv = venv or default_venv()
    for cmd in provision_commands(venv, extra=extra):
        try:
            run(cmd, check=True, env=server_env())
        except (subprocess.CalledProcessError, OSError) as e:
            raise _error(
                "provision_failed", f"creating the sidecar venv {venv} failed at {cmd!r}: {e}"
            ) from e
    return sidecar_python(venv)


def model_args(manifest: DetectorManifest) -> tuple[str, str | None]:
    """The server's ``--model`` and ``--revision`` from a manifest's ``weights_uri``.

    Raises:
        SidecarError: Code ``bad_weights`` for ``hf://org/repo/<file>`` (the sidecar loads a
            whole repository).
    """
    ref = manifest.resolve_weights()
    if isinstance(ref, HfRef):
        if ref.filename is not None:
            raise _error(
                "bad_weights",
                f"{manifest.name}: the sidecar loads a whole repository; write "
                f"hf://{ref.repo_id} without a file path",
            )
        return ref.repo_id, ref.revision
    return str(ref), None


def server_command(
    *,
    python: Path | str,
    socket: str,
    backend: str = "locateanything",
    model: str = DEFAULT_MODEL,
    revision: str | None = None,
    quantization: str | None = "nf4",
    device: str | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    parent_pid: int | None = None,
) -> list[str]:
    """The server's command line.

    Example:
        >>> server_command(python="/sc/bin/python", socket="tcp://127.0.0.1:5557",
        ...                backend="scripted:a.json")[2:6]
        ['--socket', 'tcp://127.0.0.1:5557', '--backend', 'scripted:a.json']
    """
    cmd = [str(python), str(server_script()), "--socket", socket, "--backend", backend]
    cmd += ["--model", model, "--max-message-bytes", str(max_message_bytes)]
    if revision:
        cmd += ["--revision", revision]
    if quantization:
        cmd += ["--quantization", quantization]
    if device:
        cmd += ["--device", device]
    if parent_pid is not None:
        cmd += ["--parent-pid", str(parent_pid)]
    return cmd


def server_env(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for sidecar processes: the current one without ``PYTHONPATH`` and
    ``PYTHONHOME``.

    Example:
        >>> server_env({"PATH": "/bin", "PYTHONPATH": "/x", "PYTHONHOME": "/y"})
        {'PATH': '/bin'}
    """
    env = dict(os.environ if environ is None else environ)
    for key in _DROPPED_ENV:
        env.pop(key, None)
    return env


def exec_server(cmd: Sequence[str]) -> NoReturn:
    """Replaces this process with the server (``os.execve``).

    Raises:
        SidecarError: Code ``sidecar_missing`` when the interpreter does not exist.
    """
    python = Path(cmd[0])
    if not python.is_file():
        raise _error(
            "sidecar_missing",
            f"no sidecar python at {python}: run `openral sidecar provision` first "
            "(or pass --python for a scripted backend)",
        )
    os.execve(python, list(cmd), server_env())
