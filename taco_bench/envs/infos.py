"""Merging and reordering the info dicts of vector-env shards (gymnasium's vector form:
each key an array over sub-envs, with a ``_key`` mask of the sub-envs that set it)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

_FINAL_KEYS = frozenset({"final_obs", "final_info", "_final_obs", "_final_info"})


def permute_info(info: dict, index: np.ndarray, final_index: np.ndarray) -> dict:
    """``info`` with every per-env array taken at ``index``; the entries about the
    episodes that just ended (SAME_STEP's ``final_*``) at ``final_index``."""
    permuted: dict[str, Any] = {}  # a gymnasium info: open by its API
    for key, value in info.items():
        at = final_index if key in _FINAL_KEYS else index
        permuted[key] = permute_info(value, at, at) if isinstance(value, dict) else value[at]
    return permuted


def merge_infos(parts: Sequence[dict], sizes: Sequence[int]) -> dict:
    """Concatenate shard info dicts (each in vector-info form, with ``_key`` masks)."""
    keys = []
    for part in parts:
        keys += [k for k in part if not k.startswith("_") and k not in keys]
    merged: dict[str, Any] = {}  # a gymnasium info: open by its API
    for key in keys:
        values = [part.get(key) for part in parts]
        if any(isinstance(v, dict) for v in values):
            merged[key] = merge_infos([v if isinstance(v, dict) else {} for v in values], sizes)
        elif all(v is not None for v in values):
            merged[key] = np.concatenate(values)
        else:  # a key some shards lack this step (e.g. final_obs): fill their rows
            total, offsets = sum(sizes), np.concatenate([[0], np.cumsum(sizes)])
            template = next(v for v in values if v is not None)
            if template.dtype == object:
                array = np.full(total, None, dtype=object)
            else:
                array = np.zeros((total, *template.shape[1:]), dtype=template.dtype)
            for i, value in enumerate(values):
                if value is not None:
                    array[offsets[i] : offsets[i + 1]] = value
            merged[key] = array
        merged["_" + key] = np.concatenate([
            part.get("_" + key, np.zeros(size, dtype=bool)) for part, size in zip(parts, sizes)
        ])
    return merged
