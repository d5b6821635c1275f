"""Golden updates from the official PaCo code (TToTMooN/paco-mtrl on ALF), as test data.

Our code builds PaCo's initial weights (its card: K = 5 parameter sets, one W shared by
actor and critics), a task-grouped MT10 batch and every update's draws from seeds
(``taco_bench/runner/golden.py``); this script loads those weights into the official
``PaCoMTSacAlgorithm`` (paco-mtrl ``paco/algorithms/paco_mtsac.py``, on ALF's PaCo_ALF
branch), built with the networks, optimisers and values of its MT10 config
(``paco/examples/metaworld_mt10_paco_conf.py:126-263``), and runs ALF's own update on
the batch 10 times: ``train_step`` over the window's two steps at once, ``calc_loss``
(with ``_convert_loss_into_task_loss``'s maskout), ``update_with_gradient`` and
``after_update`` (Polyak, the log-alpha ceiling, the w-reset), as ALF's
``Algorithm._update`` calls them (alf/algorithms/algorithm.py:1339-1397). It writes
``tests/data/golden/paco.json``: each update's losses as ALF computes them, each
optimiser's gradient norm, each task's maskout quantity, which tasks exploded (and so
reset), and after updates 1 and 10 every parameter (sum, L2 norm and fixed slices, in
our layout) and the temperatures, from two runs of ALF: in float32 as the code runs, and
in float64 (every module, input and draw; ``float64_run``), the reference the tests hold
ours to. ``tests/test_golden_paco.py`` replays it with ours. It also writes
``tests/data/golden/paco_init.json``: PaCo's networks as ALF itself starts them (torch
seeded with the weight seed, before our weights are loaded), per tensor whether its K
sets start identical and the first set's moments and percentiles 1..99, which
``tests/test_alf_init.py`` tests ``init_scheme = "alf"`` against.

TaCo (``tests/data/golden/taco.json``): no official TaCo code is public, and the paper
has TaCo as PaCo trained under a task distribution P (its Algorithm 1: tasks drawn from
P at reset, batches from the buffer), so its reference is the same PaCo update, here on
the batch our replay samples under TaCo's P: our ``taco`` agent (its card: PaCo's
values and P = 2/13 for pick-place, peg-insert-side and drawer-open, 1/13 the rest),
its initial weights from the same seed, and a batch in the layout the stage loop makes
for that P (``golden.task_layout``: 13 chunks of 98, two for each of the three tasks,
1274 samples, so each of those tasks holds 196 and the others 98). ALF weighs such a
batch by its samples: ``_convert_loss_into_task_loss`` thresholds each task's mean over
its own samples (scatter_add over the first step's task ids, divided by each task's
count, paco_mtsac.py:959-975) and zeroes the exploding tasks' samples (:990), and
``update_with_gradient`` takes the plain mean over all [T, B] entries, the zeroed and
the valid-masked ones counted (alf/algorithms/algorithm.py:1004-1010, called from
``_update`` with ``step_type != LAST`` as the mask, :1393-1398): a task with twice the
samples has twice the weight in every loss and gradient, and a masked sample still
counts in the denominator. (ALF's own buffer would not give these counts: it draws
``batch_size // num_envs`` samples from every environment, replay_buffer.py:385-392,
so under the PaCo code P could only act through which task each environment resets
to; the counts here are our replay's.)
The official code never enters this repository: it runs from the checkouts given, in
its own virtual environment, in a child process that imports nothing of ours but
``scripts/golden_common.py`` (the standard library alone).

Fetch the code at the pinned commits and make its environment, outside the repository
(the GitHub snapshots lack a few .gif files; the code is complete without them)::

    git clone https://github.com/TToTMooN/paco-mtrl /work/scratch/paco-mtrl
    git -C /work/scratch/paco-mtrl checkout b63387fb89707f93db01e40fe7c067b366ec2d61
    git clone -b PaCo_ALF https://github.com/TToTMooN/alf /work/scratch/alf
    git -C /work/scratch/alf checkout ecf8ece375d19017412353a325f4c5797d1c2eea
    python3.11 -m venv /work/scratch/alf-venv
    /work/scratch/alf-venv/bin/pip install torch==2.13.0 gin-config==0.4.0 absl-py \
        pybind11 tensorboard gym==0.26.2 fasteners psutil six
    # ALF's cnest extension (its setup.py pins pybind11 2.5, which predates 3.11):
    cd /work/scratch/alf/alf/nest/cnest && g++ -O3 -shared -std=c++17 -fPIC \
        -fvisibility=hidden -I"$(/work/scratch/alf-venv/bin/python -c \
        'import pybind11; print(pybind11.get_include())')" \
        -I/root/.pyenv/versions/3.11.7/include/python3.11 nest.cpp -o \
        /work/scratch/alf-venv/lib/python3.11/site-packages/cnest.cpython-311-x86_64-linux-gnu.so

Regenerate the fixtures (from the repository root, with the project's environment;
``--method paco`` or ``--method taco`` for one)::

    .venv/bin/python scripts/golden_paco.py --alf /work/scratch/alf \
        --paco /work/scratch/paco-mtrl --alf-python /work/scratch/alf-venv/bin/python \
        --out tests/data/golden

How ALF is driven (``SHIMS`` holds the files the child adds; nothing of ALF is edited):

* ``collections.Mapping`` and its kin aliased to ``collections.abc`` (ALF and gin-config
  0.4.0 predate their removal in Python 3.10), ``torch._dynamo`` imported before ALF
  (ALF's module patching leaves ``torch.nn.Module`` without the ``__getattr__`` that
  dynamo reads at its import), a stub ``cv2`` (image wrappers; never called);
* no environment: the algorithm is built from the MT10 specs (a dict observation of the
  39 state values and the 10-task one-hot, ALF's ``onehot-dict`` mode, actions in
  [-1, 1]^4), its ``_env`` a stub that carries the task names ``calc_loss`` labels its
  per-task losses with;
* the batch as ALF's replay gives it (``mini_batch_length = 2``, conf:265): each of our
  transitions a window of two steps, ``obs`` then ``next_obs``, the reward on the
  second, both steps MID with discount 1 (no transition of the PaCo fixture ends: ALF
  bootstraps a discount-0 step's entropy bonus, value_ops.py:188-195 with
  paco_mtsac.py:969-977, which Meta-World, never terminating, never meets), the
  replayed action on the first; train_step runs over both steps at once
  (``temporally_independent_train_step``, alf/examples/metaworld/metaworld_conf.py),
  then its info is made time-major as ``_collect_train_info_parallelly`` does;
* the policy's draws: ``torch.distributions.normal._standard_normal`` returns the
  fixture's (the first step's draws are ours for the current observations, the second
  step's ours for the next: the one draw ALF uses for both the target and the actor at
  the next state);
* the reset's mixing draws: ``torch.rand`` within ``after_update`` returns the
  fixture's ``[T, T]`` uniform draws of the update, the rows of the exploding tasks and
  the columns of the others, the [extreme, normal] matrix paco_mtsac.py:826-828 asks for;
* in the float64 run, ``torch.zeros`` reads float32 as float64: the PaCo code makes its
  per-task loss accumulator as ``dtype=torch.float`` (paco_mtsac.py:971-972), which
  scatter_add_ refuses to fill with float64 losses;
* the rewards of task 2 (pick-place) scaled by 20 in this batch, so that its loss
  exceeds the 3e3 threshold and the maskout and the w-reset are exercised; the others
  stay in [0, 10].
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:  # imported by its path (a test): golden_common stands beside it
    sys.path.append(HERE)
import golden_common as common  # noqa: E402

PACO_REPOSITORY = "TToTMooN/paco-mtrl"
PACO_COMMIT = "b63387fb89707f93db01e40fe7c067b366ec2d61"
ALF_REPOSITORY = "TToTMooN/alf"
ALF_BRANCH = "PaCo_ALF"
ALF_COMMIT = "ecf8ece375d19017412353a325f4c5797d1c2eea"
WEIGHT_SEED, BATCH_SEED, NOISE_SEED, RESET_SEED = 0, 1, 2, 3
UPDATES = 10
RECORDED = (1, 10)
EXPLODING_TASK, REWARD_SCALE = 2, 20.0
REGENERATE = ("python scripts/golden_paco.py --alf /work/scratch/alf --paco "
              "/work/scratch/paco-mtrl --alf-python /work/scratch/alf-venv/bin/python "
              "--out tests/data/golden")

SHIMS: dict[str, str] = {
    "cv2.py": '"""Stub cv2: ALF imports it for image wrappers the update never uses."""\n',
}
PRELUDE = """\
import collections, collections.abc
for _name in ("Mapping", "MutableMapping", "Sequence", "Iterable", "Callable"):
    if not hasattr(collections, _name):
        setattr(collections, _name, getattr(collections.abc, _name))
