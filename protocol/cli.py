"""The root ``isotonic`` command. Each package contributes its own sub-apps through a
``register(app)`` function; this module only composes them and turns project errors into a clear
message and a non-zero exit status, without a traceback."""

from __future__ import annotations

import sys

import typer
from rich.console import Console
from rich.markup import escape

from subjects.errors import IsotonicError

app = typer.Typer(
    name="isotonic",
    help=(
        "Robotic isotonic exercise of the rectus femoris (Henderson & Ueda): plan actuator forces with a "
        "musculoskeletal model, run protocols on a pneumatic knee device or a simulated cohort, record to "
        "MCAP, analyse the EMG."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _register_all() -> None:
    import subjects.cli

    subjects.cli.register(app)
    import sessions.cli

    sessions.cli.register(app)
    import protocol.device_cli

    protocol.device_cli.register(app)
    import protocol.plan_cli

    protocol.plan_cli.register(app)
    import protocol.run_cli

    protocol.run_cli.register(app)
    import protocol.study_cli

    protocol.study_cli.register(app)
    import protocol.power_cli

    protocol.power_cli.register(app)
    # The one place outside `analysis` that imports it: the root CLI mounts its commands.
    import analysis.cli

    analysis.cli.register(app)


_register_all()


def _error(message: str) -> None:
    # The message is plain text: escape it, so that "[ok]" or "[sensors]" are not read as markup.
    Console(stderr=True).print(f"[bold red]error:[/bold red] {escape(message)}", highlight=False, soft_wrap=True)


def _usage_message(exc: typer.TyperException) -> str:
    """One line for a parse error of Typer: what was wrong and where to look for the options."""
    format_message = getattr(exc, "format_message", None)
    text = " ".join((format_message() if format_message else str(exc)).split())
    ctx = getattr(exc, "ctx", None)
    if ctx is not None:
        text += f" (see `{ctx.command_path} --help`)"
    return text


def main(argv: list[str] | None = None) -> None:
    """Console-script entry point.

    Every mistake a user can make ends the same way: one ``error:`` line on stderr and exit status 1,
    no traceback. That covers the project's own errors, Typer's parse errors (a non-numeric value, a
    missing argument, a range callback) and the operating system's (permission denied, a directory
    where a file is expected).
    """
    from subjects.allocator import keep_freed_memory

    keep_freed_memory()  # a command's arrays reuse freed pages instead of faulting in new ones (subjects.allocator)
    try:
        rc = app(args=argv, prog_name="isotonic", standalone_mode=False)
    except IsotonicError as exc:
        _error(str(exc))
        sys.exit(1)
    except typer.Abort:
        Console(stderr=True).print("interrupted")
        sys.exit(130)
    except typer.TyperException as exc:
        _error(_usage_message(exc))
        sys.exit(1)
    except KeyboardInterrupt:
        Console(stderr=True).print("interrupted")
        sys.exit(130)
    except OSError as exc:
        where = f" {exc.filename}" if exc.filename else ""
        _error(f"cannot use{where}: {exc.strerror or exc}")
        sys.exit(1)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
