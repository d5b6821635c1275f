"""The "train" metrics lines: the training episodes' return and success, per task and
overall, at the stage's log_interval, and what a checkpoint keeps of them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from taco_bench.cards.plan import bench_plan
from taco_bench.cards.protocols import Stage
from taco_bench.envs.registration import single_task_id
from taco_bench.logs.lines import OpenHeader
from taco_bench.logs.metrics_file import read_metrics
from taco_bench.logs.scalars import line_scalars
from taco_bench.loop.drive import train_loop
from taco_bench.loop.stage_loop import StageLoop, StageRun
from taco_bench.loop.window import TrainWindow
from taco_bench.methods.registry import get_method
from taco_bench.runner.agents import build_agent, task_spec


def test_the_window_means_returns_and_success_per_task_and_over_its_episodes():
    window = TrainWindow(("reach", "push", "door-open"), 0)
    window.add_episodes([0, 0, 1], np.array([True, False, True]), np.array([10.0, 20.0, 3.0]))
    fields = window.fields(100)
    assert fields["train_return"] == {"reach": 15.0, "push": 3.0, "door-open": None}
    assert fields["train_success"] == {"reach": 0.5, "push": 1.0, "door-open": None}
    assert fields["train_mean_return"] == pytest.approx(11.0)  # 33 / 3 episodes
    assert fields["train_mean_success"] == pytest.approx(2 / 3)
    empty = TrainWindow(("reach",), 0).fields(100)
    assert empty["train_mean_return"] is None and empty["train_mean_success"] is None


def test_a_checkpointed_window_keeps_its_returns():
    window = TrainWindow(("reach", "push"), 40)
    window.add_episodes([1, 0], np.array([False, True]), np.array([0.1 + 0.2, 7.5]))
    back = TrainWindow.from_state(window.tasks, window.state_dict(), torch.device("cpu"))
    window.add_episodes([1], np.array([True]), np.array([1.0]))
    back.add_episodes([1], np.array([True]), np.array([1.0]))
    assert back.fields(80)["train_return"] == window.fields(80)["train_return"]
    # A checkpoint from before returns were summed: its window's returns are unknown
    old = {k: v for k, v in window.state_dict().items() if k != "returns"}
    fields = TrainWindow.from_state(window.tasks, old, torch.device("cpu")).fields(80)
    assert fields["train_return"] == {"reach": None, "push": None}
    assert fields["train_mean_return"] is None and fields["train_success"]["push"] == 0.5


class RecordedLoop(StageLoop):
    """The loop, with the rewards and episode ends its training envs gave it taken down
    beside it: what its train lines must sum."""

    steps: list[tuple[np.ndarray, np.ndarray]]

    def _make_envs(self, autoreset):
        envs = super()._make_envs(autoreset)
        if autoreset.name == "SAME_STEP":  # the training envs, not the evaluation's
            self.steps, step = [], envs.step

            def recorded(actions):
                result = step(actions)
                self.steps.append((np.array(result[1]), result[2] | result[3]))
                return result
            envs.step = recorded
        return envs


def test_train_lines_hold_the_returns_of_the_episodes_since_the_last(tmp_path):
    # 2 sub-envs, episodes of 10 steps: a boundary every 20 env steps, a line every 40
    stage = Stage(total_env_steps=100, num_envs=2, episode_length=10, exploration_env_steps=0,
                  eval_interval=100, eval_episodes_per_task=1, checkpoint_interval=20,
                  log_interval=40)
    card = get_method("random").card()
    plan = bench_plan(stage, card, 0, single_task_id("reach"), ("reach",))
    agent = build_agent(card, task_spec(("reach",)), torch.device("cpu"), plan.seeds.method)
    loop = RecordedLoop(StageRun(plan=plan, agent=agent, run_dir=tmp_path,
                                 device=torch.device("cpu"), vector_mode="sync",
                                 header=OpenHeader({"test": "train lines"})))
    train_loop(loop)
    lines = [line for line in read_metrics(tmp_path / "metrics.jsonl") if line["kind"] == "train"]
    assert [line["env_steps"] for line in lines] == [40, 80, 100]  # and the stage's end
    # Each episode's return from the rewards as the envs gave them, by the line it ends in
    returns: list[list[float]] = [[] for _ in lines]
    running = np.zeros(stage.num_envs)
    for vstep, (reward, done) in enumerate(loop.steps, start=1):
        running += reward
        line = next(i for i, ln in enumerate(lines) if vstep * stage.num_envs <= ln["env_steps"])
        returns[line] += running[done].tolist()
        running[done] = 0.0
    for line, ended in zip(lines, returns):
        assert line["train_return"]["reach"] == pytest.approx(np.mean(ended))
        assert line["train_mean_return"] == pytest.approx(np.mean(ended))
        assert 0 <= line["train_mean_success"] <= 1
    scalars = line_scalars(lines[0])  # what TensorBoard and W&B are handed
    assert scalars["train/train_mean_return"] == lines[0]["train_mean_return"]
    assert scalars["train/train_return/reach"] == lines[0]["train_return"]["reach"]