import torch._dynamo  # before alf (see the script's docstring)"""


METHODS = ("paco", "taco")  # the PaCo code's update on each one's batch


# -- our side ---------------------------------------------------------------------------
def paco_batch(agent: Any, seed: int):
    """The golden batch in the layout of the agent's P (PaCo's: one chunk per task, as
    ``golden_batch`` makes it; TaCo's: ``golden.task_layout``), with no ended transition
    and the rewards of task 2 (every chunk of it) scaled by 20."""
    import dataclasses

    import torch

    from taco_bench.runner import golden

    batch = golden.golden_batch(agent, seed, golden.task_layout(agent))
    reward = batch.reward.clone()
    reward[batch.chunk_task == EXPLODING_TASK] *= REWARD_SCALE
    return dataclasses.replace(batch, reward=reward,
                               terminated=torch.zeros_like(batch.terminated))


def reset_draws(agent: Any, updates: int, seed: int):
    """``[updates, T, T]`` uniform draws: row i, column j weighs task j's w in task i's
    reset mix (the rows of the tasks that reset, the columns of those that do not)."""
    import torch

    tasks = agent.spec.num_tasks
    return torch.rand((updates, tasks, tasks), generator=torch.Generator().manual_seed(seed))


def alf_names() -> dict[str, tuple[str, str]]:
    """Our tensor name -> (ALF's, how): our [K, in, out] sets to ALF's CompositionalFC
    [K, out, in] (``transpose``); the actor's last layer (means then log-stds, 8 columns)
    to ALF's two projection layers; W [T, K] to the task encoder's FC weight [K, T]."""
    names = {"log_alpha": ("_log_alpha", "same"),
             "w": ("_actor_network._task_encoding_net._fc_layers.0._weight", "t")}
    for i in range(3):
        at = f"_actor_network._joint_encoding_net._comp_fc_layers.{i}"
        names[f"actor.layers.{i}.phi_weight"] = (f"{at}._weight", "transpose")
        names[f"actor.layers.{i}.phi_bias"] = (f"{at}._bias", "same")
    projection = "_actor_network._projection_net"
    names["actor.layers.3.phi_weight"] = (projection, "projection_weight")
    names["actor.layers.3.phi_bias"] = (projection, "projection_bias")
    for ours, theirs in (("critics", "_critic_networks"), ("targets", "_target_critic_networks")):
        for j in range(2):
            for i in range(4):
                at = f"{theirs}._networks.{j}._joint_encoder._comp_fc_layers.{i}"
                names[f"{ours}.{j}.layers.{i}.phi_weight"] = (f"{at}._weight", "transpose")
                names[f"{ours}.{j}.layers.{i}.phi_bias"] = (f"{at}._bias", "same")
    return names


