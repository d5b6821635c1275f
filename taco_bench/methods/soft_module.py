"""``soft-module``: Soft Modularization (Yang et al. 2020) on the SAC core.

Actor and critics are soft-modular networks (``nn/soft_module.py``). As in the
official code, each task's actor and critic losses are weighted by
``T * softmax(-log alpha)[task]`` (the temperatures detached): a task whose
temperature is still high, one that has learned little, weighs less. The losses this
agent reports are those weighted ones, the quantities it minimises and the code logs
(RchalYang/Soft-Module torchrl/algo/off_policy/mt_sac.py:170-173,198-199,238-240).

The card's ``init_scheme = "soft_module_torchrl"`` starts the networks as the code's
``torchrl/networks`` does (:func:`torchrl_init_`), and ``update_order =
"temperature_first"`` steps the temperatures first, as its ``MTSAC.update`` does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
from torch import nn

from taco_bench.cards.schema import CardError, param
from taco_bench.methods.base import Batch
from taco_bench.methods.sac import SACAgent, SACConfig
from taco_bench.methods.stacking import ACTOR_PHASE, CRITIC_PHASE
from taco_bench.nn.layers import INIT_SCHEMES
from taco_bench.nn.soft_module import SoftModularNet

TORCHRL_INIT = "soft_module_torchrl"
TORCHRL_BIAS = 0.1  # torchrl/networks/init.py:19-20 _constant_bias_init
TORCHRL_LAST = 3e-3  # torchrl/networks/init.py:16-17 _uniform_init


@dataclass(frozen=True, kw_only=True)
class SoftModuleConfig(SACConfig):
    """SAC's hyper-parameters (``hidden_sizes``: the base network) and the modules'."""

    init_schemes: ClassVar[tuple[str, ...]] = (*INIT_SCHEMES, TORCHRL_INIT)
    num_layers: int = param(2, help="L, layers of modules")
    num_modules: int = param(2, help="m, modules per layer")
    module_width: int = param(256, help="width of each module")
    gating_width: int = param(256, help="width of the routing network's layers")
    gating_layers: int = param(2, help="layers of the routing network before the routings")
    reweight_by_temperature: bool = param(
        True, help="weigh each task's actor and critic losses by T softmax(-log alpha)")

    def validate(self, source: str) -> None:
        super().validate(source)
        if self.num_layers < 2:
            raise CardError(source, "num_layers", "must be >= 2 (one routing between layers)")
        for name in ("num_modules", "module_width", "gating_width"):
            if getattr(self, name) < 1:
                raise CardError(source, name, "must be >= 1")
        if self.gating_layers < 0:
            raise CardError(source, "gating_layers", "must be >= 0")
        if not self.hidden_sizes:
            raise CardError(source, "hidden_sizes", "the base network needs a layer")


def temperature_weights(log_alpha: torch.Tensor) -> torch.Tensor:
    """``[T]``: T softmax(-log alpha), the official code's per-task loss weights (mean 1)."""
    return log_alpha.numel() * torch.softmax(-log_alpha.detach(), dim=0)


@torch.no_grad()
def torchrl_init_(net: SoftModularNet) -> None:
    """``net`` started as RchalYang/Soft-Module's ``ModularGatedCascadeCondNet`` starts
    (torchrl/networks/nets.py:76-77,83-168; base.py:53-67; init.py:4-33): every hidden
    layer (the base, the task embedding, the routing network, the routing conditions,
    each module) by ``basic_init``, weights uniform within sqrt(1 / size[0]) and biases
    0.1; the output layer and the routing logits by ``uniform_init``, weights and biases
    uniform within 3e-3. ``_fanin_init`` reads ``size[0]`` of a torch ``[out, in]``
    weight, so its "fan-in" is the layer's output width; for our modules' ``[m, in, out]``
    weights that is their last dimension."""

    def basic(weight: torch.Tensor, bias: torch.Tensor, out_width: int) -> None:
        bound = math.sqrt(1.0 / out_width)
        weight.uniform_(-bound, bound)
        bias.fill_(TORCHRL_BIAS)

    hidden = [layer for group in (net.base, [net.task_embedding], net.gating,
                                  net.route_conditions)
              for layer in group if isinstance(layer, nn.Linear)]
    for layer in hidden:
        basic(layer.weight, layer.bias, layer.weight.shape[0])
    for weight, bias in zip(net.module_weights, net.module_biases):
        for module in range(weight.shape[0]):  # each module a layer of its own
            basic(weight[module], bias[module], weight.shape[-1])
    for layer in (net.route_first, *net.route_next, net.route_last, net.head):
        layer.weight.uniform_(-TORCHRL_LAST, TORCHRL_LAST)
        layer.bias.uniform_(-TORCHRL_LAST, TORCHRL_LAST)


class SoftModule(SACAgent):
    """Soft Modularization: routed modules in actor and critics, temperature reweighting."""

    name: ClassVar[str] = "soft-module"
    Config: ClassVar[type] = SoftModuleConfig
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl"})
    # the reweighting reads the temperatures as the pass that computes the losses sees
    # them: defined for an update that steps the temperatures first, as the code does
    ORDERS_WITH_OWN_HOOKS: ClassVar[tuple[str, ...]] = ("temperature_first",)

    def make_network(self, in_dim: int, out_dim: int, name: str) -> nn.Module:
        cfg = self.config
        return SoftModularNet(in_dim, out_dim, self.spec.num_tasks, cfg.hidden_sizes,
                              cfg.num_layers, cfg.num_modules, cfg.module_width,
                              cfg.gating_width, cfg.gating_layers)

    def reinitialise_networks(self) -> None:
        if self.config.init_scheme != TORCHRL_INIT:
            return super().reinitialise_networks()
        for net in (self.actor, *self.critics):
            torchrl_init_(net)
        # the targets are deep copies of the critics (twin_sac_q.py:35-36)
        self.targets.load_state_dict(self.critics.state_dict())

    def objective(self, batch: Batch, noise: torch.Tensor,
                  parts: tuple[str, ...] = (*CRITIC_PHASE, *ACTOR_PHASE)
                  ) -> tuple[torch.Tensor, dict[str, torch.Tensor], torch.Tensor]:
        if not self.config.reweight_by_temperature:
            return super().objective(batch, noise, parts)
        losses = self.losses(batch, noise, parts)
        weights = self.chunk_weights(batch, losses)
        # the temperatures as this pass reads them (after their step, where they step
        # first: mt_sac.py:113-124)
        reweight = temperature_weights(self.log_alpha)[batch.chunk_task]
        for name in ("critic", "actor"):
            if name in losses:
                losses[name] = losses[name] * reweight
        total = sum((losses[name] for name in self.trained_losses() if name in losses),
                    torch.zeros_like(weights))
        return (weights * total).sum() / weights.numel(), losses, weights
