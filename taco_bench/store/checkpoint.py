"""Checkpoint files: atomic, checksummed, and loaded without unpickling code.

A checkpoint is one file: a header line ``taco-bench-checkpoint 1 <sha256>`` and
then a ``torch.save`` payload holding tensors and plain Python only, read back with
``torch.load(weights_only=True)``. The checksum catches what torch's zip reader
does not (a flipped byte inside a tensor loads silently otherwise). Writes go to a
temporary file in the same folder and are renamed over the old one, so a run
killed mid-write keeps its previous checkpoint intact.
"""

from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path
from typing import Any

from taco_bench.store.atomic import atomic_write_bytes
from taco_bench.store.reading import CHECKPOINT_LIMIT, InputFileError, read_bytes_limited

# A state as torch keeps it: tensors and plain values under its owner's names (a
# method's state_dict(), a checkpoint's whole). Open by nature: each owner has its own.
State = dict[str, Any]

MAGIC = b"taco-bench-checkpoint"
FORMAT_VERSION = 1


# torch is imported where a checkpoint is written or read, not with this module: the
# command-line tools name CheckpointError and answer --help without loading torch.


class CheckpointError(RuntimeError):
    """A checkpoint is missing, truncated, corrupt or from another format."""


def _compact(value: Any) -> Any:
    """``value`` with every tensor that is a view into a larger storage replaced by a
    copy of its own elements: torch.save writes a view's whole storage, so a state
    holding ``buffer[:n]`` of a part-filled 1e6-row replay would carry every empty row.
    Tensors that own their storage are passed through as they are, without a copy."""
    import torch

    if isinstance(value, torch.Tensor):
        if value.untyped_storage().nbytes() > value.numel() * value.element_size():
            return value.clone()
        return value
    if isinstance(value, dict):
        return {key: _compact(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_compact(item) for item in value)
    return value


def save_checkpoint(path: Path, state: State) -> None:
    import torch

    buffer = io.BytesIO()
    torch.save(_compact(state), buffer)
    payload = buffer.getvalue()
    digest = hashlib.sha256(payload).hexdigest().encode()
    header = MAGIC + b" %d " % FORMAT_VERSION + digest + b"\n"
    atomic_write_bytes(Path(path), header + payload)


def load_checkpoint(path: Path) -> State:
    path = Path(path)
    hint = ("it was left untouched; restore it from a copy, or start a fresh run in a new "
            "--out folder")
    try:
        data = read_bytes_limited(path, CHECKPOINT_LIMIT, "checkpoint")
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint at {path}") from None
    except InputFileError as err:  # /dev/zero, a FIFO, a file no run can have written
        raise CheckpointError(str(err)) from None
    header, newline, payload = data.partition(b"\n")
    parts = header.split(b" ")
    if not newline or len(parts) != 3 or parts[0] != MAGIC:
        raise CheckpointError(f"{path} is not a taco-bench checkpoint (bad header); {hint}")
    if parts[1] != str(FORMAT_VERSION).encode():
        raise CheckpointError(f"{path} has checkpoint format {parts[1].decode()}, this "
                              f"taco-bench reads format {FORMAT_VERSION}")
    if hashlib.sha256(payload).hexdigest().encode() != parts[2]:
        raise CheckpointError(f"{path} is truncated or corrupt (checksum mismatch); {hint}")
    import torch

    try:
        return torch.load(io.BytesIO(payload), weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as err:
        # Not torch's advice to load it with weights_only=False: that would run the
        # code a pickled object brings, and taco-bench never writes one.
        raise CheckpointError(
            f"{path} could not be read: it holds a Python object that is not a tensor or "
            f"plain data ({str(err).splitlines()[-1].strip()}), which taco-bench never "
            f"writes, and it was refused without running it; {hint}") from None
    except Exception as err:
        raise CheckpointError(f"{path} could not be read ({err}); {hint}") from err