PROJECTION = ("_means_projection_layer", "_std_projection_layer")


def to_theirs(name: str, tensor, how: str) -> dict[str, Any]:
    if how == "projection_weight":
        mean, std = tensor.chunk(2, dim=-1)
        return {f"{name}.{layer}._weight": part.transpose(1, 2).contiguous()
                for layer, part in zip(PROJECTION, (mean, std))}
    if how == "projection_bias":
        mean, std = tensor.chunk(2, dim=-1)
        return {f"{name}.{layer}._bias": part.contiguous()
                for layer, part in zip(PROJECTION, (mean, std))}
    if how == "transpose":
        return {name: tensor.transpose(1, 2).contiguous()}
    if how == "t":
        return {name: tensor.t().contiguous()}
    return {name: tensor.clone()}


def to_ours(state: dict[str, Any], name: str, how: str):
    import torch

    if how in ("projection_weight", "projection_bias"):
        kind = "_weight" if how == "projection_weight" else "_bias"
        parts = [state[f"{name}.{layer}.{kind}"] for layer in PROJECTION]
        if kind == "_weight":
            parts = [part.transpose(1, 2) for part in parts]
        return torch.cat(parts, dim=-1)
    if how == "transpose":
        return state[name].transpose(1, 2)
    if how == "t":
        return state[name].t()
    return state[name]


