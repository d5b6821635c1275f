"""Ctrl-C at any moment of a command-line tool, its imports included: exit 130, one line.

``python -m taco_bench.<tool>`` spends its first second importing (numpy, gymnasium, the
cards; torch and Meta-World once a run starts). Python reports a Ctrl-C there, before any
``try`` of the tool can catch it, with a traceback through importlib. When this process
is one of the package's tools, :func:`install_for_cli` replaces that report with one line
and exit status 130 (128 + SIGINT), as every tool ends on a Ctrl-C it catches itself.
A program that merely imports taco_bench keeps Python's own behaviour.

Only the standard library here: this runs before anything else of the package is
imported.
"""

from __future__ import annotations

import contextlib
import os
import sys
from types import TracebackType

EXIT_INTERRUPTED = 130  # 128 + SIGINT, as taco_bench.cli's


def cli_module(argv: list[str] | None = None) -> str | None:
    """The taco_bench module this interpreter was started to run (``python -m X``), or None."""
    argv = list(getattr(sys, "orig_argv", []) if argv is None else argv)
    words = iter(argv[1:])
    for arg in words:
        if arg == "-m":
            module = next(words, "")
        elif arg.startswith("-m"):
            module = arg[2:]
        elif arg in ("-X", "-W", "--check-hash-based-pycs"):  # options with a separate value
            next(words, None)
            continue
        elif arg in ("-c", "-") or not arg.startswith("-"):
            return None  # a script, -c code or stdin: not one of the tools
        else:
            continue
        return module if module.split(".")[0] == "taco_bench" else None
    return None


def _was_running(tb: TracebackType | None) -> bool:
    """Whether the interrupt came after the tool's ``main()`` was entered (else: while it
    was still being imported)."""
    while tb is not None:
        frame = tb.tb_frame
        if frame.f_code.co_name == "main" and frame.f_globals.get("__name__") == "__main__":
            return True
        tb = tb.tb_next
    return False


def _is_interrupt(error: BaseException | None) -> bool:
    """A Ctrl-C, or an error raised because of one: a KeyboardInterrupt that lands while a
    class is created comes out as "RuntimeError: Error calling __set_name__", its cause."""
    seen = 0
    while error is not None and seen < 16:
        if isinstance(error, KeyboardInterrupt):
            return True
        error, seen = error.__cause__ or error.__context__, seen + 1
    return False


def _report_interrupt(kind: type[BaseException], value: BaseException,
                      tb: TracebackType | None, fallback=sys.excepthook) -> None:
    if not _is_interrupt(value):
        fallback(kind, value, tb)
        return
    if _was_running(tb):
        message = "stopped by Ctrl-C; what was written is whole (writes are atomic)"
    else:
        message = "stopped by Ctrl-C while the command was still loading: nothing was run"
    for stream in (sys.stdout, sys.stderr):  # a closed or broken stream says nothing
        with contextlib.suppress(OSError, ValueError):
            stream.flush()
    with contextlib.suppress(OSError, ValueError):
        sys.stderr.write(message + "\n")
        sys.stderr.flush()
    os._exit(EXIT_INTERRUPTED)  # not Python's exit by SIGINT, which shells report as 130 too


def install_for_cli() -> None:
    """Report an uncaught Ctrl-C in one line with status 130, if this is one of the tools."""
    if cli_module() is not None and sys.excepthook is sys.__excepthook__:
        sys.excepthook = _report_interrupt
