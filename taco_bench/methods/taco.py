"""``taco`` and ``taco-online``: PaCo with a non-uniform task distribution P.

TaCo fixes P from prior knowledge: pick-place, peg-insert-side and drawer-open at
twice the others' probability (2/13 each on MT10, 1/13 the rest). TaCo-online
regroups the tasks during training: every ``regroup_interval`` env steps it
clusters the policy's task parameters theta_tau = Phi w_tau with scikit-learn's
DBSCAN into groups G and sets p_tau = 1 / (|G| |g_i|), so every group gets the same
share and tasks share their group's. P drives both which task a sub-env draws at
reset and the per-task counts of every batch.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np
import torch

from taco_bench.cards.schema import CardError, param
from taco_bench.methods.base import Diagnostics
from taco_bench.methods.paco import PaCo, PaCoConfig
from taco_bench.store.checkpoint import State


@dataclass(frozen=True, kw_only=True)
class TaCoConfig(PaCoConfig):
    task_weights: Mapping[str, float] = param(
        factory=lambda: MappingProxyType({"pick-place": 2.0, "peg-insert-side": 2.0,
                                          "drawer-open": 2.0}),
        help="relative probability of a task in P (tasks not listed: 1)")

    def validate(self, source: str) -> None:
        super().validate(source)
        for task, weight in self.task_weights.items():
            if weight <= 0:
                raise CardError(source, f"task_weights.{task}", "weights must be positive")


class TaCo(PaCo):
    """TaCo: PaCo with the paper's fixed non-uniform task distribution."""

    name: ClassVar[str] = "taco"
    Config: ClassVar[type] = TaCoConfig

    def initial_task_probs(self) -> list[float]:
        weights = np.array([self.config.task_weights.get(t, 1.0) for t in self.spec.task_names])
        return (weights / weights.sum()).tolist()


@dataclass(frozen=True, kw_only=True)
class TaCoOnlineConfig(PaCoConfig):
    regroup_interval: int = param(200_000, help="M: env steps between regroupings")
    dbscan_eps: float = param(
        0.5, help="DBSCAN eps, as a fraction of the median distance between the tasks' "
        "theta_tau (scale-free: theta's norm grows during training)")
    dbscan_min_samples: int = param(
        2, help="DBSCAN min_samples; tasks in no cluster form groups of their own")

    def validate(self, source: str) -> None:
        super().validate(source)
        if self.regroup_interval <= 0 or self.dbscan_eps <= 0 or self.dbscan_min_samples < 1:
            raise CardError(source, "regroup_interval", "M, eps and min_samples must be positive")


def group_probabilities(labels: np.ndarray) -> tuple[list[list[int]], np.ndarray]:
    """Groups from DBSCAN labels (noise: one group per task) and p = 1/(|G| |g_i|)."""
    groups: dict[int, list[int]] = {}
    for task, label in enumerate(labels):
        groups.setdefault(int(label) if label >= 0 else -1 - task, []).append(task)
    ordered = sorted(groups.values())
    probs = np.zeros(len(labels))
    for group in ordered:
        probs[group] = 1.0 / (len(ordered) * len(group))
    return ordered, probs


class TaCoOnline(PaCo):
    """TaCo-online: P regrouped during training by DBSCAN on theta_tau."""

    name: ClassVar[str] = "taco-online"
    Config: ClassVar[type] = TaCoOnlineConfig
    # Each seed regroups P on its own, so its batch layout (the number of chunks per
    # task) drifts from the others': seeds of different shapes cannot be one update.
    stackable: ClassVar[bool] = False

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.next_regroup = self.config.regroup_interval

    def task_parameters(self) -> torch.Tensor:
        """[T, n] every task's actor parameters theta_tau = Phi w_tau, flattened."""
        with torch.no_grad():
            parts = []
            for layer in self.actor.layers:
                weight, bias = layer.compose(self.w)
                parts += [weight.flatten(1), bias.flatten(1)]
            return torch.cat(parts, dim=1)

    def regroup(self) -> tuple[list[float], Diagnostics]:
        from sklearn.cluster import DBSCAN

        theta = self.task_parameters().double().cpu()
        distances = torch.cdist(theta, theta).numpy()
        off_diagonal = distances[~np.eye(len(distances), dtype=bool)]
        scale = float(np.median(off_diagonal)) if off_diagonal.size else 1.0
        eps = max(self.config.dbscan_eps * scale, 1e-12)
        labels = DBSCAN(eps=eps, min_samples=self.config.dbscan_min_samples,
                        metric="precomputed").fit_predict(distances)
        groups, probs = group_probabilities(labels)
        names = self.spec.task_names
        record = {"groups": [[names[t] for t in g] for g in groups],
                  "probs": dict(zip(names, probs.tolist())), "eps": eps,
                  "median_distance": scale}
        return probs.tolist(), record

    def propose_task_probs(self, env_steps: int) -> tuple[list[float], dict] | None:
        if self.exploring or self.fixed_phi or env_steps < self.next_regroup:
            return None
        while self.next_regroup <= env_steps:
            self.next_regroup += self.config.regroup_interval
        return self.regroup()

    def state_dict(self) -> State:
        return {**super().state_dict(), "next_regroup": self.next_regroup}

    def load_state_dict(self, state: State) -> None:
        super().load_state_dict(state)
        self.next_regroup = state["next_regroup"]
