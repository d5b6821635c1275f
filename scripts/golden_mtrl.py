"""Golden updates from facebookresearch/mtrl's SAC ``Agent.update``, as test data.

For each method named (``mhsac``, ``mtsac``, ``care``, ``sac``, ``pcgrad``), our code builds the
agent's initial weights, a task-grouped MT10 batch (for SAC-scratch: of MT10's first
task alone, as it learns one task) and every update's noise draws from seeds
(``taco_bench/runner/golden.py``); this script loads those weights into mtrl's own
``Agent`` (mtrl/agent/sac.py), feeds it the batch through a stub replay buffer and the
noise through ``torch.randn_like``, runs its ``update`` 10 times, and writes what it
produced to ``tests/data/golden/mtrl-<method>.json``: each update's losses (critic, actor,
alpha) and each network's gradient norm as its optimiser stepped on it, and after
updates 1 and 10 every parameter (per-tensor sum, L2 norm and fixed slices, in our
layout) and the temperatures. ``tests/test_golden_updates.py`` replays it with our update.
mtrl's code never enters this repository: it runs from the checkout given, in its own
virtual environment, in a child process that imports nothing of ours but
``scripts/golden_common.py`` (the standard library alone).

Fetch mtrl at the pinned commit and make its environment, outside the repository::

    git clone https://github.com/facebookresearch/mtrl /work/scratch/mtrl
    git -C /work/scratch/mtrl checkout e282c3f5a205970b4ad7d1c1ebae7aa9b4d56218
    python3.11 -m venv /work/scratch/mtrl-venv
    /work/scratch/mtrl-venv/bin/pip install torch==2.14.1 hydra-core==1.0.5

Regenerate the fixtures (from the repository root, with the project's environment)::

    .venv/bin/python scripts/golden_mtrl.py --mtrl /work/scratch/mtrl \
        --mtrl-python /work/scratch/mtrl-venv/bin/python --out tests/data/golden

How mtrl is driven (the shims below are all the script adds; ``SHIMS`` holds them):

* a stub ``gym`` package (mtrl imports gym's registry, ``AsyncVectorEnv`` and
  ``spaces.box.Box`` as names at import time; the update never touches an env) and a
  stub ``termcolor`` (its logger's colours);
* hydra-core 1.0.5 imported with its config dataclasses made hashable (Python 3.11
  refuses a dataclass default that is an unhashable dataclass instance, which hydra
  1.0's own ``hydra/conf`` declares); mtrl uses hydra only for ``instantiate``;
* a replay buffer whose ``sample()`` returns the fixed batch as mtrl's own
  ``ReplayBufferSample``, and a logger that keeps what ``update`` logs;
* the multi-head depth: our mhsac card's network is a 3 x 400 trunk and one linear
  output layer per task (its [[differences]]: the TaCo paper's description). mtrl's
  multi-headed ``Actor`` and ``QFunction`` hard-code two layers per head
  (actor.py:328-334, critic.py:181-186); the closest mtrl config is its own classes with
  ``num_layers = 2`` (a trunk of three Linear layers, 39 -> 400 -> 400 -> 400,
  utils.py:105-128, then the ReLU of actor.py:341 / critic.py:195) and each head built
  by their ``_make_head`` with one layer instead of two (moe_layer.FeedForward with
  num_layers=1: one [T, 400, out] moe Linear). Everything else is mtrl's as it is:
  its forward passes, masks, log-std and log-prob, losses, optimisers, order, Polyak;
* the one-hot task id (mtsac): our MT-SAC reads the observation with the task's one-hot
  appended (its card's [[differences]]: Meta-World's MT-SAC); mtrl's MT-SAC run gives
  its networks no task id, so its plain ``Actor`` and ``Critic`` (num_layers = 3,
  mtrl's own: 4 Linear layers) are fed the one-hot as part of the observation (an
  identity encoder of width 39 + 10). Its critic then reads [obs, one-hot, action] where
  ours reads [obs, action, one-hot]: the first critic layer's rows are moved to match
  (the same sums);
* CARE's embeddings: our task-description embeddings (the care card's [[differences]])
  written as the JSON file mtrl's TaskEncoder reads (task_encoder.py:38-50), in a
  temporary folder; nothing else of CARE is changed (the moe encoder in attention mode,
  4 experts, the task encoder, its own optimiser and losses_to_train, baseline.rst).
  SAC-scratch is mtrl's MT-SAC run as documented, on one task: no shim beyond the first.
* PCGrad: mtrl's own PCGrad agent (mtrl/agent/pcgrad.py, over its SAC agent as
  config/agent/pcgrad_state_sac.yaml builds it) on the mtsac network above (our card:
  multi-task SAC's network, with the one-hot; mtrl's documented run has none), with one
  temperature per task (our card's; the documented run shares one, baseline.rst:132:
  with per-task temperatures mtrl's third projection, of the temperature loss, has
  nothing to remove). Its task order is drawn by ``np.random.default_rng()`` unseeded
  (pcgrad.py:114): here seeded with ORDER_SEED, and every draw kept in the fixture
  ("orders") for our update to be fed. The batch is ours with the rewards of
  golden.CONFLICTING_REWARD_METHODS, so that the projection acts from the first
  update. mtrl's update runs twice, in float32 as it is and in float64 (FLOAT64_SHIM).
* ANIL: its target stage (the transfer after exploration, golden.TRANSFER_TARGETS): the
  mhsac network above with 11 heads (MT10's and the new task's), fed a batch of the new
  task alone, its actor's trunk frozen by ``requires_grad_(False)`` on mtrl's actor trunk
  (``actor.model.0``: ANIL's head-only adaptation; mtrl has no ANIL, and its actor
  optimiser, built over the whole actor, skips parameters without a gradient). The
  heads of MT10's tasks, the trunk and every other part are our from_source's weights;
  the critics and temperatures are fresh, as ours.
* SAC+FiLM: mtrl's SAC + FiLM run modulates another network (a 50-wide state encoder,
  one scalar scale and shift per layer from a RoBERTa task encoding: encoder.py:238-279,
  baseline.rst:167-186), which ours is not (the film card's differences), so no mtrl
  update computes ours. What mtrl can show is the SAC update of the card's network at
  FiLM's start: our FiLM generators start at zero, so each network is the plain MLP;
  held there (HELD_AT_START: the generators and embeddings get no gradient in our
  replay), our update is mtrl's MT-SAC Agent.update on that MLP (no task id, 4 Linear
  layers, per-task temperatures), driven as for sac with MT10's ten tasks: the card's
  init of the MLP layers, its order, tanh correction, optimisers and Polyak. The FiLM
  layer itself (scale and shift per chunk's task) is pinned by tests/test_table_methods.py.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:  # imported by its path (a test): golden_common stands beside it
    sys.path.append(HERE)
import golden_common as common  # noqa: E402

MTRL_REPOSITORY = "facebookresearch/mtrl"
MTRL_COMMIT = "e282c3f5a205970b4ad7d1c1ebae7aa9b4d56218"
WEIGHT_SEED, BATCH_SEED, NOISE_SEED, ORDER_SEED = 0, 1, 2, 3
UPDATES = 10
RECORDED = (1, 10)  # the updates after which every parameter is summarised
METHODS = ("mhsac", "mtsac", "care", "sac", "pcgrad", "anil", "film")
REGENERATE = ("python scripts/golden_mtrl.py --mtrl /work/scratch/mtrl "
              "--mtrl-python /work/scratch/mtrl-venv/bin/python --out tests/data/golden")

# Written into a temporary folder at the front of the child's sys.path.
SHIMS: dict[str, str] = {
    "gym/__init__.py": (
        '"""Stub gym: the names mtrl imports at import time; no env is ever built."""\n'
        "from gym import envs, spaces, vector  # noqa: F401\n"),
    "gym/envs/__init__.py": (
        "class _Registry:\n    env_specs: dict = {}\n\n\nregistry = _Registry()\n"),
    "gym/envs/registration.py": (
        "from gym.envs import registry\n\n\n"
        "def register(id, entry_point, **kwargs):\n"
        "    registry.env_specs[id] = (entry_point, kwargs)\n"),
    "gym/vector/__init__.py": "from gym.vector import async_vector_env  # noqa: F401\n",
    "gym/vector/async_vector_env.py": "class AsyncVectorEnv:\n    pass\n",
    "gym/spaces/__init__.py": "from gym.spaces import box  # noqa: F401\n",
    "gym/spaces/box.py": "class Box:\n    pass\n",
    "termcolor.py": "def colored(text, *args, **kwargs):\n    return text\n",
}
# The methods whose reference numbers come from mtrl's update run in float64 as well.
FLOAT64_METHODS = frozenset({"pcgrad"})
FLOAT64_SHIM = """\
PCGrad: mtrl's projection runs over the flattened per-task gradients in float32, one
full-length dot product and update per turn (mtrl/agent/pcgrad.py:147-167), and its
result, the mean of gradients that partly cancel, keeps that rounding: on the fixture's
first critic gradient, mtrl's float32 projection lands 1.3e-5 (relative) from the same
projection in float64 of the same per-task gradients, which our Gram-matrix projection
meets to 7e-7. So mtrl's update runs twice: as it is (float32_run, kept for that floor),
and with torch's default dtype float64 (its modules, the batch, the noise, log alpha
made double; its per-task loss sums made in the loss's dtype, grad_manipulation.py:105,
the one line that fixes float32). The reference numbers ("updates", "after") are the
float64 run's: mtrl's update, its rounding taken out, which our float32 update must
meet at the tolerances of every other fixture."""
HYDRA_SHIM = """\
Python 3.11's dataclasses refuse an unhashable dataclass instance as a field default,
which hydra-core 1.0.5's hydra/conf declares (JobConf.override_dirname and others): while
hydra imports, every dataclass it declares is made with unsafe_hash=True. Nothing else of
hydra changes; mtrl calls only hydra.utils.instantiate."""


# -- our side: inputs from our code, the fixture from mtrl's numbers ----------------------
def mlp_names(agent: Any, multi_head: bool, one_hot: bool = False
              ) -> dict[str, tuple[str, str]]:
    """Our tensor name -> (mtrl's name, how the layout maps) for a TaskMLP agent (mhsac,
    mtsac): our Shared/OneHotInput layers to mtrl's nn.Linear layers (``[out, in]``:
    transposed), our MultiHead output layer to its moe Linear heads (``[T, in, out]``,
    bias ``[T, 1, out]``). mtrl's multi-head networks are ``Sequential(trunk, ReLU,
    heads)`` (actor.py:351-361, critic.py:180-195), the others the trunk alone."""
    names: dict[str, tuple[str, str]] = {"log_alpha": ("log_alpha", "same")}
    nets = {"actor": "actor.model", "critics.0": "critic.Q1.model",
            "critics.1": "critic.Q2.model", "targets.0": "critic_target.Q1.model",
            "targets.1": "critic_target.Q2.model"}
    for ours, theirs in nets.items():
        layers = agent.nets.get_submodule(ours).layers
        last = len(layers) - 1
        for index in range(len(layers)):
            weight, bias = f"{ours}.layers.{index}.weight", f"{ours}.layers.{index}.bias"
            if multi_head and index == last:
                names[weight] = (f"{theirs}.2._model.0.weight", "same")
                names[bias] = (f"{theirs}.2._model.0.bias", "unsqueeze1")
                continue
            at = f"{theirs}.0.{2 * index}" if multi_head else f"{theirs}.{2 * index}"
            # our one-hot critics read [obs, action, one-hot]; mtrl's critic, fed the
            # one-hot as part of its observation, [obs, one-hot, action] (critic.py:431)
            one_hot_critic = one_hot and index == 0 and ours != "actor"
            names[weight] = (f"{at}.weight", "transpose_critic_input" if one_hot_critic
                             else "transpose")
            names[bias] = (f"{at}.bias", "same")
    return names


def care_names(agent: Any) -> dict[str, tuple[str, str]]:
    """Our CARE tensor name -> (mtrl's, how): nn.Linear layers as they are (both
    ``[out, in]``), the experts' stacked weights as mtrl's moe Linear (``[k, in, out]``,
    bias ``[k, 1, out]``). The experts that the second critic and the actor tie to the
    first critic's are named once by us (named_parameters) and loaded through each of
    mtrl's names (its tie_weights makes them one tensor there too)."""
    names: dict[str, tuple[str, str]] = {"log_alpha": ("log_alpha", "same")}
    # task encoder: ReLU, then Linear 384 -> 100, ReLU, 100 -> 50, ReLU (its projection,
    # task_encoder.py:54-62), then build_mlp 50 -> 50 -> 50 -> 50 (task_encoder.py:74-79)
    encoder_at = ["embedding.2.0", "embedding.2.2", "trunk.0", "trunk.2", "trunk.4"]
    for index, at in enumerate(encoder_at):
        for kind in ("weight", "bias"):
            names[f"task_encoder.mlp.1.{2 * index}.{kind}"] = (f"task_encoder.{at}.{kind}",
                                                                "same")

    def mixture(ours: str, theirs: str, experts: bool) -> None:
        for index in range(3):  # the attention MLP: selection_network.trunk
            for kind in ("weight", "bias"):
                names[f"{ours}.attention.{2 * index}.{kind}"] = (
                    f"{theirs}.selection_network.trunk.{2 * index}.{kind}", "same")
        if experts:
            for layer, side in ((0, "in"), (2, "out")):
                names[f"{ours}.experts.weight_{side}"] = (f"{theirs}.moe._model.{layer}.weight",
                                                          "same")
                names[f"{ours}.experts.bias_{side}"] = (f"{theirs}.moe._model.{layer}.bias",
                                                        "unsqueeze1")

    def head(ours: str, theirs: str) -> None:
        for index, at in enumerate(("0.0", "0.2", "0.4", "1")):
            for kind in ("weight", "bias"):
                names[f"{ours}.trunk.{at}.{kind}"] = (f"{theirs}.{2 * index}.{kind}", "same")

    for ours, theirs in (("critics", "critic"), ("targets", "critic_target")):
        mixture(f"{ours}.0.encoder", f"{theirs}.encoder", experts=True)
        for i in range(2):
            head(f"{ours}.{i}.head", f"{theirs}.Q{i + 1}.model")
    mixture("actor.mixture", "actor.encoder", experts=False)
    head("actor.head", "actor.model")
    return names


