"""Learning evidence: the SAC-core check on one task, and reduced-budget MTRL runs."""

from __future__ import annotations

from taco_bench.bench.envs import EPISODE


def learn_single_task(task: str, seed: int, env_steps: int, out: str, batch_size: int = 256,
                      eval_interval: int = 2500, vector_mode: str = "async",
                      compile_mode: str | None = None, exploration_env_steps: int = 1500,
                      eval_episodes: int = 10, hidden_sizes: tuple[int, ...] | None = None
                      ) -> dict:
    """SAC-core check: ``sac`` on one task, 1 env, one update per env step.

    Independent of any protocol's scale: if SAC itself is right, reach is solved
    within 50K env steps. Returns the curve and the env steps to 0.9.
    """
    from pathlib import Path

    import torch

    from taco_bench.cards.plan import bench_plan
    from taco_bench.cards.protocols import Stage
    from taco_bench.envs.registration import single_task_id
    from taco_bench.logs.lines import OpenHeader
    from taco_bench.loop.drive import train_stage
    from taco_bench.loop.stage_loop import StageRun
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.agents import build_agent, task_spec

    shapes = {} if hidden_sizes is None else {"hidden_sizes": hidden_sizes}  # else the card's
    card = get_method("sac").card().with_config({"batch_size": batch_size, **shapes}, "bench")
    stage = Stage(total_env_steps=env_steps, num_envs=1, episode_length=EPISODE,
                  exploration_env_steps=exploration_env_steps, eval_interval=eval_interval,
                  eval_episodes_per_task=eval_episodes, checkpoint_interval=10 * EPISODE)
    plan = bench_plan(stage, card, seed, single_task_id(task), (task,), threshold=0.9,
                      stop_when_reached=True)
    device = torch.device("cpu")
    agent = build_agent(card, task_spec((task,)), device, plan.seeds.method)
    if compile_mode is not None:
        agent.compile_update(compile_mode)
    suffix = "" if compile_mode is None else f"-compiled-{compile_mode}"
    run = StageRun(plan=plan, agent=agent, run_dir=Path(out) / f"sac-{task}-seed{seed}{suffix}",
                   device=device, vector_mode=vector_mode,
                   header=OpenHeader({"bench": "learn", "seed": seed}), label=f"sac {task} s{seed}")
    outcome = train_stage(run)
    curve = [(e.env_steps, e.mean_success) for e in outcome.evals]
    return {"task": task, "seed": seed, "steps_to_0.9": outcome.reached_at, "curve": curve,
            "wall_time_s": outcome.wall_time, "compile": compile_mode}


def _mtrl_agent(method: str, task_set: str, seed: int, stage, overrides=None):
    """The agent, task set, seeds and method card a reduced-budget MTRL run of ``method``
    uses."""
    import torch

    from taco_bench.cards.overrides import Overrides, method_card_for
    from taco_bench.cards.seeding import derive_seeds
    from taco_bench.cards.tasksets import load_task_set
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.agents import build_agent, task_spec

    tasks = load_task_set(task_set)
    card = method_card_for(get_method(method).card(), stage, overrides or Overrides())
    seeds = derive_seeds(seed, stage.num_envs)
    agent = build_agent(card, task_spec(tasks.tasks), torch.device("cpu"), seeds.method)
    return agent, tasks, seeds, card


def _with_settings(method: str, stage, settings: tuple[str, ...]):
    """(the stage, the overrides) under ``--set`` items, as ``evaluate --set`` reads them."""
    from taco_bench.cards.overrides import apply_to_stage, parse_overrides
    from taco_bench.methods.registry import get_method
    from taco_bench.runner.request import method_fields

    overrides = parse_overrides(settings, method_fields(get_method(method).load()))
    return apply_to_stage(stage, overrides, "train"), overrides


def _mtrl_run_dir(out: str, method: str, task_set: str, seed: int):
    from pathlib import Path

    return Path(out) / f"{method}-{task_set}-seed{seed}"


