"""The method contract for a method written in JAX: arrays across, state into checkpoints.

The contract speaks torch (``Batch`` fields, ``act``'s arguments and result, the
checkpoint's tensors), so that the runner has one type to move and save. A method in
another framework keeps that framework inside itself and crosses the boundary here:

* **Arrays, without copies** (DLPack). :func:`to_jax` hands a torch tensor to JAX and
  :func:`to_torch` a JAX array back; on the CPU (and on one GPU where both frameworks
  have it) the two share one buffer, nothing is copied. JAX takes an array as
  immutable, so a tensor handed over must not be written while JAX holds it: the
  replay's batches are fresh tensors each update, the envs' observations are read
  before the next step, so both hold. Integer tensors cross as int32 (JAX runs 32-bit
  unless ``jax_enable_x64`` is set): that is a copy of a few task indices.
* **State, in the checkpoint format every method has** (:func:`tree_to_tensors`,
  :func:`tensors_to_tree`). A pytree (parameters, optax state, PRNG keys) is flattened
  into ``{key path: torch tensor}``, the key path being :func:`jax.tree_util.keystr`
  of the leaf's path (``.actor.layers[0].weight``, ``.critic_opt[0].mu.layers[0].bias``),
  so the checkpoint loads with ``torch.load(weights_only=True)``, is written atomically
  and is checksummed like a torch method's. A reload rebuilds the tree from a
  *template*: the same tree as a freshly built agent has it (its structure follows
  from the method's config and task spec), each leaf replaced by the tensor saved
  under its key path, checked for shape and cast back to the template leaf's dtype.
  Every key path must be there and no other: a checkpoint of another network is
  refused, naming the keys that differ, rather than loaded into the wrong leaves.

JAX is imported by the functions that need it, never with this module, so that the
torch side of the suite does not need JAX installed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

# torch's uint32 is a storage type with few operations; a PRNG key (uint32 in JAX) is
# saved widened to int64, which holds every uint32 exactly, and narrowed on the reload.
_WIDENED = {np.dtype(np.uint32): torch.int64}


def to_jax(tensor: torch.Tensor) -> Any:
    """``tensor`` as a JAX array sharing its buffer (DLPack). A strided view is made
    compact first (JAX takes compact layouts only: that one is a copy); a long tensor
    arrives as int32."""
    import jax

    if tensor.dtype == torch.long:
        tensor = tensor.to(torch.int32)
    return jax.dlpack.from_dlpack(tensor.contiguous())


def to_torch(array: Any) -> torch.Tensor:
    """A JAX array as a torch tensor sharing its buffer (DLPack; it waits for the
    computation that makes the array, so the tensor is never read early)."""
    return torch.from_dlpack(array)


def jax_device(device: torch.device) -> Any:
    """The JAX device of a torch device (the CPU, or the GPU of the same index): where a
    method's state lives, so that it and the arrays DLPack hands over are on one device.
    State placed there explicitly is *committed*, as the arrays from DLPack are; a jitted
    function compiled for uncommitted arguments would be compiled again for committed
    ones."""
    import jax

    if device.type == "cpu":
        return jax.devices("cpu")[0]
    return jax.devices(device.type if device.type != "cuda" else "gpu")[device.index or 0]


def tree_to_tensors(tree: Any) -> dict[str, torch.Tensor]:
    """Every array leaf of ``tree`` as ``{keystr(path): tensor}``, each a CPU tensor that
    owns its memory (a copy: the checkpoint must not alias buffers JAX may reuse)."""
    import jax

    tensors = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        host = np.asarray(jax.device_get(leaf))
        tensor = torch.from_numpy(np.array(host, copy=True))
        if host.dtype in _WIDENED:
            tensor = tensor.to(_WIDENED[host.dtype])
        tensors[jax.tree_util.keystr(path)] = tensor
    return tensors


def tensors_to_tree(tensors: Mapping[str, torch.Tensor], template: Any, what: str) -> Any:
    """The tree ``template`` with each leaf read from ``tensors[keystr(path)]``, of the
    template leaf's shape and dtype. ``what`` names the state in an error."""
    import jax
    import jax.numpy as jnp

    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    wanted = [jax.tree_util.keystr(path) for path, _ in leaves]
    missing = sorted(set(wanted) - set(tensors))
    extra = sorted(set(tensors) - set(wanted))
    if missing or extra:
        raise ValueError(f"{what} does not fit this agent's tree: missing "
                         f"{missing or 'none'}, unknown {extra or 'none'}")
    rebuilt = []
    for key, (_, like) in zip(wanted, leaves):
        value = tensors[key].detach().cpu().numpy()
        if value.shape != tuple(like.shape):
            raise ValueError(f"{what}: {key} has shape {tuple(value.shape)}, this agent's "
                             f"has {tuple(like.shape)}")
        rebuilt.append(jnp.asarray(value.astype(like.dtype)))
    return jax.tree_util.tree_unflatten(treedef, rebuilt)


def batch_to_jax(batch: Any) -> dict[str, Any]:  # field -> a JAX array (jax is optional)
    """A task-grouped :class:`~taco_bench.methods.base.Batch` as ``{field: JAX array}``
    (a pytree a jitted update takes), each field crossing as :func:`to_jax` does."""
    import dataclasses

    return {field.name: to_jax(getattr(batch, field.name))
            for field in dataclasses.fields(batch)}
