"""Reading back what W&B holds of a run: the history rows of its local ``.wandb`` files.

W&B writes every run, offline or online, to a local transaction log
(``<dir>/wandb/*-<id>/run-<id>.wandb``): a 7-byte header (``:W&B``, magic 0xBEE1,
version 0) and then LevelDB's log format, 32 KiB blocks of records each with a
7-byte head (CRC32, length, type: full, first, middle, last) holding one protobuf
``Record``. A killed process leaves a log cut anywhere: the reader stops at the
first record that is not whole.

The W&B sink (logs/sinks.py) reads these at a resume to learn which metrics lines
W&B really got (a row is written once the next one is logged), and the tests read
them to check the history is exactly the metrics file.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

FILE_HEADER = b":W&B" + struct.pack("<HB", 0xBEE1, 0)
BLOCK = 32 * 1024
RECORD_HEAD = 7  # crc32 (4), length (2), type (1)
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def _payloads(data: bytes) -> Iterator[bytes]:
    if not data.startswith(FILE_HEADER):
        raise ValueError("not a W&B transaction log (no :W&B header)")
    pos, pieces = len(FILE_HEADER), []
    while True:
        room = BLOCK - pos % BLOCK
        if room < RECORD_HEAD:  # the block's tail is padding
            pos += room
            continue
        if pos + RECORD_HEAD > len(data):
            return
        _crc, length, kind = struct.unpack_from("<IHB", data, pos)
        start, end = pos + RECORD_HEAD, pos + RECORD_HEAD + length
        if kind not in (FULL, FIRST, MIDDLE, LAST) or end > len(data) or length > room:
            return  # cut short by a kill, or zeros past the end of what was written
        if kind == FULL:
            yield data[start:end]
        elif kind == FIRST:
            pieces = [data[start:end]]
        elif kind == MIDDLE:
            pieces.append(data[start:end])
        else:
            pieces.append(data[start:end])
            yield b"".join(pieces)
            pieces = []
        pos = end


def history_rows(path: Path) -> list[dict[str, Any]]:  # W&B's own rows, as it wrote them
    """The history rows of one ``.wandb`` file, each ``{key: value, "_step": n}``."""
    from wandb.proto import wandb_internal_pb2

    from taco_bench.store.reading import METRICS_LIMIT, read_bytes_limited

    rows = []  # W&B's log of a stage holds what its metrics.jsonl does: the same limit
    for payload in _payloads(read_bytes_limited(path, METRICS_LIMIT, "W&B log")):
        record = wandb_internal_pb2.Record()
        try:
            record.ParseFromString(payload)
        except Exception:  # a damaged record: nothing after it is trusted either
            break
        if record.WhichOneof("record_type") != "history":
            continue
        row = {}
        for item in record.history.item:
            key = "/".join(item.nested_key) if item.nested_key else item.key
            row[key] = json.loads(item.value_json)
        rows.append(row)
    return rows


def run_logs(wandb_dir: Path, run_id: str) -> list[Path]:
    """Every local log of run ``run_id`` under a ``wandb/`` folder, oldest first (their
    folders are named ``offline-run-<date>_<time>-<id>`` or ``run-<date>_<time>-<id>``)."""
    logs = Path(wandb_dir).glob(f"*run-*-{run_id}/run-{run_id}.wandb")
    return sorted(logs, key=lambda p: p.parent.name.split("run-", 1)[1])


def logged_steps(wandb_dir: Path, run_id: str) -> int:
    """How many steps (``_step`` 0, 1, ...) W&B holds of the run: one past the last."""
    last = -1
    for log in run_logs(wandb_dir, run_id):
        for row in history_rows(log):
            last = max(last, int(row.get("_step", -1)))
    return last + 1
