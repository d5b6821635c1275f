"""One run seed determines everything: every stream is derived from it here."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_SEED = 2**32 - 1  # Meta-World seeds numpy's legacy global RNG with the run seed


class SeedError(ValueError):
    """A seed outside what every component of a run can be seeded with."""


def check_seed(seed: int) -> None:
    if not 0 <= seed <= MAX_SEED:
        raise SeedError(f"seed {seed} is out of range: seeds are integers from 0 to {MAX_SEED} "
                        "(Meta-World's goals are drawn from numpy's 32-bit seeded RNG)")


@dataclass(frozen=True)
class RunSeeds:
    goal_seed: int  # Meta-World's benchmark seed: picks each task's 50 goals
    env_seeds: tuple[int, ...]  # one per training sub-env: distinct reset streams
    eval_goals: int  # which distinct goals the evaluations use
    method: int  # network initialisation and the method's own sampling
    replay: int  # replay-buffer sampling
    explore: int  # uniform random actions of the exploration stage


def derive_seeds(seed: int, num_envs: int) -> RunSeeds:
    """Independent streams from ``seed`` via numpy's SeedSequence (no overlap between
    runs, unlike ``seed + i``: seed 0's second env would be seed 1's first)."""
    if seed < 0:
        raise ValueError(f"seeds are non-negative integers, got {seed}")
    env, eval_goals, method, replay, explore = np.random.SeedSequence(seed).spawn(5)
    return RunSeeds(
        goal_seed=seed,
        env_seeds=tuple(int(s) for s in env.generate_state(num_envs)),
        eval_goals=int(eval_goals.generate_state(1)[0]),
        method=int(method.generate_state(1)[0]),
        replay=int(replay.generate_state(1)[0]),
        explore=int(explore.generate_state(1)[0]),
    )


def sampling_seed(method_seed: int) -> int:
    """The seed of a method's own sampling (SAC's reparameterised noise, PaCo's reset
    mixes, PCGrad's orders), from the seed it is built with (:attr:`RunSeeds.method`,
    which seeds its initialisation): a SeedSequence child, so that no run's sampling
    is another's initialisation, as ``method_seed + 1`` was for the next method seed."""
    return int(np.random.SeedSequence(method_seed).spawn(1)[0].generate_state(1)[0])
