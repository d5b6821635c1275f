"""``evaluate --video``: each task's first episode of a stage's final evaluation as an
MP4, the same episode the evaluation scored; and its one-line refusals."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
import torch

from taco_bench.cards.plan import bench_plan
from taco_bench.cards.protocols import Stage
from taco_bench.envs.registration import single_task_id
from taco_bench.evaluate import main as evaluate_main
from taco_bench.logs.lines import OpenHeader
from taco_bench.loop.drive import train_stage
from taco_bench.loop.stage_loop import StageRun
from taco_bench.loop.video import (
    VideoError,
    check_video,
    first_episodes,
    record_videos,
    recording_envs,
)
from taco_bench.methods.random_agent import RandomConfig, RandomMethod
from taco_bench.methods.registry import get_method
from taco_bench.runner.agents import task_spec


@pytest.fixture
def video_works(monkeypatch):
    """Skip where MP4s cannot be made here (no imageio-ffmpeg, no offscreen OpenGL);
    MUJOCO_GL as check_video sets it, undone after the test."""
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL") or "egl")
    try:
        check_video()
    except VideoError as err:
        pytest.skip(str(err))


def test_the_filmed_episodes_are_each_tasks_first_in_the_evaluation_waves():
    goals = np.arange(6).reshape(3, 2)  # 3 tasks, 2 episodes each, waves of 4 sub-envs
    assert first_episodes(goals, 4) == {0: [(0, 0), (2, 1)], 4: [(0, 2)]}


def test_video_without_its_writer_is_refused_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # its import fails
    args = ["--method", "random", "--protocol", "mtrl", "--budget", "smoke",
            "--out", str(tmp_path / "runs"), "--video", str(tmp_path / "videos")]
    assert evaluate_main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'taco-bench[video]'" in err
    assert not (tmp_path / "runs").exists()  # refused before any run starts


def test_an_unknown_mujoco_gl_is_refused(monkeypatch):
    pytest.importorskip("imageio_ffmpeg")
    monkeypatch.setenv("MUJOCO_GL", "nope")
    with pytest.raises(VideoError, match="MUJOCO_GL=nope is not one MuJoCo renders"):
        check_video()


def test_sub_envs_filmed_side_by_side_draw_their_own_scenes(tmp_path, video_works):
    """Two sub-envs of a wave filmed at once each draw their own scene: each drew with
    the GL context made last, the other's, so a frame after the first was garbled."""
    import imageio.v2 as imageio

    tasks = ("reach", "door-open")
    stage = Stage(total_env_steps=2, num_envs=2, episode_length=1, exploration_env_steps=0,
                  eval_interval=2, eval_episodes_per_task=1, checkpoint_interval=2)
    kwargs = {"tasks": list(tasks), "task_indices": [0, 1], "num_tasks": 2}
    envs = recording_envs("TaCoBench/MT10-v0", stage, kwargs, goal_seed=0)
    try:
        assert record_videos(lambda obs, ids: np.tanh(3.0 * obs[:, :4]), envs, tasks,
                             np.array([[3], [5]]), tmp_path) == []
    finally:
        envs.close()
    for task in tasks:  # a step moves the arm a little (56 in 255 apart when garbled)
        first, second = imageio.mimread(tmp_path / f"{task}.mp4")
        assert np.abs(second.astype(int) - first).mean() < 3


class StillArm(RandomMethod):
    """A policy that needs no training and acts deterministically, as a trained one does
    at evaluation: what a filmed episode must repeat exactly."""

    def act(self, obs: torch.Tensor, task_ids: torch.Tensor, deterministic: bool):
        return torch.tanh(3.0 * obs[:, :4])


def test_a_stage_films_its_final_evaluation(tmp_path, capsys, video_works):
    import imageio.v2 as imageio

    stage = Stage(total_env_steps=3, num_envs=1, episode_length=3, exploration_env_steps=0,
                  eval_interval=3, eval_episodes_per_task=1, checkpoint_interval=3)
    agent = StillArm(RandomConfig(), task_spec(("reach",)), torch.device("cpu"), 0)
    plan = bench_plan(stage, get_method("random").card(), 0, single_task_id("reach"),
                      ("reach",))
    run = StageRun(plan=plan, agent=agent, run_dir=tmp_path / "run",
                   device=torch.device("cpu"), vector_mode="sync",
                   header=OpenHeader({"test": "video"}),
                   video_dir=tmp_path / "videos")
    train_stage(run)
    out = capsys.readouterr()
    assert "videos of its final evaluation" in out.out
    assert "note:" not in out.err  # the filmed episode's return is the evaluated one's
    frames = imageio.mimread(tmp_path / "videos" / "reach.mp4")
    assert len(frames) == stage.episode_length + 1  # the reset, then every step
    assert frames[0].shape == (480, 480, 3) and np.ptp(frames[0]) > 50  # a scene, not blank
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == ["reach.mp4"]