def learn_mtrl(method: str, task_set: str, seed: int, env_steps: int, eval_interval: int,
               out: str, settings: tuple[str, ...] = ()) -> dict:
    """A reduced-budget MTRL run at the protocol's scale (10 envs, batch 1280, the
    method's card), with mtrl-mt10's full stage as template: per-task success curves.
    ``settings``: ``--set`` items (method hyper-parameters, stage fields) on top."""
    import dataclasses

    import torch

    from taco_bench.cards.plan import bench_plan
    from taco_bench.cards.protocols import load_protocol
    from taco_bench.envs.registration import task_set_id
    from taco_bench.logs.lines import OpenHeader
    from taco_bench.loop.drive import train_stage
    from taco_bench.loop.stage_loop import BenchOptions, StageRun
    from taco_bench.store.run_files import CHECKPOINT

    template = load_protocol("mtrl-mt10").full.train
    stage = dataclasses.replace(template, total_env_steps=env_steps, eval_interval=eval_interval,
                                checkpoint_interval=3 * eval_interval // 1500 * 1500 or 1500)
    stage, overrides = _with_settings(method, stage, settings)
    agent, tasks, _, card = _mtrl_agent(method, task_set, seed, stage, overrides)
    probs = agent.initial_task_probs()
    plan = bench_plan(stage, card, seed, task_set_id(tasks), tuple(tasks.tasks))
    run = StageRun(plan=plan, agent=agent, run_dir=_mtrl_run_dir(out, method, task_set, seed),
                   device=torch.device("cpu"), vector_mode="async",
                   header=OpenHeader({"bench": "learn-mtrl", "method": method, "seed": seed,
                                      "set": list(settings)}),
                   task_probs=probs, label=f"{method} {task_set} s{seed}")
    outcome = train_stage(run, resume=(run.run_dir / CHECKPOINT).exists(),
                          # --steps past a finished run's end: train on
                          options=BenchOptions(continue_finished=True))
    return {"method": method, "task_set": task_set, "seed": seed,
            "curve": [(e.env_steps, e.success) for e in outcome.evals],
            "wall_time_s": outcome.wall_time}


def evaluate_learned(method: str, task_set: str, seed: int, out: str,
                     goals_per_task: int = 50, untrained: bool = False,
                     settings: tuple[str, ...] = ()) -> dict:
    """The final policy of a ``learn_mtrl`` run on ``goals_per_task`` distinct goals
    per task (all 50 by default): the protocol's evaluation with 5 goals moves in
    steps of 0.2, this one in steps of 0.02. ``untrained``: the same run's policy
    as initialised, the floor to read the learned one against (an untrained
    policy's near-constant actions close the drawer on many of its goals).
    ``settings``: the ``--set`` items the run was made with."""
    import gymnasium as gym
    import torch

    from taco_bench.cards.protocols import load_protocol
    from taco_bench.envs.registration import task_set_id
    from taco_bench.envs.vector import make_vector_env
    from taco_bench.loop.evaluation import evaluate, evaluation_goals
    from taco_bench.loop.policy import agent_policy
    from taco_bench.loop.stage_loop import INFO_KEYS
    from taco_bench.store.checkpoint import load_checkpoint
    from taco_bench.store.run_files import CHECKPOINT

    stage, overrides = _with_settings(method, load_protocol("mtrl-mt10").full.train, settings)
    agent, tasks, seeds, _ = _mtrl_agent(method, task_set, seed, stage, overrides)
    env_steps = 0
    if not untrained:
        state = load_checkpoint(_mtrl_run_dir(out, method, task_set, seed) / CHECKPOINT)
        agent.load_state_dict(state["agent"])
        env_steps = state["vstep"] * stage.num_envs

    envs = make_vector_env(task_set_id(tasks), stage.num_envs, mode="async",
                           episode_length=EPISODE, goal_seed=seeds.goal_seed,
                           autoreset=gym.vector.AutoresetMode.DISABLED, info_keys=INFO_KEYS)
    try:
        # the run's own evaluation goals (its seed's), more of them
        goals = evaluation_goals(len(tasks.tasks), goals_per_task, seeds.eval_goals)
        result = evaluate(agent_policy(agent, torch.device("cpu"), deterministic=True),
                          envs, tasks.tasks, goals)
    finally:
        envs.close()
    return {"method": method, "task_set": task_set, "seed": seed,
            "env_steps": env_steps, "goals_per_task": goals_per_task,
            "success": result.per_task(), "mean_success": result.mean_success}
