"""How every ``openral`` command ends on an error: one line on stderr, a distinct exit status.

The line names the problem, its code and the fix (``openral run: cannot start the camera:
source error: file not found: /x.mp4 [source_not_found] — check the path; ...``); the exit status
is the code's (:class:`openral.errors.Exit`, listed in ``docs/errors.md``). An exception that is
no :class:`~openral.errors.OpenralError` is a bug: the same one line with code ``internal``, and
its traceback only with ``OPENRAL_DEBUG=1``. :class:`ReportingGroup` does this for each command
group, so neither the console script nor typer's test runner ever shows a traceback for bad input.
"""

from __future__ import annotations

import os
from typing import Any

import typer
from typer.core import TyperGroup
from typer.exceptions import TyperException

from openral.errors import CODES, Exit, OpenralError, ToolCallError, error_code, fix_for

__all__ = ["DEBUG_ENV", "CliError", "ReportingGroup", "command_group", "explain", "report"]

DEBUG_ENV = "OPENRAL_DEBUG"
"""Set to 1 to see the traceback of an unexpected error (a bug) instead of its one line."""

# Goal keys as the command line names them.
_FLAGS = {
    "goal_params_json.query": "--query",
    "goal_params_json.score_threshold": "--conf",
    "goal_params_json.max_fps": "--max-fps",
}


class CliError(OpenralError):
    """A command-line mistake or failure, with the code of what went wrong (``bad_option``
    unless given: the code of the error it wraps, ``bad_address``, ...)."""

    code = "bad_option"


def explain(e: BaseException) -> str:
    """An error's message on one line, goal keys named as the command-line flags that set them."""
    text = " ".join(line.strip() for line in str(e).splitlines() if line.strip())
    if isinstance(e, ToolCallError) or isinstance(e.__cause__, ToolCallError):
        for key, flag in _FLAGS.items():
            text = text.replace(key, flag)
    return text


def report(e: BaseException, command: str = "openral") -> int:
    """Writes ``e`` as one line on stderr and returns the exit status of its code."""
    code = error_code(e)
    message = explain(e) if isinstance(e, OpenralError) else f"{type(e).__name__}: {e}"
    if code == "internal" and not isinstance(e, OpenralError):
        message = f"internal error (a bug in openral): {message}"
    fix = fix_for(code, allow="--allow-noncommercial")
    typer.echo(f"{command}: {message} [{code}] — {fix}", err=True)
    return int(CODES[code].exit if code in CODES else Exit.FAILED)


class ReportingGroup(TyperGroup):
    """A typer command group whose commands end every error with :func:`report`."""

    def invoke(self, ctx: Any) -> Any:  # typer's vendored click Context
        try:
            return super().invoke(ctx)
        except (TyperException, typer.Exit, typer.Abort):
            raise  # usage errors, typer.Exit and Ctrl-C: typer's own handling
        except Exception as e:
            if not isinstance(e, OpenralError) and os.environ.get(DEBUG_ENV) == "1":
                raise
            name = " ".join(x for x in (ctx.command_path, ctx.invoked_subcommand) if x)
            raise typer.Exit(report(e, name)) from None


def command_group(name: str, help: str, **options: Any) -> typer.Typer:
    """An ``openral`` command group: help when called bare, no shell completion, and every
    error ended by :class:`ReportingGroup`; ``options`` go to :class:`typer.Typer` as well."""
    return typer.Typer(
        name=name,
        help=help,
        no_args_is_help=True,
        add_completion=False,
        cls=ReportingGroup,
        **options,
    )
