"""openral command line: ``openral run | mcp | doctor | skills | sidecar``.

``openral run`` is the main job: a camera bus on the embedded default source (real photos played
as a live stream) with the default detector attached, shown live in the console.

``kill -USR1 <pid>`` makes any openral command print every thread's Python stack to stderr and
go on (for a process that seems stuck). SIGINT always stops a command cleanly, even when the
process was started with it ignored (a background job of a shell, some launchers): Python leaves
an inherited "ignore" in place, and a supervisor's SIGINT would then do nothing. SIGTERM
(systemd, a launcher escalating) stops the same way, so ``openral run`` finishes its results,
recording and preview instead of being cut (``openral mcp`` handles both itself).

Bad input never ends in a traceback: every command ends an error with one line on stderr (the
problem, its code, the fix) and the code's exit status (:mod:`openral.cli.report`, the table in
``docs/errors.md``).
"""

from __future__ import annotations

import faulthandler
import signal

from openral.cli.doctor import doctor
from openral.cli.mcp import mcp
from openral.cli.report import command_group
from openral.cli.run import run
from openral.cli.sidecar import sidecar_app
from openral.cli.skills import skills_app

__all__ = ["app", "main"]

app = command_group("openral", "openral: the robot perception bus.", pretty_exceptions_enable=False)
# `openral run --ros ... --ros-args -r __ns:=/robot1 -p image_fps:=2.0`: what follows
# --ros-args goes to the ROS node, as on any ROS command line.
app.command("run", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(run)
app.command("mcp")(mcp)
app.command("doctor")(doctor)
app.add_typer(skills_app, name="skills")
app.add_typer(sidecar_app, name="sidecar")


def main() -> None:
    """Entry point of the ``openral`` script."""
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    app()