NAME_MAPS = {"mhsac": lambda agent: mlp_names(agent, multi_head=True),
             "mtsac": lambda agent: mlp_names(agent, multi_head=False, one_hot=True),
             "sac": lambda agent: mlp_names(agent, multi_head=False),
             "care": care_names,
             "pcgrad": lambda agent: mlp_names(agent, multi_head=False, one_hot=True),
             "anil": lambda agent: mlp_names(agent, multi_head=True),
             "film": lambda agent: mlp_names(agent, multi_head=False)}
# the one-hot task id fed to mtrl's networks as part of the observation
ONE_HOT_INPUT = {"mhsac": False, "mtsac": True, "care": False, "sac": False, "pcgrad": True,
                 "anil": False, "film": False}
MULTI_HEAD = frozenset({"mhsac", "anil"})  # mtrl's multi-headed Actor and QFunction
# ANIL's target stage: mtrl's actor trunk (its Sequential's first part) frozen
FROZEN = {"anil": ("actor.model.0.",)}
# SAC+FiLM: our tensors held at their start in the replay (the FiLM generators, zero,
# and the task embeddings), so that each network stays the plain MLP mtrl's runs
HELD_AT_START = {"film": (".embedding.", ".film.")}
# mtrl's config file of the run's SAC values (its builder, or the SAC agent it nests)
SAC_CONFIG = {"pcgrad": "pcgrad_state_sac.yaml"}
TIED = {"care": {  # mtrl names our named_parameters leave out: each is this one's tensor
    "actor.encoder.moe._model.{}": "critic.encoder.moe._model.{}"}}