def build_inputs(method: str = "paco") -> tuple[Any, dict[str, Any], dict[str, str]]:
    import torch

    from taco_bench.runner import golden

    agent = golden.golden_agent(method, WEIGHT_SEED)
    batch = paco_batch(agent, BATCH_SEED)
    noise = golden.golden_noise(batch, UPDATES, NOISE_SEED)
    draws = reset_draws(agent, UPDATES, RESET_SEED)
    ours = golden.agent_tensors(agent)
    names = alf_names()
    if set(names) != set(ours):
        raise SystemExit(f"the name map misses {sorted(set(ours) ^ set(names))}")
    state: dict[str, Any] = {}
    for name, (theirs, how) in names.items():
        state.update(to_theirs(theirs, ours[name], how))
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731 - [C, c, ...] -> [C c, ...]
    cfg, spec = agent.config, agent.spec
    inputs = {
        "state": state,
        "batch": {"obs": flat(batch.obs), "next_obs": flat(batch.next_obs),
                  "action": flat(batch.action), "reward": flat(batch.reward),
                  "terminated": flat(batch.terminated),
                  "task": batch.chunk_task.repeat_interleave(batch.obs.shape[1])},
        # per update: ALF's one draw of [2 B, A], the first step's (ours: current
        # observations, noise[1]) then the second's (ours: next observations, noise[0])
        "noise": [torch.cat([flat(draw[1]), flat(draw[0])]) for draw in noise],
        "reset_draws": draws,
        "updates": UPDATES,
        "tasks": list(spec.task_names),
        "shape": {"obs": spec.obs_dim, "action": spec.action_dim, "tasks": spec.num_tasks,
                  "sets": cfg.num_param_sets, "hidden": list(cfg.hidden_sizes)},
    }
    digests = {"weights": golden.digest(ours), "batch": golden.digest(golden.batch_tensors(batch)),
               "noise": golden.digest({"noise": noise}),
               "reset_draws": golden.digest({"reset_draws": draws})}
    return agent, inputs, digests


def summarised_states(names: dict[str, tuple[str, str]], result: dict[str, Any]
                      ) -> dict[str, Any]:
    """The recorded updates' parameters (our names and layout, summarised) and
    temperatures."""
    from taco_bench.runner import golden

    return {str(update): {
        "params": {name: golden.summarise(to_ours(state, theirs, how))
                   for name, (theirs, how) in sorted(names.items())},
        "temperatures": state["_log_alpha"].clamp_min(-10.0).exp().tolist(),
    } for update, state in result["states"].items()}


