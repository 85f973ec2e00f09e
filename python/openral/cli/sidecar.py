"""``openral sidecar provision | serve``: the VLM sidecar's venv and server, from the shell.

Mounted on the main app with ``app.add_typer(sidecar_app, name="sidecar")``. ``provision``
installs the hash-locked requirements (see :mod:`openral.sidecar.provision`) under a progress
display: one bar per step, counting the packages pip has resolved, with the file it is downloading.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from openral.cli.report import command_group
from openral.sidecar import provision as prov
from openral.sidecar.protocol import DEFAULT_MAX_MESSAGE_BYTES

__all__ = ["sidecar_app"]

sidecar_app = command_group(
    "sidecar", "The VLM sidecar: LocateAnything-3B in its own venv, reached over ZMQ."
)


class _RichProgress:
    """A :class:`~openral.sidecar.provision.ProvisionProgress` on a rich progress display."""

    def __init__(self, progress: Progress):
        self.progress = progress
        self.task: TaskID | None = None
        self.title = ""
        self.total = 0

    def begin(self, step: prov.ProvisionStep, index: int, count: int) -> None:
        self.title = f"[{index + 1}/{count}] {step.title}"
        self.total = step.packages
        self.task = self.progress.add_task(self.title, total=self.total or None)

    def output(self, step: prov.ProvisionStep, line: str) -> None:
        event = prov.pip_event(line)
        if event is None or self.task is None:
            return
        kind, what = event
        if kind == "collect":
            self.progress.advance(self.task)
        elif kind == "skip":
            # A lock entry for another platform: pip will not collect it here.
            self.total = max(1, self.total - 1)
            self.progress.update(self.task, total=self.total)
        self.progress.update(self.task, description=f"{self.title}: {kind} {what}"[:120])

    def end(self, step: prov.ProvisionStep) -> None:
        if self.task is not None:
            total = self.total or 1
            self.progress.update(self.task, description=self.title, total=total, completed=total)


@sidecar_app.command("provision")
def provision_cmd(
    venv: Annotated[
        Path | None,
        typer.Option(
            help="Where to create the venv (default $OPENRAL_SIDECAR_VENV or "
            "~/.local/share/openral/sidecar-venv)"
        ),
    ] = None,
    lock: Annotated[
        Path | None,
        typer.Option(help="A hash-locked requirements file (default: the bundled lock)"),
    ] = None,
    with_: Annotated[
        list[str] | None,
        typer.Option("--with", help="Extra requirements to install after the lock (unhashed)"),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the commands, run nothing")
    ] = False,
) -> None:
    """Create the sidecar venv from its hash-locked requirements (from PyPI; several GB)."""
    console = Console()
    target = venv or prov.default_venv()
    extra = with_ or []
    cmds = prov.provision_commands(target, lock=lock, extra=extra)  # errors: see ReportingGroup
    for cmd in cmds:
        console.print("$ " + " ".join(cmd), highlight=False, soft_wrap=True)
    if extra:
        console.print(
            f"[yellow]--with {' '.join(extra)}: installed by name, not hash-checked[/yellow]"
        )
    if dry_run:
        return
    columns = (
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console) as bar:
        python = prov.provision(target, lock=lock, extra=extra, progress=_RichProgress(bar))
    console.print(f"sidecar venv ready: {python}")


@sidecar_app.command("serve")
def serve_cmd(
    socket: Annotated[
        str | None,
        typer.Option(
            help="ipc:///abs/path or tcp://127.0.0.1:PORT (default: a private ipc socket)"
        ),
    ] = None,
    model: Annotated[str, typer.Option(help="Hub repo id or local folder")] = prov.DEFAULT_MODEL,
    revision: Annotated[
        str | None,
        typer.Option(help="Hub revision: a 40-hex commit (default: the bundled skill's pin)"),
    ] = None,
    trust_remote_code: Annotated[
        bool,
        typer.Option(
            help="Run the model's own code (refused for a Hub repo without a commit revision)"
        ),
    ] = True,
    quantization: Annotated[str, typer.Option(help="nf4, int8, bf16, fp16, fp32")] = "nf4",
    device: Annotated[str | None, typer.Option(help="torch device (default cuda)")] = None,
    venv: Annotated[Path | None, typer.Option(help="The sidecar venv")] = None,
    python: Annotated[
        Path | None, typer.Option(help="Interpreter to run the server with (overrides --venv)")
    ] = None,
    max_message_bytes: Annotated[
        int, typer.Option(help="Bound on every message")
    ] = DEFAULT_MAX_MESSAGE_BYTES,
) -> None:
    """Run the sidecar server in the foreground (exec; stops on SIGTERM / Ctrl-C)."""
    if revision is None and model == prov.DEFAULT_MODEL:
        revision = prov.DEFAULT_REVISION
    cmd = prov.server_command(
        python=python or prov.sidecar_python(venv),
        socket=socket or prov.default_endpoint(),
        model=model,
        revision=revision,
        quantization=quantization,
        device=device,
        max_message_bytes=max_message_bytes,
        trust_remote_code=trust_remote_code,
    )
    prov.exec_server(cmd)