def _swap_rows(weight, first: int, second: int):
    """Rows [a (first), b (second), rest] -> [a, rest, b]: our critic input's action
    block moved behind the one-hot, or (second = one-hot width) back."""
    import torch

    return torch.cat([weight[:first], weight[first + second:], weight[first:first + second]])


def to_theirs(tensor, how: str, spec: Any = None):
    if how == "transpose":
        return tensor.t()
    if how == "transpose_critic_input":
        return _swap_rows(tensor, spec.obs_dim, spec.action_dim).t()
    return tensor.unsqueeze(1) if how == "unsqueeze1" else tensor


def to_ours(tensor, how: str, spec: Any = None):
    if how == "transpose":
        return tensor.t()
    if how == "transpose_critic_input":
        return _swap_rows(tensor.t(), spec.obs_dim, spec.num_tasks)
    return tensor.squeeze(1) if how == "unsqueeze1" else tensor


def build_inputs(method: str) -> tuple[Any, Any, Any, dict[str, Any]]:
    """Our agent, batch and noise, and the child's input file contents (mtrl layout)."""
    import torch

    from taco_bench.runner import golden

    agent = golden.golden_agent(method, WEIGHT_SEED)
    batch = golden.golden_batch(agent, BATCH_SEED)
    noise = golden.golden_noise(batch, UPDATES, NOISE_SEED)
    names = NAME_MAPS[method](agent)
    ours = golden.agent_tensors(agent)
    held = HELD_AT_START.get(method, ())
    if set(names) != {name for name in ours if not any(h in name for h in held)}:
        raise SystemExit(f"{method}: the name map misses {sorted(set(ours) - set(names))}")
    cfg, spec = agent.config, agent.spec
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731 - [C, c, ...] -> [C c, ...]

    def observed(obs):
        """What mtrl's networks read as the observation: ours, or with the one-hot."""
        if not ONE_HOT_INPUT[method]:
            return flat(obs)
        one_hot = torch.eye(spec.num_tasks)[batch.chunk_task]  # [C, T]
        return flat(torch.cat([obs, one_hot[:, None].expand(*obs.shape[:2], -1)], -1))
    inputs = {
        "method": method,
        "state": {theirs: to_theirs(ours[name], how, spec).contiguous()
                  for name, (theirs, how) in names.items()},
        "batch": {
            "env_obs": observed(batch.obs), "action": flat(batch.action),
            "reward": flat(batch.reward).unsqueeze(1),
            "next_env_obs": observed(batch.next_obs),
            "not_done": 1.0 - flat(batch.terminated).unsqueeze(1),
            "task_obs": batch.chunk_task.repeat_interleave(batch.obs.shape[1]).unsqueeze(1),
        },
        "noise": [flat(draw) for draw in noise.flatten(0, 1)],  # in the order drawn
        "updates": UPDATES,
        "order_seed": ORDER_SEED,
        "sac_config": SAC_CONFIG.get(method, "state_sac.yaml"),
        "multi_head": method in MULTI_HEAD,
        "frozen": list(FROZEN.get(method, ())),
        "metadata": ({"tasks": list(spec.task_names), "embeddings": agent.metadata.tolist()}
                     if method == "care" else None),
        "shape": {"obs": spec.obs_dim + ONE_HOT_INPUT[method] * spec.num_tasks,
                  "action": spec.action_dim, "tasks": spec.num_tasks,
                  "hidden": list(cfg.hidden_sizes), "batch": cfg.batch_size,
                  "log_std_bounds": [cfg.log_std_min, cfg.log_std_max]},
    }
    if method == "care":  # mtrl's frozen embedding table: our metadata (a buffer of ours)
        inputs["state"]["task_encoder.embedding.0.weight"] = agent.metadata.clone()
    for tied, source in TIED.get(method, {}).items():  # the tied tensors under mtrl's names
        for key in [k for k in list(inputs["state"]) if k.startswith(source.format(""))]:
            inputs["state"][tied.format(key[len(source.format("")):])] = inputs["state"][key]
    digests = {"weights": golden.digest(ours), "batch": golden.digest(
        golden.batch_tensors(batch)), "noise": golden.digest({"noise": noise})}
    return agent, names, inputs, digests