def fixture(names: dict[str, tuple[str, str]], digests: dict[str, str],
            result: dict[str, Any], result64: dict[str, Any],
            method: str = "paco") -> dict[str, Any]:
    from taco_bench.runner import golden
    what = ("the official PaCo code's update (PaCoMTSacAlgorithm on ALF: train_step, "
            "calc_loss, update_with_gradient, after_update) on MT10 shapes, from our "
            "initial weights, batch, noise and reset draws (see scripts/golden_paco.py)")
    inputs = {"method": method, "weight_seed": WEIGHT_SEED, "batch_seed": BATCH_SEED,
              "noise_seed": NOISE_SEED, "reset_seed": RESET_SEED, "updates": UPDATES,
              "exploding_task": EXPLODING_TASK, "reward_scale": REWARD_SCALE,
              "digests": digests}
    if method != "paco":
        agent = golden.golden_agent(method, WEIGHT_SEED)
        layout = golden.task_layout(agent)
        what += (f"; {method}: no official code, the PaCo code's update on the batch our "
                 "replay samples under its task distribution P (the script's docstring)")
        inputs["task_probs"] = dict(zip(agent.spec.task_names, agent.initial_task_probs()))
        inputs["layout"] = {"chunk_task": list(layout.chunk_task),
                            "chunk_size": layout.chunk_size,
                            "task_counts": layout.task_counts(agent.spec.num_tasks).tolist()}
    return {
        "what": what,
        **provenance(REGENERATE if method == "paco" else f"{REGENERATE} --method {method}"),
        "inputs": inputs,
        "target_entropy": result["target_entropy"],
        "updates": result["updates"],
        "after": summarised_states(names, result),
        # the same update with every module, input and draw in float64: float32's
        # rounding taken out, the reference our float64 update is held to exactly
        "float64_run": {"updates": result64["updates"],
                        "after": summarised_states(names, result64)},
    }


def provenance(regenerate: str) -> dict[str, Any]:
    """Where a fixture's numbers come from: the official code at its commits, the one
    command that makes them again, every shim, and how ALF is driven."""
    return {
        "repository": PACO_REPOSITORY,
        "commit": PACO_COMMIT,
        "alf": {"repository": ALF_REPOSITORY, "branch": ALF_BRANCH, "commit": ALF_COMMIT},
        "regenerate": regenerate,
        "shims": {**SHIMS, "prelude (before ALF imports)": PRELUDE},
        "driven": __doc__[__doc__.index("How ALF is driven"):].strip(),
    }


