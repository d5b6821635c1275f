"""``moore``: MOORE (Hendawi et al. 2024), a mixture of orthogonal experts, on the SAC
core: actor and critics are ``nn/moore.py`` networks (k experts made orthonormal per
sample by Gram-Schmidt, combined by the task's weights, one output head per task).

``init_scheme = "moore"`` starts them as MOORE's own code does
(AhmedMagdyHendawy/MOORE moore/utils/networks_sac.py, mixture_layers.py), checked in law
against its draw by ``tests/test_golden_moore.py``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from torch import nn

from taco_bench.cards.schema import CardError, param
from taco_bench.methods.sac import SACAgent, SACConfig
from taco_bench.nn.moore import OrthogonalExperts


@dataclass(frozen=True, kw_only=True)
class MOOREConfig(SACConfig):
    """SAC's hyper-parameters (``hidden_sizes``: each expert's layers) and k."""

    num_experts: int = param(4, help="k, the experts (at most the representation's width)")
    init_schemes: ClassVar[tuple[str, ...]] = ("torch_default", "moore")
    init_scheme: str = param(
        "torch_default", unhashed_default=True,
        help="how every layer of the agent starts: 'torch_default', torch.nn.Linear's (weights "
        "and biases uniform within 1/sqrt(fan_in)), or 'moore', MOORE's code's: each expert's "
        "layers torch.nn.Linear's (mixture_layers.py:84-90 resets every copy), the task-weight "
        "layer's and each head's weights Xavier-uniform with gain 1, the heads' biases "
        "torch.nn.Linear's (networks_sac.py:198-200,257-259)")

    def validate(self, source: str) -> None:
        super().validate(source)
        if not 1 <= self.num_experts <= min(self.hidden_sizes or (0,)):
            raise CardError(source, "num_experts", "must be between 1 and the experts' last "
                            "width (k orthonormal vectors need k dimensions)")


class MOORE(SACAgent):
    """MOORE: k experts, orthonormalised per sample, mixed per task, multi-head output."""

    name: ClassVar[str] = "moore"
    Config: ClassVar[type] = MOOREConfig
    protocol_kinds: ClassVar[frozenset[str]] = frozenset({"mtrl"})

    def make_network(self, in_dim: int, out_dim: int, name: str) -> nn.Module:
        return OrthogonalExperts(in_dim, out_dim, self.spec.num_tasks, self.config.hidden_sizes,
                                 self.config.num_experts)

    def reinitialise_networks(self) -> None:
        """``init_scheme = "moore"``: the experts keep torch.nn.Linear's draw (MOORE's
        ParallelLayer resets each copy's layers so, over the Xavier init its networks
        give them: mixture_layers.py:84-90, networks_sac.py:220-222); the task-weight
        layer and each task's head weight are drawn Xavier-uniform with gain 1
        (networks_sac.py:198-200, 257-259; our ``[in, out]`` head draws what nn.Linear's
        ``[out, in]`` does, the bound being symmetric in the fans), the heads' biases
        keep nn.Linear's draw (the code re-draws only the weight). Then the targets are
        copied from the critics, as MushroomRL's ``_init_target`` does (MOORE sac.py:364)."""
        for net in (self.actor, *self.critics):
            nn.init.xavier_uniform_(net.task_weights.weight)
            for head in net.heads.weight.data:
                nn.init.xavier_uniform_(head)
        self.targets.load_state_dict(self.critics.state_dict())