def fixture(method: str, spec: Any, names: dict[str, tuple[str, str]],
            digests: dict[str, str], result: dict[str, Any]) -> dict[str, Any]:
    """The JSON fixture: mtrl's numbers, our layout's names, and where they came from."""
    from taco_bench.runner import golden

    after = {}
    for update, state in result["states"].items():
        after[str(update)] = {
            "params": {name: golden.summarise(to_ours(state[theirs], how, spec))
                       for name, (theirs, how) in sorted(names.items())},
            "temperatures": state["log_alpha"].exp().tolist(),
        }
    pcgrad = method == "pcgrad"
    agent_name = ("PCGrad Agent.update (mtrl/agent/pcgrad.py) over its SAC agent" if pcgrad
                  else "SAC Agent.update")
    draws = " and projection orders" if pcgrad else ""
    float32 = result.get("float32")
    extra = {}
    if float32 is not None:
        extra["float64"] = FLOAT64_SHIM
        extra["float32_run"] = {  # mtrl's update as it is, for its own rounding floor
            "updates": float32["updates"],
            "after": {str(u): {"params": {name: golden.summarise(to_ours(st[theirs], how, spec))
                                          for name, (theirs, how) in sorted(names.items())},
                               "temperatures": st["log_alpha"].exp().tolist()}
                      for u, st in float32["states"].items()}}
    return {
        **extra,
        "what": f"mtrl's {agent_name} on {method}'s MT10 shapes, from our initial "
                f"weights, batch{draws} and noise (see scripts/golden_mtrl.py)",
        "repository": MTRL_REPOSITORY,
        "commit": MTRL_COMMIT,
        "regenerate": REGENERATE,
        "shims": {**SHIMS, "hydra (import shim)": HYDRA_SHIM},
        # the rest of what the script does to drive mtrl (heads, one-hot, embeddings)
        "driven": __doc__[__doc__.index("How mtrl is driven"):].strip(),
        "agent_config": result["agent_config"],
        "inputs": {"method": method, "weight_seed": WEIGHT_SEED, "batch_seed": BATCH_SEED,
                   "noise_seed": NOISE_SEED, "updates": UPDATES, "digests": digests,
                   **({"order_seed": ORDER_SEED} if pcgrad else {})},
        **({"held_at_start": list(HELD_AT_START[method])} if method in HELD_AT_START else {}),
        # PCGrad: each call of mtrl's get_shuffled_task_indices (pcgrad.py:170-178), three
        # an update (critic, actor, temperature: sac.py:336,403,430), as it returns them:
        # [T - 1, T], row k the task each task is projected against at its k-th turn
        **({"orders": result["orders"]} if pcgrad else {}),
        "updates": result["updates"],
        "after": after,
        # mtrl's own draw of the initial weights: what init_scheme must match in law
        "mtrl_init": {name: result["init"][theirs] for name, (theirs, _) in sorted(names.items())
                      if theirs in result["init"]},
    }