def init_fixture(init: dict[str, Any]) -> dict[str, Any]:
    return {
        "what": ("PaCo's networks as the official code starts them (PaCoMTSacAlgorithm on "
                 "ALF, built as its MT10 config has it, torch seeded with the weight seed): "
                 "per tensor, in our layout, whether the K sets start identical and the "
                 "first set's moments and percentiles 1..99 (see scripts/golden_paco.py)"),
        # drawn in the same child process as paco.json's run, with the same shims
        **provenance(f"{REGENERATE} --method paco"),
        "weight_seed": WEIGHT_SEED,
        "percentiles": list(PERCENTILES),
        "tensors": init,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--alf", type=Path, default=Path("/work/scratch/alf"))
    parser.add_argument("--paco", type=Path, default=Path("/work/scratch/paco-mtrl"))
    parser.add_argument("--alf-python", default="/work/scratch/alf-venv/bin/python")
    parser.add_argument("--out", type=Path, default=Path("tests/data/golden"))
    parser.add_argument("--method", choices=METHODS, action="append",
                        help="the fixtures to write (repeatable; default: all)")
    args = common.parse(parser, "alf", argv)
    if args.side == "alf":
        run_alf(args.alf, args.paco, args.inputs, args.result)
        return 0
    common.check_pinned(args.paco, PACO_COMMIT)
    common.check_pinned(args.alf, ALF_COMMIT)
    for method in args.method or METHODS:
        _, inputs, digests = build_inputs(method)
        result, result64 = (
            common.run_child(args.alf_python, __file__, "alf",
                             ["--alf", str(args.alf), "--paco", str(args.paco)],
                             {**inputs, "float64": float64})
            for float64 in (False, True))
        common.write_fixture(args.out, method,
                             fixture(alf_names(), digests, result, result64, method),
                             f"{len(result['updates'])} updates, in float32 and float64")
        if method == "paco":  # ALF's own draw is the same whatever batch follows
            common.write_fixture(args.out, "paco_init", init_fixture(result["init"]),
                                 f"{len(result['init'])} tensors as ALF draws them")
    return 0


# -- ALF's side: their algorithm, their update --------------------------------------------
def build_algorithm(shape: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """PaCoMTSacAlgorithm as paco/examples/metaworld_mt10_paco_conf.py builds it: the
    task encoder (conf:126-137, identity last activation, no bias), the compositional
    actor (conf:139-157: normal projection, state-dependent std, clipped_exp in
    [-10, 2]) and critics (conf:211-220), and the algorithm's values (conf:222-244)."""
    from functools import partial

    import alf
    import torch
    from alf.nest.utils import NestConcat
    from alf.networks import (
        ActorDistributionCompositionalNetwork,
        CriticCompositionalNetwork,
        TaskEncodingNetwork,
    )
    from alf.networks.new_projection_networks import CompositionalNormalProjectionNetwork
    from alf.optimizers import AdamTF
    from alf.utils import math_ops
    from paco.algorithms.paco_mtsac import PaCoMTSacAlgorithm

    obs_mask = dict(observation=1, task_id=0)  # alf/examples/metaworld/metaworld_conf.py
    task_mask = dict(observation=0, task_id=1)
    sets, tasks, hidden = shape["sets"], shape["tasks"], tuple(shape["hidden"])
    alf.config("alf.layers.CompositionalFC", kernel_identical_init=True)
    task_net = partial(TaskEncodingNetwork, preprocessing_combiner=NestConcat(nest_mask=task_mask),
                       last_layer_size=sets, last_activation=math_ops.identity,
                       last_kernel_initializer=None, custom_fc_init=None, task_groups=None,
                       param_groups=None)
    actor = partial(
        ActorDistributionCompositionalNetwork,
        observation_preprocessing_combiner=NestConcat(nest_mask=obs_mask),
        task_preprocessing_combiner=NestConcat(nest_mask=task_mask),
        use_compositional_encoding=True, use_task_input=False, num_of_param_set=sets,
        fc_layer_params=hidden, task_fc_layer_params=(),
        continuous_projection_net_ctor=partial(
            CompositionalNormalProjectionNetwork, state_dependent_std=True,
            num_of_param_set=sets, disable_compositional=False, scale_distribution=True,
            std_transform=partial(math_ops.clipped_exp, clip_value_min=-10, clip_value_max=2)))
    critic = partial(CriticCompositionalNetwork,
                     observation_preprocessing_combiner=NestConcat(nest_mask=obs_mask),
                     task_preprocessing_combiner=NestConcat(nest_mask=task_mask),
                     use_compositional_encoding=True, use_task_input=False,
                     num_of_param_set=sets, joint_fc_layer_params=hidden)
    optimizers = {"actor": AdamTF(lr=3e-4), "critic": AdamTF(lr=3e-4),
                  "alpha": AdamTF(lr=1e-4), "w": AdamTF(lr=3e-4)}
    dtype = torch.get_default_dtype()  # float64 for the reference run
    obs_spec = {"observation": alf.TensorSpec((shape["obs"],), dtype=dtype),
                "task_id": alf.TensorSpec((tasks,), dtype=dtype)}
    action_spec = alf.BoundedTensorSpec((shape["action"],), dtype=dtype, minimum=-1.0,
                                        maximum=1.0)
    algorithm = PaCoMTSacAlgorithm(
        observation_spec=obs_spec, action_spec=action_spec, actor_network_cls=actor,
        critic_network_cls=critic, task_encoding_network_cls=task_net,
        target_update_tau=0.005, num_tasks=tasks, reg_weight=0.0, separate_task_loss=True,
        mask_extreme_task=True, reset_task_while_extreme=True, task_loss_threshold=3e3,
        reset_task_method="interpolate", temp_reweight=False, max_log_alpha=0.0,
        min_log_alpha=-10.0, use_entropy_reward=True, epsilon_greedy=0.0,
        actor_optimizer=optimizers["actor"], critic_optimizer=optimizers["critic"],
        alpha_optimizer=optimizers["alpha"], task_optimizer=optimizers["w"])
    return algorithm, optimizers


def run_alf(alf_path: Path, paco_path: Path, inputs_path: Path, result_path: Path) -> None:
    """In ALF's environment: their algorithm from our weights, their update, its numbers."""
    exec(PRELUDE, {})
    with tempfile.TemporaryDirectory() as shims:
        common.install_shims(Path(shims), SHIMS)  # first on sys.path, then ALF and PaCo
        sys.path[1:1] = [str(alf_path), str(paco_path)]
        import torch
        import torch.distributions.normal as normal_module
        from alf.data_structures import StepType, TimeStep
        from alf.nest import nest
        from paco.algorithms.paco_mtsac import SacInfo

        inputs = torch.load(inputs_path)
        shape, batch = inputs["shape"], inputs["batch"]
        if inputs["float64"]:  # every module, the batch and the draws in float64
            torch.set_default_dtype(torch.float64)
            batch = {key: value.double() if value.is_floating_point() else value
                     for key, value in batch.items()}
            torch.zeros = float64_zeros(torch.zeros)
        torch.manual_seed(WEIGHT_SEED)  # ALF's own initial draw, summarised for paco_init
        algorithm, optimizers = build_algorithm(shape)
        own = {name: p.detach().clone() for name, p in algorithm.named_parameters()}
        init = {ours: init_statistics(to_ours(own, theirs, how), sets=".layers." in ours)
                for ours, (theirs, how) in sorted(alf_names().items())}
        algorithm._env = type("TaskNames", (), {"_task_names": inputs["tasks"]})()
        params = dict(algorithm.named_parameters())
        with torch.no_grad():
            for name, tensor in inputs["state"].items():
                if params[name].shape != tensor.shape:
                    raise SystemExit(f"{name}: ALF's {tuple(params[name].shape)}, ours "
                                     f"{tuple(tensor.shape)}")
                params[name].copy_(tensor)
        missing = set(params) - set(inputs["state"])
        if missing:
            raise SystemExit(f"ALF parameters not loaded: {sorted(missing)}")

        norms: dict[str, float] = {}
        for part, optimizer in optimizers.items():
            optimizer.step = common.recording_step(optimizer, part, norms)

        draws = iter(inputs["noise"])

        def fed_standard_normal(shape, dtype, device):
            draw = next(draws)
            assert tuple(draw.shape) == tuple(shape), (draw.shape, shape)
            return draw.clone().to(dtype=dtype, device=device)

        normal_module._standard_normal = fed_standard_normal  # Normal.rsample's draw

        tasks = shape["tasks"]
        one_hot = torch.eye(tasks)[batch["task"]]
        size = batch["obs"].shape[0]

        def two(first, second):  # [T=2, B, ...] -> ALF's flattened [T B, ...]
            return torch.cat([first, second])

        step_type = torch.full((2 * size,), int(StepType.MID), dtype=torch.int32)
        last = batch["terminated"] > 0
        if bool(last.any()):
            raise SystemExit("the PaCo fixture's batch has no ended transition")
        time_step = TimeStep(
            step_type=step_type,
            reward=two(torch.zeros(size), batch["reward"]),
            discount=two(torch.ones(size), 1.0 - batch["terminated"]),
            observation={"observation": two(batch["obs"], batch["next_obs"]),
                         "task_id": two(one_hot, one_hot)})
        rollout_info = SacInfo(action=two(batch["action"], torch.zeros_like(batch["action"])))
        time_major = lambda x: x.reshape(2, size, *x.shape[1:])  # noqa: E731
        updates, states = [], {}
        for step in range(1, inputs["updates"] + 1):
            state = algorithm.get_initial_train_state(2 * size)
            policy_step = algorithm.train_step(time_step, state, rollout_info)
            info = policy_step.info._replace(action_distribution=())
            info = nest.map_structure(time_major, info)  # _collect_train_info_parallelly
            loss_info = algorithm.calc_loss(info)
            exploding = algorithm._extreme_task_mask
            exploding = [False] * tasks if exploding is None else exploding.tolist()
            valid = (time_major(step_type) != StepType.LAST).to(torch.float32)
            loss_info, _ = algorithm.update_with_gradient(loss_info, valid, 1.0, None)
            rand = torch.rand
            mixes = inputs["reset_draws"][step - 1]
            extreme = [i for i, e in enumerate(exploding) if e]
            normal = [i for i, e in enumerate(exploding) if not e]

            def fed_rand(size_, *args, _mixes=mixes, _rows=extreme, _cols=normal, **kwargs):
                assert tuple(size_) == (len(_rows), len(_cols)), size_
                return _mixes[_rows][:, _cols].to(torch.get_default_dtype())

            torch.rand = fed_rand  # the reset's mixing draws (paco_mtsac.py:826-828)
            try:
                algorithm.after_update(time_step, info)
            finally:
                torch.rand = rand
            extra = loss_info.extra
            updates.append({
                "losses": {
                    # the window's means over [2, B], as ALF's update takes them
                    "critic": 2.0 * float(extra.critic),  # both critics' TD loss
                    "dqda": float(extra.actor.actor_loss),  # 0.5 ||dQ/da||^2
                    "neg_entropy": float(extra.actor.neg_entropy),  # log pi
                    "alpha": float(extra.alpha),
                    "total": float(loss_info.loss),  # what was backpropagated (masked)
                },
                "task_loss": [float(extra.task_loss[name]) for name in inputs["tasks"]],
                "exploding": exploding,
                "grad_norms": dict(norms),
            })
            if step in RECORDED:
                states[step] = {name: p.detach().clone()
                                for name, p in algorithm.named_parameters()}
        if any(p.dtype != torch.get_default_dtype() for p in algorithm.parameters()):
            raise SystemExit("a parameter left the run's dtype")
        if next(draws, None) is not None:
            raise SystemExit("ALF drew fewer noise tensors than the fixture holds")
    torch.save({"updates": updates, "states": states, "init": init,
                "target_entropy": float(algorithm._target_entropy)}, result_path)


def float64_zeros(zeros):
    """``torch.zeros`` reading float32 as float64, for the float64 run: the PaCo code
    makes its per-task loss accumulator in float32 by name (``dtype=torch.float``,
    paco_mtsac.py:971-972), where scatter_add_ then refuses the float64 losses."""
    import torch

    def made(*args, dtype=None, **kwargs):
        return zeros(*args, dtype=torch.float64 if dtype is torch.float32 else dtype,
                     **kwargs)
    return made


PERCENTILES = tuple(range(1, 100))


def init_statistics(tensor, sets: bool) -> dict[str, Any]:
    """How ALF drew one tensor (our layout), for ``paco_init.json``: whether its K sets
    (the leading axis of a compositional layer's weight or bias) are copies of the first,
    and the first set's size, moments, largest magnitude and percentiles 1..99, from
    which ``tests/test_alf_init.py`` tests our draw for the same distribution."""
    import torch

    first = tensor[0] if sets else tensor
    flat = first.detach().double().flatten()
    levels = torch.tensor([p / 100 for p in PERCENTILES], dtype=torch.float64)
    return {
        "shape": list(tensor.shape),
        "sets_identical": bool((tensor == first).all()) if sets else None,
        "values": flat.numel(),
        "all_zero": bool((flat == 0).all()),
        "mean": flat.mean().item(),
        "std": flat.std().item() if flat.numel() > 1 else 0.0,
        "absmax": flat.abs().max().item(),
        "percentiles": torch.quantile(flat, levels).tolist(),
    }


if __name__ == "__main__":
    sys.exit(main())
