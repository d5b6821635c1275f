"""``evaluate --video DIR``: an MP4 per task of the policy at the final evaluation.

As SB3's ``VecVideoRecorder`` and CleanRL's ``--capture-video`` record episodes of
the agent, a stage records the first evaluation episode of each of its tasks at its
final evaluation, to ``DIR/<its place in --out>/<task>.mp4``. The episodes are run
again after that evaluation, in envs of the same width that render (``rgb_array``):
the evaluation's waves (same goals, same batches, the deterministic policy), so the
video shows the evaluated episode, and its return is checked against the one the
evaluation scored (a note says where they differ). The run's numbers are untouched:
the recording envs are its own, and nothing of them enters the metrics or the record.

MuJoCo renders offscreen through ``MUJOCO_GL`` (``egl`` unless it says otherwise;
``osmesa`` where there is no EGL); imageio-ffmpeg writes the MP4s (the ``video``
extra). Both are checked before any run starts (:func:`check_video`), so a missing
piece fails the command at once, not at the end of a long run.
"""

from __future__ import annotations

import importlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the envs and Meta-World load when a video is made, not with the CLI
    import gymnasium as gym

    from taco_bench.cards.plan import EnvKwargs
    from taco_bench.cards.protocols import Stage
    from taco_bench.loop.evaluation import EvalResult, Policy

VIDEO_EXTRA = "video"
FPS = 80  # TaskSetEnv's render_fps: Meta-World's real time (5 MuJoCo steps of 2.5 ms)
RENDER_INFO_KEYS = ("success", "task_index")  # what run_wave reads from the infos


class VideoError(RuntimeError):
    """--video cannot work here: no MP4 writer, or no offscreen OpenGL for MuJoCo."""


def offscreen_backend() -> str:
    """MUJOCO_GL as set, else ``egl`` on Linux (headless, and the GPU's where there is
    one), ``glfw`` elsewhere; set in this process, where the recording envs render
    (gymnasium's MuJoCo renderer reads it when it first renders)."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        backend = "egl" if sys.platform.startswith("linux") else "glfw"
        os.environ["MUJOCO_GL"] = backend
    return backend


def check_video() -> None:
    """Fail before any run starts if an MP4 cannot be written or MuJoCo cannot render."""
    try:
        import imageio.v2  # noqa: F401  (imageio-ffmpeg is its MP4 plugin)
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError) as err:
        raise VideoError(f"--video needs imageio-ffmpeg to write MP4 files ({err}); install "
                         f"it with pip install 'taco-bench[{VIDEO_EXTRA}]'") from None
    backend = offscreen_backend()
    if backend not in ("egl", "osmesa", "glfw"):
        raise VideoError(f"--video: MUJOCO_GL={backend} is not one MuJoCo renders offscreen "
                         "with; set MUJOCO_GL=egl, osmesa or glfw")
    try:
        context = importlib.import_module(f"mujoco.{backend}").GLContext(16, 16)
        context.make_current()
        context.free()
    except Exception as err:
        reason = " ".join(str(err).split()) or type(err).__name__
        raise VideoError(f"--video: MuJoCo cannot render offscreen with MUJOCO_GL={backend} "
                         f"({reason}); set MUJOCO_GL=egl (needs libEGL, e.g. apt-get install "
                         "libegl1) or MUJOCO_GL=osmesa (apt-get install libosmesa6)") from None


def first_episodes(goals: np.ndarray, width: int) -> dict[int, list[tuple[int, int]]]:
    """The waves (by their first job) that hold each task's first evaluation episode,
    and in each the (sub-env, task slot) of those episodes."""
    per_task = goals.shape[1]
    waves: dict[int, list[tuple[int, int]]] = {}
    for slot in range(goals.shape[0]):
        job = slot * per_task  # evaluation_jobs runs a task's goals[t, 0] first
        waves.setdefault(job - job % width, []).append((job % width, slot))
    return waves


class Mp4:
    """One MP4 written frame by frame (a long episode holds no frames in memory), to a
    temporary name first: a file under the task's name is always whole."""

    def __init__(self, path: Path):
        import imageio.v2 as imageio

        self.path = path
        self.partial = path.with_name(f".{path.stem}.partial.mp4")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = imageio.get_writer(self.partial, format="FFMPEG", fps=FPS,
                                         codec="libx264")

    def add(self, frame: np.ndarray) -> None:
        self.writer.append_data(np.ascontiguousarray(frame))

    def close(self, whole: bool = True) -> None:
        """Finish the file; a recording cut short (``whole`` False) leaves none."""
        self.writer.close()
        if whole:
            os.replace(self.partial, self.path)
        else:
            self.partial.unlink(missing_ok=True)


