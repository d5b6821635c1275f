"""``film``: SAC+FiLM, the SAC core whose actor and critics are FiLM-conditioned MLPs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from torch import nn

from taco_bench.cards.schema import CardError, param
from taco_bench.methods.sac import SACAgent, SACConfig
from taco_bench.nn.film import FiLMMLP
from taco_bench.nn.layers import xavier_zero_bias_


@dataclass(frozen=True, kw_only=True)
class FiLMConfig(SACConfig):
    """SAC's hyper-parameters and the size of the task embedding FiLM reads."""

    task_embedding_dim: int = param(50, help="size of the learned task embedding e_tau")

    def validate(self, source: str) -> None:
        super().validate(source)
        if self.task_embedding_dim < 1:
            raise CardError(source, "task_embedding_dim", "must be >= 1")


class FiLMSAC(SACAgent):
    """SAC+FiLM: every hidden layer of actor and critics scaled and shifted per task."""

    name: ClassVar[str] = "film"
    Config: ClassVar[type] = FiLMConfig
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl"})

    def make_network(self, in_dim: int, out_dim: int, name: str) -> nn.Module:
        return FiLMMLP(in_dim, self.config.hidden_sizes, out_dim, self.spec.num_tasks,
                       self.config.task_embedding_dim)

    def reinitialise_networks(self) -> None:
        """``init_scheme = "xavier_uniform_zero_bias"``: each network's MLP layers as mtrl
        starts every nn.Linear (mtrl/agent/utils.py:67-71, weight_init), its FiLM
        generators left at zero and its task embedding at nn.Embedding's N(0, 1), FiLM's
        own start (a fresh network is the plain MLP; mtrl's FiLM encoder has no such
        generators to follow: see the card's differences); then the targets copied."""
        for network in (self.actor, *self.critics):
            xavier_zero_bias_(network.layers)
        self.targets.load_state_dict(self.critics.state_dict())
