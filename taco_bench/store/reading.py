"""Reading a file that came from a user or a run folder, and the JSON in it, with limits.

Every file taco-bench reads from a user or a run folder (a card, a run folder's
``run.json``, ``result.json`` and ``metrics.jsonl``, a checkpoint or policy, a record
or stamp in ``results/``, the page and figures ``leaderboard --check`` compares) comes
through here, so that no input, however made, can
hang a command or fill its memory: it must be a regular file (``/dev/zero`` and
FIFOs are refused before they are opened, and the open itself cannot block), it may
hold at most a stated number of bytes (read as that many and one more, never all of a
file that grew), and JSON in it may nest at most :data:`MAX_JSON_DEPTH` deep with
numbers of at most :data:`MAX_NUMBER_CHARS` characters. What breaks a rule is an
:class:`InputFileError`, one line naming the file, what is wrong and the fix; each
reader turns it into its own error (a card's, a record's, a checkpoint's), as it does
an ``OSError``. This module imports nothing of taco-bench, so every layer may use it.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from pathlib import Path
from typing import Any

KIB, MIB, GIB = 1 << 10, 1 << 20, 1 << 30

# The limits, each well above what the package itself writes, so that only a file made
# some other way meets one.
CARD_LIMIT = 1 * MIB  # the largest card, mt50's task set, is 2 KiB
# A record of transfer-12 at the full budget (12 targets, a curve point every 20,000 of
# 1e6 steps) is ~200 KiB; run.json and verified.json are smaller still.
JSON_LIMIT = 64 * MIB
# metrics.jsonl: a 20M-step MT50 run writes a few thousand lines of ~3 KiB each.
METRICS_LIMIT = 1 * GIB
# A checkpoint holds the replay buffer: 1e6 transitions of a 39-float observation (MT50
# with its one-hot task id: 89 floats) is ~0.8 GiB; the limit leaves room for larger
# buffers set by --set replay_capacity, and stays below the memory of a training box.
CHECKPOINT_LIMIT = 32 * GIB
FIGURE_LIMIT = 64 * MIB  # a leaderboard figure: a few hundred KiB
PAGE_LIMIT = 64 * MIB  # the leaderboard page that --check compares

# JSON: taco-bench's own files nest at most 6 deep and hold no number longer than 25
# characters (a float's repr, an env-step count); a seed has at most 10 digits. Python's
# own limits are far beyond (its recursion limit, 4300 digits), and meeting them is a
# RecursionError or ValueError traceback, not a line.
MAX_JSON_DEPTH = 64
MAX_NUMBER_CHARS = 40  # a 128-bit integer has 39 digits

_CHUNK = 1 * MIB


class InputFileError(ValueError):
    """A file is not a regular file, is larger than its limit, is not UTF-8, or holds
    JSON beyond the limits; the message names the file, the problem and the fix."""

    def __init__(self, path: str | Path, reason: str):
        self.path, self.reason = str(path), reason
        super().__init__(f"{path}: {reason}")


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO (named pipe)"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def _size_words(size: int) -> str:
    for unit, name in ((GIB, "GiB"), (MIB, "MiB"), (KIB, "KiB")):
        if size >= unit:
            return f"{size / unit:.1f} {name}"
    return f"{size} bytes"


def check_regular(path: Path, limit: int, what: str) -> int:
    """``path``'s size, once it is a regular file of at most ``limit`` bytes (a
    symlink to one is one). A missing file is the FileNotFoundError its reader expects."""
    info = os.stat(path)  # before opening: opening a FIFO would wait for a writer
    if not stat.S_ISREG(info.st_mode):
        raise InputFileError(path, f"is {_kind(info.st_mode)}, where a {what} must be a "
                             "regular file: replace it with the file itself")
    if info.st_size > limit:
        size, most = _size_words(info.st_size), _size_words(limit)
        if size == most:  # just over: the rounded sizes would read the same
            size, most = f"{info.st_size:,} bytes", f"{limit:,} bytes"
        raise InputFileError(path, f"is {size}, more than the {most} a {what} can be: it "
                             "is not a file taco-bench wrote; replace it with the one the "
                             "run wrote")
    return info.st_size


def _open(path: Path, limit: int, what: str) -> int:
    """A file descriptor of ``path``, checked before and after opening (the file could
    be swapped between the two)."""
    check_regular(path, limit, what)
    # O_NONBLOCK: a FIFO put in the file's place since the check cannot block the open
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise InputFileError(path, f"is not a regular file, where a {what} must be one")
    except BaseException:
        os.close(fd)
        raise
    return fd


def read_bytes_limited(path: str | Path, limit: int, what: str) -> bytes:
    """The bytes of ``path``, a regular file of at most ``limit`` bytes (``what`` names
    it in the errors: "result record", "checkpoint", ...)."""
    fd = _open(Path(path), limit, what)
    with os.fdopen(fd, "rb") as handle:
        try:
            # In chunks: read(limit + 1) would allocate the whole limit up front (a
            # MemoryError for a 1 KB policy under a limit of GBs); never more than the
            # limit plus one chunk, even of a file that grew since it was checked.
            chunks, total = [], 0
            while total <= limit and (chunk := handle.read(min(_CHUNK, limit + 1 - total))):
                chunks.append(chunk)
                total += len(chunk)
            data = b"".join(chunks)
        except MemoryError:  # under its limit, and still more than this machine has free
            raise InputFileError(path, f"is larger than the memory this machine has free "
                                 f"to read a {what} into: free memory, or read it on a "
                                 "larger machine") from None
    if len(data) > limit:
        raise InputFileError(path, f"grew past the {_size_words(limit)} a {what} can be "
                             "while it was read")
    return data


def read_text_limited(path: str | Path, limit: int, what: str) -> str:
    """The UTF-8 text of ``path`` (see :func:`read_bytes_limited`)."""
    data = read_bytes_limited(path, limit, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise InputFileError(path, f"is not UTF-8 text (byte {err.start} is "
                             f"{data[err.start:err.start + 1]!r}), as a {what} must be: "
                             "save it as UTF-8") from None


def sha256_limited(path: str | Path, limit: int, what: str) -> str:
    """The hex sha256 of ``path``'s bytes, read a chunk at a time (a regular file of at
    most ``limit`` bytes)."""
    digest, read = hashlib.sha256(), 0
    fd = _open(Path(path), limit, what)
    with os.fdopen(fd, "rb") as handle:
        while chunk := handle.read(_CHUNK):
            read += len(chunk)
            if read > limit:
                raise InputFileError(path, f"grew past the {_size_words(limit)} a {what} "
                                     "can be while it was read")
            digest.update(chunk)
    return digest.hexdigest()


# -- JSON -------------------------------------------------------------------------------------
class _JsonLimit(ValueError):
    pass


def _number(kind: type):
    def parse(text: str) -> Any:
        if len(text) > MAX_NUMBER_CHARS:
            raise _JsonLimit(f"holds a number of {len(text)} characters ({text[:12]}...), "
                             f"more than the {MAX_NUMBER_CHARS} any number taco-bench "
                             "writes has")
        return kind(text)
    return parse


_parse_int, _parse_float = _number(int), _number(float)


def _depth(value: Any) -> int:
    """How deep ``value`` nests (a scalar: 0), without recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        children = (item.values() if isinstance(item, dict)
                    else item if isinstance(item, list) else None)
        if children is None:
            continue
        deepest = max(deepest, depth)
        if deepest > MAX_JSON_DEPTH:
            break
        stack.extend((child, depth + 1) for child in children)
    return deepest