def main(argv: list[str] | None = None) -> int:
    parser = common.parser(__doc__, "--mtrl", MTRL_REPOSITORY, MTRL_COMMIT,
                           "the Python of mtrl's environment (torch, hydra-core 1.0.5)",
                           python="--mtrl-python")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    args = common.parse(parser, "mtrl", argv)
    if args.side == "mtrl":
        run_mtrl(args.mtrl, args.inputs, args.result)
        return 0
    common.check_pinned(args.mtrl, MTRL_COMMIT)
    for method in args.methods:
        agent, names, inputs, digests = build_inputs(method)
        runs = {}
        for float64 in (False, True) if method in FLOAT64_METHODS else (False,):
            runs[float64] = common.run_child(args.mtrl_python, __file__, "mtrl",
                                             ["--mtrl", str(args.mtrl)],
                                             {**inputs, "float64": float64})
        result = runs[max(runs)]  # the float64 run where there is one
        if True in runs:
            if runs[True]["orders"] != runs[False]["orders"]:
                raise SystemExit(f"{method}: the two runs drew other projection orders")
            result["float32"] = {"updates": runs[False]["updates"],
                                 "states": runs[False]["states"]}
        common.write_fixture(args.out, f"mtrl-{method}",
                             fixture(method, agent.spec, names, digests, result),
                             f"{len(result['updates'])} updates")
    return 0