def recording_envs(env_id: str, stage: Stage, env_kwargs: EnvKwargs,
                   goal_seed: int) -> gym.vector.VectorEnv:
    """Envs like the stage's evaluation envs, in this process, that render frames."""
    import gymnasium as gym

    from taco_bench.envs.vector import make_vector_env

    kwargs = {k: v for k, v in env_kwargs.items() if k not in ("cores", "info_keys")}
    return make_vector_env(env_id, stage.num_envs, mode="sync",
                           episode_length=stage.episode_length, goal_seed=goal_seed,
                           autoreset=gym.vector.AutoresetMode.DISABLED,
                           render_mode="rgb_array", info_keys=RENDER_INFO_KEYS, **kwargs)


def record_videos(policy: Policy, envs: gym.vector.VectorEnv, tasks: Sequence[str],
                  goals: np.ndarray, out_dir: Path,
                  evaluated: EvalResult | None = None) -> list[str]:
    """Write ``out_dir/<task>.mp4`` of each task's first evaluation episode; returns
    a note per video whose return differs from the evaluated episode's (none expected).

    Every wave up to the last that holds a first episode runs, the others unfilmed:
    a policy that keeps state between waves (an RNG: the random method) then acts
    as it did in the evaluation, given the state it had before it."""
    from taco_bench.loop.evaluation import evaluation_jobs, run_wave

    jobs = evaluation_jobs(goals)
    filmed = first_episodes(goals, envs.num_envs)
    notes = []
    for start in range(0, max(filmed) + 1, envs.num_envs):
        recorded = filmed.get(start, [])
        files = {env: Mp4(Path(out_dir) / f"{tasks[slot]}.mp4") for env, slot in recorded}

        def take_frames(live: np.ndarray, files=files) -> None:
            for env, mp4 in files.items():
                if live[env]:
                    mp4.add(envs.envs[env].render())
        whole = False
        try:
            _, returns = run_wave(policy, envs, jobs[start:start + envs.num_envs],
                                  take_frames if files else None)
            whole = True
        finally:
            for mp4 in files.values():
                mp4.close(whole)
        for env, slot in recorded:
            if evaluated is not None and not np.isclose(returns[env],
                                                        evaluated.returns[slot, 0]):
                notes.append(f"{files[env].path}: its episode's return {returns[env]:.6g} "
                             f"differs from the evaluated one's, "
                             f"{evaluated.returns[slot, 0]:.6g}")
    return notes


def record_stage_videos(policy: Policy, env_id: str, stage: Stage,
                        env_kwargs: EnvKwargs, tasks: Sequence[str], goals: np.ndarray,
                        goal_seed: int, out_dir: Path, evaluated: EvalResult | None,
                        label: str) -> None:
    """The stage's videos (see :func:`record_videos`), said in a line."""
    envs = recording_envs(env_id, stage, env_kwargs, goal_seed)
    try:
        notes = record_videos(policy, envs, tasks, goals, out_dir, evaluated)
    finally:
        envs.close()
    print(f"{label}: videos of its final evaluation (each task's first episode) in "
          f"{out_dir}", flush=True)
    for note in notes:
        print(f"note: {note}", file=sys.stderr, flush=True)