def parse_json(text: str | bytes, where: str | Path) -> Any:
    """The JSON value of ``text`` (from ``where``, which the errors name), within the
    depth and number limits; malformed JSON is an InputFileError too."""
    try:
        value = json.loads(text, parse_int=_parse_int, parse_float=_parse_float)
    except _JsonLimit as err:
        raise InputFileError(where, f"{err}: it is not a file taco-bench wrote") from None
    except RecursionError:  # json's scanner recurses: this is deeper than Python goes
        raise InputFileError(where, f"nests deeper than the {MAX_JSON_DEPTH} levels JSON "
                             "from taco-bench has: it is not a file taco-bench wrote") from None
    except ValueError as err:  # JSONDecodeError, UnicodeDecodeError of bytes
        raise InputFileError(where, f"not valid JSON ({err})") from None
    if _depth(value) > MAX_JSON_DEPTH:
        raise InputFileError(where, f"nests deeper than the {MAX_JSON_DEPTH} levels JSON "
                             "from taco-bench has: it is not a file taco-bench wrote")
    return value


def load_json(path: str | Path, what: str, limit: int = JSON_LIMIT) -> Any:
    """The JSON value in the file ``path`` (a ``what``), read and parsed within limits."""
    return parse_json(read_text_limited(path, limit, what), path)