# -- mtrl's side: their Agent, their update ------------------------------------------------
def import_hydra() -> Any:
    import dataclasses

    original = dataclasses.dataclass

    def hashable(cls=None, /, **kwargs):
        kwargs.setdefault("unsafe_hash", True)
        return original(**kwargs) if cls is None else original(**kwargs)(cls)

    dataclasses.dataclass = hashable
    try:
        import hydra.utils
    finally:
        dataclasses.dataclass = original
    return hydra


def one_layer_heads() -> None:
    """mtrl's multi-head Actor and QFunction build each head with one layer, not two
    (see the module docstring)."""
    from mtrl.agent.components import actor, critic

    for cls in (actor.Actor, critic.QFunction):
        original = cls._make_head

        def make_head(self, *args, _original=original, **kwargs):
            kwargs["num_layers"] = 1
            return _original(self, *args, **kwargs)

        cls._make_head = make_head


def care_config(mtrl: Path, tasks: int, embeddings: Path, task_names: list[str],
                actor_optimizer: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the encoder config, the multitask config's task-encoder part) of mtrl's CARE run
    on MT10 (docs baseline.rst:188-210: the moe encoder in attention mode, 4 experts,
    the task encoder on pretrained embeddings), from its own files: the moe encoder
    (config/agent/components/metaworld_encoder.yaml:20-57) and the task encoder
    (metaworld_multitask.yaml:9-21), their interpolations filled as hydra would (the
    encoder's width encoder_feature_dim 50, state_sac.yaml:4); the embeddings are ours
    (the card's [[differences]]), written where mtrl reads them."""
    from omegaconf import OmegaConf

    conf = mtrl / "config" / "agent" / "components"
    encoders = OmegaConf.to_container(OmegaConf.load(conf / "metaworld_encoder.yaml"),
                                      resolve=False)
    moe = encoders["moe"]
    moe["encoder_cfg"]["feature_dim"] = 50
    moe["num_experts"] = 4  # baseline.rst: agent.encoder.moe.num_experts=4
    selection = moe["task_id_to_encoder_id_cfg"]
    selection["mode"] = "attention"  # baseline.rst: ...task_id_to_encoder_id_cfg.mode
    selection["num_envs"] = tasks
    selection = {"mode": "attention", "num_envs": tasks, "attention": selection["attention"]}
    moe["task_id_to_encoder_id_cfg"] = selection
    multitask = OmegaConf.to_container(OmegaConf.load(conf / "metaworld_multitask.yaml"),
                                       resolve=False)
    task_encoder = multitask["task_encoder_cfg"]
    model = task_encoder["model_cfg"]
    model["pretrained_embedding_cfg"] = {"should_use": True,  # baseline.rst
                                         "path_to_load_from": str(embeddings),
                                         "ordered_task_list": task_names}
    model["num_embeddings"] = tasks
    task_encoder["optimizer_cfg"] = actor_optimizer  # ${agent.optimizers.actor}
    return ({"type_to_select": "moe", "moe": moe},
            {"task_encoder_cfg": task_encoder, "actor_cfg": multitask["actor_cfg"]})


def agent_config(mtrl: Path, shape: dict[str, Any], multi_head: bool,
                 care: dict[str, Any] | None = None,
                 sac_config: str = "state_sac.yaml") -> dict[str, Any]:
    """mtrl's MT10 multi-headed SAC run (docs baseline.rst:97-116), or (``multi_head``
    false) its MT-SAC run (baseline.rst:76-95), from its own config files: the
    optimisers (config/agent/optimizers/metaworld_*.yaml), the SAC values
    (config/agent/state_sac.yaml builder), the actor's (metaworld_actor.yaml) but for
    num_layers, set to our network (see the module docstring; for mtsac's plain
    networks it is mtrl's own 3)."""
    from omegaconf import OmegaConf

    conf = mtrl / "config" / "agent"
    builder = OmegaConf.to_container(OmegaConf.load(conf / sac_config))["builder"]
    builder = builder.get("agent_cfg", builder)  # the PCGrad builder nests its SAC agent's
    actor = OmegaConf.to_container(OmegaConf.load(conf / "components" / "metaworld_actor.yaml"))
    optimizers = {part: OmegaConf.to_container(OmegaConf.load(
        conf / "optimizers" / f"metaworld_{part}.yaml")) for part in ("actor", "critic", "alpha")}
    if list(actor["log_std_bounds"]) != shape["log_std_bounds"]:
        raise SystemExit(f"mtrl's log_std_bounds {actor['log_std_bounds']} are not the card's")
    if set(shape["hidden"]) != {actor["hidden_dim"]}:
        raise SystemExit(f"our hidden sizes {shape['hidden']} are not mtrl's {actor['hidden_dim']}")
    tasks = shape["tasks"]
    conditioning = {"should_condition_model_on_task_info": False,
                    "should_condition_encoder_on_task_info": False,
                    "should_concatenate_task_info_with_encoder": False,
                    "moe_cfg": {"mode": "soft_modularization", "num_experts": 4,
                                "should_use": False}}
    multitask = {
        "num_envs": tasks, "should_use_disentangled_alpha": True,
        "should_use_task_encoder": False, "should_use_multi_head_policy": multi_head,
        "should_use_disjoint_policy": False,
        "multi_head_policy_cfg": {"mask_cfg": {"num_tasks": tasks, "num_eval_episodes": 1,
                                               "batch_size": shape["batch"]}},
        "actor_cfg": conditioning, "critic_cfg": conditioning,
    }
    encoder = {"type_to_select": "identity",
               "identity": {"type": "identity", "feature_dim": shape["obs"]}}
    if care is not None:  # CARE: the moe encoder, the task encoder, its conditioning
        encoder, task_part = care_config(mtrl, tasks, care["path"], care["tasks"],
                                         optimizers["actor"])
        conditioning = {**task_part.pop("actor_cfg"), "moe_cfg": conditioning["moe_cfg"]}
        multitask.update(task_part, should_use_task_encoder=True, actor_cfg=conditioning,
                         critic_cfg=conditioning)
    # build_mlp's num_layers n makes n + 1 Linear layers (utils.py:105-128): our hidden
    # layers, and the output layer too unless the heads are it
    trunk_layers = len(shape["hidden"]) - 1 if multi_head else len(shape["hidden"])
    components = {"hidden_dim": actor["hidden_dim"], "num_layers": trunk_layers,
                  "encoder_cfg": encoder, "multitask_cfg": multitask}
    sac = {key: builder[key] for key in ("discount", "init_temperature", "actor_update_freq",
                                         "critic_tau", "critic_target_update_freq",
                                         "encoder_tau")}
    return {
        "actor_cfg": {"_target_": actor["_target_"], "log_std_bounds": actor["log_std_bounds"],
                      **components},
        "critic_cfg": {"_target_": "mtrl.agent.components.critic.Critic", **components},
        "multitask_cfg": multitask,
        "actor_optimizer_cfg": optimizers["actor"],
        "critic_optimizer_cfg": optimizers["critic"],
        "alpha_optimizer_cfg": optimizers["alpha"],
        **sac,
    }


class FixedBatchBuffer:
    """mtrl's replay buffer as its update uses it: ``sample()`` gives the one batch."""

    def __init__(self, sample: Any):
        self._sample = sample

    def sample(self, index: Any = None) -> Any:
        return self._sample


class KeptLog:
    """What ``Agent.update`` logs (``logger.log(key, value, step)``), kept per step."""

    def __init__(self):
        self.values: dict[str, float] = {}

    def log(self, key: str, value: Any, step: int, n: int = 1) -> None:
        self.values[key] = float(value.item() if hasattr(value, "item") else value)


def run_mtrl(mtrl: Path, inputs_path: Path, result_path: Path) -> None:
    """In mtrl's environment: their Agent from our weights, their update, its numbers."""
    import numpy as np
    import torch

    inputs = torch.load(inputs_path)
    shape = inputs["shape"]
    with tempfile.TemporaryDirectory() as shims:
        common.install_shims(Path(shims), SHIMS)
        sys.path.insert(0, str(mtrl))
        hydra = import_hydra()
        one_layer_heads()
        from mtrl.agent.sac import Agent
        from mtrl.replay_buffer import ReplayBufferSample
        from omegaconf import OmegaConf

        care = None
        if inputs["metadata"] is not None:  # CARE's task embeddings, where mtrl reads them
            path = Path(shims) / "embeddings.json"
            meta = inputs["metadata"]
            path.write_text(json.dumps(dict(zip(meta["tasks"], meta["embeddings"]))))
            care = {"path": path, "tasks": meta["tasks"]}
        config = agent_config(mtrl, shape, inputs["multi_head"], care, inputs["sac_config"])
        components = ("actor", "critic", "critic_target") + (
            ("task_encoder",) if care else ())

        pcgrad = inputs["method"] == "pcgrad"

        def make_agent() -> tuple[Any, Any]:
            """(what ``update`` is called on, the SAC agent holding the networks): mtrl's
            PCGrad agent wraps its SAC agent (pcgrad.py:85-116, wrapper.py:55-61) from
            the SAC config as pcgrad_state_sac.yaml nests it under agent_cfg."""
            kwargs = {key: OmegaConf.create(value) if isinstance(value, dict) else value
                      for key, value in config.items()}
            common = {"env_obs_shape": [shape["obs"]], "action_shape": [shape["action"]],
                      "action_range": (-1, 1), "device": torch.device("cpu")}
            if not pcgrad:
                core = Agent(**common, **kwargs)
                return core, core
            from mtrl.agent.pcgrad import Agent as PCGradAgent

            wrapper = PCGradAgent(**common, multitask_cfg=kwargs["multitask_cfg"],
                                  agent_cfg=OmegaConf.create(
                                      {"_target_": "mtrl.agent.sac.Agent", **config}))
            return wrapper, wrapper.agent

        torch.manual_seed(0)  # mtrl's own initialisation, for its statistics
        _, fresh = make_agent()
        init = {f"{component}.{name}": {"std": tensor.std().item() if tensor.numel() > 1
                                        else 0.0,
                                        "max_abs": tensor.abs().max().item(),
                                        "all_zero": bool((tensor == 0).all())}
                for component in components if component != "critic_target"
                for name, tensor in getattr(fresh, component).state_dict().items()
                if tensor.is_floating_point()}
        float64 = inputs.get("float64", False)
        if float64:  # the same update in double precision (see FLOAT64_SHIM)
            torch.set_default_dtype(torch.float64)
            float64_task_losses()
        updater, agent = make_agent()
        for component in components:
            prefix = component + "."
            getattr(agent, component).load_state_dict(
                {name[len(prefix):]: tensor for name, tensor in inputs["state"].items()
                 if name.startswith(prefix)}, strict=True)
        with torch.no_grad():
            agent.log_alpha.copy_(inputs["state"]["log_alpha"])
        if float64:  # made from a float32 numpy list (sac.py:73-80); the optimiser's own
            agent.log_alpha.data = agent.log_alpha.data.double()
        for component in components:  # ANIL: the trunk gets no gradient, so Adam skips it
            for name, param in getattr(agent, component).named_parameters():
                if any(f"{component}.{name}".startswith(f) for f in inputs["frozen"]):
                    param.requires_grad_(False)

        norms: dict[str, float] = {}
        for part, optimizer in (("critic", agent.critic_optimizer),
                                ("actor", agent.actor_optimizer),
                                ("alpha", agent.log_alpha_optimizer),
                                *((("task_encoder", agent.task_encoder_optimizer),)
                                  if care else ())):
            optimizer.step = common.recording_step(optimizer, part, norms)

        draws = iter(inputs["noise"])

        def fed_randn_like(tensor, *args, **kwargs):
            draw = next(draws)
            assert draw.shape == tensor.shape, (draw.shape, tensor.shape)
            return draw.to(tensor.dtype)

        torch.randn_like = fed_randn_like  # mtrl's actor draws its noise so (actor.py:429)
        orders: list[list[list[int]]] = []  # PCGrad's shuffles, in the order drawn
        if pcgrad:
            # a seeded generator where mtrl makes an unseeded one (pcgrad.py:114), and each
            # call's draw kept: the fixture feeds them to our projection
            updater._rng = np.random.default_rng(inputs["order_seed"])
            shuffle = updater.get_shuffled_task_indices

            def kept_shuffle(num_tasks: int) -> Any:
                drawn = shuffle(num_tasks=num_tasks)
                orders.append(drawn.tolist())
                return drawn

            updater.get_shuffled_task_indices = kept_shuffle
        sample = ReplayBufferSample(**{
            key: value.double() if float64 and value.is_floating_point() else value
            for key, value in inputs["batch"].items()}, buffer_index=None)
        buffer = FixedBatchBuffer(sample)
        updates, states = [], {}
        for step in range(1, inputs["updates"] + 1):
            log = KeptLog()
            updater.update(buffer, log, step)
            updates.append({"losses": {"critic": log.values["train/critic_loss"],
                                       "actor": log.values["train/actor_loss"],
                                       "alpha": log.values["train/alpha_loss"]},
                            "grad_norms": dict(norms)})
            if step in RECORDED:
                states[step] = {
                    **{f"{c}.{n}": t.detach().clone() for c in components
                       for n, t in getattr(agent, c).state_dict().items()},
                    "log_alpha": agent.log_alpha.detach().clone()}
        if next(draws, None) is not None:
            raise SystemExit("mtrl's update drew fewer noise tensors than the fixture holds")
        del hydra
        # the config as the fixture keeps it: without this run's temporary folder
        stored = json.loads(json.dumps(config, default=str).replace(shims, "<temporary>"))
    torch.save({"updates": updates, "states": states, "init": init,
                "agent_config": stored, "orders": orders}, result_path)


def float64_task_losses() -> None:
    """For the double-precision run: mtrl's per-task mean losses (grad_manipulation.py:
    89-110), their sums made in the loss's dtype where mtrl's are float32 zeros
    (``dtype=torch.float``, line 105-107), which ``scatter_add_`` refuses to add a
    float64 loss into. The same sums and means otherwise."""
    import torch
    from mtrl.agent import grad_manipulation

    def task_loss(self, loss, env_metadata):
        tasks = int(env_metadata.unique_env_index.max().item() + 1)
        total = torch.zeros((tasks, 1), dtype=loss.dtype, device=loss.device).scatter_add_(
            0, env_metadata.env_index, loss)[env_metadata.unique_env_index.squeeze(1)]
        return total / env_metadata.env_index_count.to(loss.dtype).unsqueeze(1)

    grad_manipulation.Agent._convert_loss_into_task_loss = task_loss


if __name__ == "__main__":
    sys.exit(main())
