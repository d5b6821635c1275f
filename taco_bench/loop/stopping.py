"""A clean stop on SIGINT or SIGTERM: finish to the next episode boundary, checkpoint, say
how to resume.

The first signal only asks: the training loop goes on to the next episode boundary
(at most one episode), writes a checkpoint there (every stage of a stack together)
and raises :class:`Stopped`, which the CLI turns into one line with the exact
``--resume`` command and exit status 128 + the signal (130 for SIGINT, 143 for
SIGTERM). A second signal stops at once (KeyboardInterrupt); the last checkpoint
written is then where a resume starts.
"""

from __future__ import annotations

import contextlib
import signal
import sys

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_requested: int | None = None


class Stopped(Exception):
    """The run stopped cleanly at a checkpoint (or ``where``), as a signal asked."""

    def __init__(self, signum: int, where: str = "at a checkpoint"):
        self.signum = signum
        self.where = where
        super().__init__(f"stopped by {signal.Signals(signum).name}")

    @property
    def exit_status(self) -> int:
        return 128 + self.signum


def requested() -> int | None:
    """The signal that asked for a stop, or None."""
    return _requested


def raise_if_requested(where: str) -> None:
    """Stop here (raise :class:`Stopped`) if a signal asked to: for work with nothing
    to keep, which need not wait for an episode boundary."""
    if _requested is not None:
        raise Stopped(_requested, where)


def _ask(signum: int, frame) -> None:
    global _requested
    if _requested is not None:
        raise KeyboardInterrupt
    _requested = signum
    print(f"\n{signal.Signals(signum).name}: stopping at the next episode boundary, with a "
          "checkpoint (send it again to stop now, from the last checkpoint)",
          file=sys.stderr, flush=True)


@contextlib.contextmanager
def stop_on_signals():
    """While inside, SIGINT and SIGTERM ask the training loop to stop cleanly."""
    global _requested
    _requested = None
    previous = {sig: signal.getsignal(sig) for sig in SIGNALS}
    for sig in SIGNALS:
        signal.signal(sig, _ask)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        _requested = None
