"""The sizes a bench measures at: the protocol's own, or ``--quick``.

``FULL`` is what the figures in docs/EVIDENCE.md were measured at (MT10's batch 1280
and width 400, enough rounds for stable medians). ``QUICK`` runs every bench's real
code path in seconds on two cores, so that CI runs each bench once (tests/test_bench.py)
and a broken bench fails it; its figures mean nothing and are never written where a
real measurement is kept (``bench accel``'s speed file).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BenchSize:
    name: str
    batch_size: int  # an update's batch, over MT10's 10 tasks
    width: int  # hidden width, at each card's own depth
    rounds: int  # timed rounds (medians); 'env' times 4 x rounds
    env_steps: int  # single-env steps a round ('env')
    update_calls: int  # updates a timed round
    vector_steps: int  # vector steps timed ('accel': the lockstep step of S x 10 envs)
    act_calls: int  # act and store calls timed ('accel', 'collect')
    collect_steps: int  # 'collect': vector steps of collection, and of a whole loop
    loop_steps: int
    stacks: str  # 'accel': stack sizes
    real_steps: int  # 'accel': env steps a seed of its short real run
    real_stack: int  # 'accel': seeds stacked in it
    learn_steps: int  # 'learn', 'learn-mtrl': env steps a run
    goals: int  # 'eval-learned': goals per task
    # 'learn-mtrl', 'eval-learned', 'accel''s real run: --set items for the run
    settings: tuple[str, ...] = ()
    # 'env', 'collect', 'accel': every env worker builds all ten task envs before the
    # clock starts (a measurement's); off, each builds the tasks it meets (a check's:
    # a MuJoCo model costs ~0.2 s to build, and the quick benches start ~10 workers)
    prebuild: bool = True
    # 'accel', 'accel-ratios': the networks' hidden sizes (None: ``width`` at each card's
    # depth). Quick: the smoke budget's, so that the update it compiles is the graph the
    # tests compile (tests/test_accelerator.py), found in torch's on-disk cache.
    hidden_sizes: tuple[int, ...] | None = None
    # 'update', 'cost': the side of the square float32 matmul that measures this machine's
    # peak (2048: 17 GFLOP, long enough to leave the caches and the threads' start-up)
    peak_matmul_size: int = 2048

    @property
    def exploration_env_steps(self) -> int:
        """'learn': the SAC core's exploration (1500 env steps, or a tenth of the run)."""
        return min(1500, self.learn_steps // 10)


FULL = BenchSize(name="full", batch_size=1280, width=400, rounds=5, env_steps=1500,
                 update_calls=10, vector_steps=300, act_calls=200, collect_steps=800,
                 loop_steps=300, stacks="1,10", real_steps=60_000, real_stack=10,
                 learn_steps=50_000,
                 goals=50)
QUICK = BenchSize(name="quick", batch_size=40, width=32, rounds=1, env_steps=150,
                  update_calls=2, vector_steps=10, act_calls=10, collect_steps=20,
                  loop_steps=20, stacks="1,2", real_steps=200, real_stack=1, learn_steps=400,
                  goals=1,
                  prebuild=False, hidden_sizes=(32, 32), peak_matmul_size=128,
                  settings=("num_envs=2", "batch_size=40", "hidden_sizes=[32, 32]",
                            "exploration_env_steps=40", "episode_length=20",
                            "checkpoint_interval=200", "eval_episodes_per_task=1",
                            "replay_capacity=2000"))
