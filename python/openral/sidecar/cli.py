"""``openral sidecar provision | serve``: the VLM sidecar's venv and server, from the shell.

Mounted on the main app with ``app.add_typer(sidecar_app, name="sidecar")``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from openral.errors import SidecarError
from openral.sidecar import provision as prov
from openral.sidecar.protocol import DEFAULT_MAX_MESSAGE_BYTES

__all__ = ["sidecar_app"]

sidecar_app = typer.Typer(
    name="sidecar",
    help="The VLM sidecar: LocateAnything-3B in its own venv, reached over ZMQ.",
    no_args_is_help=True,
    add_completion=False,
)


@sidecar_app.command("provision")
def provision_cmd(
    venv: Annotated[
        Path | None,
        typer.Option(
            help="Where to create the venv (default $OPENRAL_SIDECAR_VENV or "
            "~/.local/share/openral/sidecar-venv)"
        ),
    ] = None,
    with_: Annotated[
        list[str] | None, typer.Option("--with", help="Extra requirements to install")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Print the commands, run nothing")
    ] = False,
) -> None:
    """Create the sidecar venv with its pinned requirements (from PyPI; several GB)."""
    console = Console()
    target = venv or prov.default_venv()
    extra = with_ or []
    for cmd in prov.provision_commands(target, extra=extra):
        console.print("$ " + " ".join(cmd), highlight=False)
    if dry_run:
        return
    try:
        python = prov.provision(target, extra=extra)
    except SidecarError as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(1) from None
    console.print(f"sidecar venv ready: {python}")


@sidecar_app.command("serve")
def serve_cmd(
    socket: Annotated[
        str | None,
        typer.Option(
            help="ipc:///abs/path or tcp://127.0.0.1:PORT (default: a private ipc socket)"
        ),
    ] = None,
    backend: Annotated[
        str, typer.Option(help="locateanything, or scripted:<answers.json> (tests)")
    ] = "locateanything",
    model: Annotated[str, typer.Option(help="Hub repo id or local folder")] = prov.DEFAULT_MODEL,
    revision: Annotated[str | None, typer.Option(help="Hub revision")] = None,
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
    cmd = prov.server_command(
        python=python or prov.sidecar_python(venv),
        socket=socket or prov.default_endpoint(),
        backend=backend,
        model=model,
        revision=revision,
        quantization=quantization,
        device=device,
        max_message_bytes=max_message_bytes,
    )
    try:
        prov.exec_server(cmd)
    except SidecarError as e:
        Console().print(f"[red]{e}[/red]")
        raise typer.Exit(1) from None
