"""Golden updates from RchalYang/Soft-Module's ``MTSAC.update(batch)``, as test data.

Our code builds the soft-module agent's initial weights, a task-grouped MT10 batch of
the card's 1280 (128 per task) and every update's noise draws from seeds
(``taco_bench/runner/golden.py``); this script loads those weights into the official
code's own networks (``torchrl/networks/nets.py`` ``ModularGatedCascadeCondNet``, the
policy ``torchrl/policies/continuous_policy.py``
``ModularGuassianGatedCascadeCondContPolicy``), built as its MT10 starter builds them
(``starter/mt_para_mtsac_modular_gated_cas.py:64-92``) from its own MT10 config
(``meta_config/mt10/modular_2_2_2_256_reweight_rand.json``), into its own ``MTSAC``
(``torchrl/algo/off_policy/mt_sac.py``, built as the starter's lines 134-141 do), runs
its ``update(batch)`` 10 times on the batch in the layout its replay buffer samples
(``torchrl/replay_buffers/shared/base.py:77-88`` with ``reshape=False``: ``[128, T,
...]``, column t task t), and writes ``tests/data/golden/soft-module.json``: each
update's losses as the code logs them (critic: qf1_loss + qf2_loss; actor: policy_loss;
alpha: Alpha_loss, mt_sac.py:237-240), each network's gradient norm before its clip
(what ``clip_grad_norm_`` returns, mt_sac.py:213-225) and as its optimiser stepped on
it, and after updates 1 and 10 every parameter (per-tensor sum, L2 norm and fixed
slices, in our layout) and the temperatures; and, from a fresh draw of the code's own
initialisation (``torch.manual_seed(0)``, as the starter seeds), each tensor's law.
``tests/test_golden_soft_module.py`` replays it with our update. The official code never
enters this repository: it runs from the checkout given, in its own virtual environment,
in a child process that imports nothing of ours but ``scripts/golden_common.py`` (the
standard library alone).

Fetch Soft-Module at the pinned commit and make its environment, outside the
repository (the code needs only torch and numpy for an update)::

    git clone https://github.com/RchalYang/Soft-Module /work/scratch/soft-module
    git -C /work/scratch/soft-module checkout e6d7c8ad362a6b950632236322356da742dc838c
    python3.11 -m venv /work/scratch/soft-module-venv
    /work/scratch/soft-module-venv/bin/pip install torch==2.13.0 numpy

Regenerate the fixture (from the repository root, with the project's environment)::

    .venv/bin/python scripts/golden_soft_module.py --soft-module /work/scratch/soft-module \
        --python /work/scratch/soft-module-venv/bin/python --out tests/data/golden

How Soft-Module is driven (the shims below are all the script adds; ``SHIMS`` holds them):

* a stub ``gym`` package: ``torchrl/algo/rl_algo.py:10,40`` imports gym and tests
  ``isinstance(env.action_space, gym.spaces.Box)``; ``twin_sac_q.py:65`` reads the
  action space's shape for the target entropy (-|A|). A stub env holds that Box; no env
  is ever stepped;
* no collector, replay buffer or logger (``None``: ``update(batch)`` touches none of
  them), and a temporary ``save_dir`` (``rl_algo.py:70-72`` makes it);
* the noise: ``TanhNormal.rsample`` draws ``Normal(0, 1).sample()``
  (``torchrl/policies/distribution.py:60-71``), which calls ``torch.normal``; that is
  replaced by the fixture's draws, in the order the update draws them: the current
  observations' actions first (mt_sac.py:74-81), then the next ones' (mt_sac.py:129-141);
* the batch: ours, moved to the code's ``[per task, task, ...]`` layout, its one-hot
  task as ``embedding_inputs`` (the starter's example_dict, ``env.active_task_one_hot``)
  and no ended episodes: the code has no terminal mask (mt_sac.py:166-168; Meta-World
  never terminates), so the batch both updates see has ``terminated`` all 0.
Everything else is the code's as it is: its networks' forward passes, its log-std clamp
and log-prob, its losses, the temperature's step first, its reweighting, its clipping,
its three Adams, its Polyak.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:  # imported by its path (a test): golden_common stands beside it
    sys.path.append(HERE)
import golden_common as common  # noqa: E402

REPOSITORY = "RchalYang/Soft-Module"
COMMIT = "e6d7c8ad362a6b950632236322356da742dc838c"
CONFIG = "meta_config/mt10/modular_2_2_2_256_reweight_rand.json"
METHOD = "soft-module"
# Not mtrl's fixtures' (0, 1, 2): from those, after the first update, one current
# observation puts one unit of the actor's first layer at exactly 0.0 before its ReLU in
# the code's float32 (7.5e-9 in ours), so that unit's next gradient differs by that
# sample's share, which Adam carries into the actor (tests/test_golden_soft_module.py's
# docstring has the numbers). The batch and noise seeds 3 and 4 meet no such tie in 10
# updates; (1, 1, 2) meets one too.
WEIGHT_SEED, BATCH_SEED, NOISE_SEED = 0, 3, 4
UPDATES = 10
RECORDED = (1, 10)  # the updates after which every parameter is summarised
REGENERATE = ("python scripts/golden_soft_module.py --soft-module /work/scratch/soft-module "
              "--python /work/scratch/soft-module-venv/bin/python --out tests/data/golden")

# Written into a temporary folder at the front of the child's sys.path.
SHIMS: dict[str, str] = {
    "gym/__init__.py": (
        '"""Stub gym: the names Soft-Module\'s update path imports; no env is built."""\n'
        "from gym import spaces  # noqa: F401\n"),
    "gym/spaces/__init__.py": (
        "class Box:\n"
        "    def __init__(self, low, high, shape):\n"
        "        self.low, self.high, self.shape = low, high, tuple(shape)\n"),
}
OUR_PREFIX = {"actor": "pf", "critics.0": "qf1", "critics.1": "qf2",
              "targets.0": "target_qf1", "targets.1": "target_qf2"}


# -- our side: inputs from our code, the fixture from Soft-Module's numbers ---------------
def net_names(ours: str, theirs: str, net: Any) -> dict[str, tuple[tuple[str, ...], str]]:
    """Our SoftModularNet's tensor names -> (the official net's names, how the layout
    maps), for one network. nn.Linear layers are nn.Linear on both sides (``same``); our
    modules of a layer are one stacked ``[m, in, out]`` weight and ``[m, out]`` bias
    where the code has ``module_<layer>_<j>`` nn.Linear layers (``[out, in]``):
    transposed and stacked. The routing maps as nets.py:141-168 names them: layer 1's
    logits ``gating_weight_fc_0``, layer l's ``gating_weight_cond_fc_<l-1>`` and
    ``gating_weight_fc_<l-1>``, the last ``gating_weight_cond_last`` and
    ``gating_weight_last``."""
    names: dict[str, tuple[tuple[str, ...], str]] = {}

    def linear(our: str, their: str) -> None:
        for kind in ("weight", "bias"):
            names[f"{ours}.{our}.{kind}"] = ((f"{theirs}.{their}.{kind}",), "same")

    for index in range(len(net.base) // 2 + 1):  # Linear, ReLU, Linear: fc0, fc1
        linear(f"base.{2 * index}", f"base.fc{index}")
    linear("task_embedding", "em_base.fc0")
    for index in range(len(net.gating) // 2 + 1 if len(net.gating) else 0):
        linear(f"gating.{2 * index}", f"gating_fc_{index}")
    linear("route_first", "gating_weight_fc_0")
    last = len(net.route_conditions) - 1
    for index in range(len(net.route_conditions)):
        linear(f"route_conditions.{index}", "gating_weight_cond_last" if index == last
               else f"gating_weight_cond_fc_{index + 1}")
    for index in range(len(net.route_next)):
        linear(f"route_next.{index}", f"gating_weight_fc_{index + 1}")
    linear("route_last", "gating_weight_last")
    for layer in range(len(net.module_weights)):
        modules = range(net.num_modules)
        names[f"{ours}.module_weights.{layer}"] = (
            tuple(f"{theirs}.module_{layer}_{j}.weight" for j in modules), "modules_weight")
        names[f"{ours}.module_biases.{layer}"] = (
            tuple(f"{theirs}.module_{layer}_{j}.bias" for j in modules), "modules_bias")
    linear("head", "last")
    return names


def name_map(agent: Any) -> dict[str, tuple[tuple[str, ...], str]]:
    names: dict[str, tuple[tuple[str, ...], str]] = {"log_alpha": (("log_alpha",), "same")}
    for ours, theirs in OUR_PREFIX.items():
        names.update(net_names(ours, theirs, agent.nets.get_submodule(ours)))
    return names


def to_theirs(tensor, how: str) -> list:
    if how == "modules_weight":
        return [module.t() for module in tensor]
    if how == "modules_bias":
        return list(tensor)
    return [tensor]


def to_ours(tensors: list, how: str):
    import torch

    if how == "modules_weight":
        return torch.stack([t.t() for t in tensors])
    if how == "modules_bias":
        return torch.stack(tensors)
    return tensors[0]


def golden_inputs(agent: Any) -> tuple[Any, Any]:
    """The batch (with no ended episodes: the code has no terminal mask) and the noise
    both updates see."""
    import torch

    from taco_bench.runner import golden

    batch = golden.golden_batch(agent, BATCH_SEED)
    batch = dataclasses.replace(batch, terminated=torch.zeros_like(batch.terminated))
    return batch, golden.golden_noise(batch, UPDATES, NOISE_SEED)


def build_inputs() -> tuple[Any, dict, dict[str, Any], dict[str, str]]:
    """Our agent, the name map, the child's input file contents (the code's layout) and
    the inputs' digests."""
    import torch

    from taco_bench.runner import golden

    agent = golden.golden_agent(METHOD, WEIGHT_SEED)
    batch, noise = golden_inputs(agent)
    names = name_map(agent)
    ours = golden.agent_tensors(agent)
    if set(names) != set(ours):
        raise SystemExit(f"the name map misses {sorted(set(ours) ^ set(names))}")
    cfg, spec = agent.config, agent.spec
    state = {}
    for name, (theirs, how) in names.items():
        for their, tensor in zip(theirs, to_theirs(ours[name], how)):
            state[their] = tensor.contiguous().clone()
    column = lambda x: x.transpose(0, 1).contiguous().numpy()  # noqa: E731 - [C, c] -> [c, C]
    per = batch.obs.shape[1]
    one_hot = torch.eye(spec.num_tasks)[batch.chunk_task]  # [C, T]
    inputs = {
        "state": state,
        "batch": {
            "obs": column(batch.obs), "acts": column(batch.action),
            "next_obs": column(batch.next_obs),
            "rewards": column(batch.reward.unsqueeze(-1)),
            "terminals": column(batch.terminated.unsqueeze(-1)),
            "task_idxs": column(batch.chunk_task[:, None, None].expand(-1, per, 1).float()),
            "embedding_inputs": column(one_hot[:, None].expand(-1, per, -1)),
        },
        # in the order the update draws them: the current observations', then the next
        "noise": [column(draw) for update in noise for draw in (update[1], update[0])],
        "updates": UPDATES,
        "shape": {"obs": spec.obs_dim, "action": spec.action_dim, "tasks": spec.num_tasks,
                  "batch": cfg.batch_size},
        "card": {"hidden_shapes": list(cfg.hidden_sizes), "num_layers": cfg.num_layers,
                 "num_modules": cfg.num_modules, "module_hidden": cfg.module_width,
                 "gating_hidden": cfg.gating_width, "num_gating_layers": cfg.gating_layers,
                 "plr": cfg.actor_lr, "qlr": cfg.critic_lr, "discount": cfg.discount,
                 "tau": cfg.tau, "batch_size": cfg.batch_size,
                 "temp_reweight": cfg.reweight_by_temperature},
    }
    digests = {"weights": golden.digest(ours),
               "batch": golden.digest(golden.batch_tensors(batch)),
               "noise": golden.digest({"noise": noise})}
    return agent, names, inputs, digests


def fixture(names: dict, digests: dict[str, str], result: dict[str, Any]) -> dict[str, Any]:
    """The JSON fixture: the code's numbers, our layout's names, and where they came from."""
    from taco_bench.runner import golden

    after = {}
    for update, state in result["states"].items():
        after[str(update)] = {
            "params": {name: golden.summarise(to_ours([state[t] for t in theirs], how))
                       for name, (theirs, how) in sorted(names.items())},
            "temperatures": state["log_alpha"].exp().tolist(),
        }
    init = {}
    for name, (theirs, how) in sorted(names.items()):
        if all(t in result["init"] for t in theirs):
            tensor = to_ours([result["init"][t] for t in theirs], how)
            flat = tensor.double().flatten()
            init[name] = {"std": flat.std().item() if flat.numel() > 1 else 0.0,
                          "max_abs": flat.abs().max().item(),
                          "constant": flat[0].item() if flat.numel() > 1
                          and bool((flat == flat[0]).all()) else None}
    return {
        "what": "Soft-Module's MTSAC.update(batch) on soft-module's MT10 shapes, from our "
                "initial weights, batch and noise (see scripts/golden_soft_module.py)",
        "repository": REPOSITORY,
        "commit": COMMIT,
        "regenerate": REGENERATE,
        "shims": SHIMS,
        "driven": __doc__[__doc__.index("How Soft-Module is driven"):].strip(),
        "agent_config": result["agent_config"],
        "inputs": {"method": METHOD, "weight_seed": WEIGHT_SEED, "batch_seed": BATCH_SEED,
                   "noise_seed": NOISE_SEED, "updates": UPDATES, "terminated": "all 0",
                   "digests": digests},
        "updates": result["updates"],
        "after": after,
        # the code's own draw of the initial weights: what init_scheme must match in law
        "official_init": init,
    }


def main(argv: list[str] | None = None) -> int:
    parser = common.parser(__doc__, "--soft-module", REPOSITORY, COMMIT,
                           "the Python of Soft-Module's environment (torch, numpy)")
    args = common.parse(parser, "official", argv)
    if args.side == "official":
        run_official(args.soft_module, args.inputs, args.result)
        return 0
    common.check_pinned(args.soft_module, COMMIT)
    _, names, inputs, digests = build_inputs()
    result = common.run_child(args.python, __file__, "official",
                              ["--soft-module", str(args.soft_module)], inputs)
    common.write_fixture(args.out, METHOD, fixture(names, digests, result),
                         f"{len(result['updates'])} updates")
    return 0


# -- Soft-Module's side: their networks, their MTSAC, their update -------------------------
def run_official(root: Path, inputs_path: Path, result_path: Path) -> None:
    """In Soft-Module's environment: its networks from our weights, its update, its
    numbers."""
    import numpy as np
    import torch

    inputs = torch.load(inputs_path, weights_only=False)
    shape = inputs["shape"]
    params = json.loads((root / CONFIG).read_text())
    with tempfile.TemporaryDirectory() as shims:
        common.install_shims(Path(shims), SHIMS)
        sys.path.insert(0, str(root))
        import gym
        import torchrl.networks as networks
        import torchrl.policies as policies
        from torchrl.algo import MTSAC

        net = dict(params["net"], base_type=networks.MLPBase)  # the starter's line 64
        mine = inputs["card"]
        for key in ("hidden_shapes", "num_layers", "num_modules", "module_hidden",
                    "gating_hidden", "num_gating_layers"):
            if net[key] != mine[key]:
                raise SystemExit(f"the card's {key} {mine[key]} is not the code's {net[key]}")
        for key in ("plr", "qlr", "temp_reweight"):
            if params["sac"][key] != mine[key]:
                raise SystemExit(f"the card's {key} {mine[key]} is not the code's")
        general = params["general_setting"]
        for key in ("discount", "tau", "batch_size"):
            if general[key] != mine[key]:
                raise SystemExit(f"the card's {key} {mine[key]} is not the code's")

        def networks_of_the_starter():
            """pf, qf1, qf2 as starter/mt_para_mtsac_modular_gated_cas.py:74-92 builds them."""
            pf = policies.ModularGuassianGatedCascadeCondContPolicy(
                input_shape=shape["obs"], em_input_shape=shape["tasks"],
                output_shape=2 * shape["action"], **net)
            qf1, qf2 = (networks.FlattenModularGatedCascadeCondNet(
                input_shape=shape["obs"] + shape["action"], em_input_shape=shape["tasks"],
                output_shape=1, **net) for _ in range(2))
            return pf, qf1, qf2

        torch.manual_seed(0)  # the code's own initialisation (the starter seeds it), for its law
        init = {}
        for prefix, module in zip(("pf", "qf1", "qf2"), networks_of_the_starter()):
            init.update({f"{prefix}.{name}": tensor.detach().clone()
                         for name, tensor in module.state_dict().items()})

        class Env:  # all the update's algorithm reads of an env: its action space
            action_space = gym.spaces.Box(-1.0, 1.0, (shape["action"],))

        pf, qf1, qf2 = networks_of_the_starter()
        agent = MTSAC(pf=pf, qf1=qf1, qf2=qf2, task_nums=shape["tasks"], **params["sac"],
                      **{**general, "env": Env(), "logger": None, "device": torch.device("cpu"),
                         "replay_buffer": None, "collector": None, "save_dir": shims})
        modules = {"pf": agent.pf, "qf1": agent.qf1, "qf2": agent.qf2,
                   "target_qf1": agent.target_qf1, "target_qf2": agent.target_qf2}
        for prefix, module in modules.items():
            module.load_state_dict({name[len(prefix) + 1:]: tensor
                                    for name, tensor in inputs["state"].items()
                                    if name.startswith(prefix + ".")}, strict=True)
        with torch.no_grad():
            agent.log_alpha.copy_(inputs["state"]["log_alpha"])

        stepped: dict[str, float] = {}
        for part, optimizer in (("actor", agent.pf_optimizer), ("critic0", agent.qf1_optimizer),
                                ("critic1", agent.qf2_optimizer),
                                ("alpha", agent.alpha_optimizer)):
            optimizer.step = common.recording_step(optimizer, part, stepped)

        draws = iter(inputs["noise"])
        drawn = torch.normal

        def fed_normal(mean, std, *args, **kwargs):
            """TanhNormal.rsample's Normal(0, 1).sample(): the fixture's next draw."""
            draw = next(draws)
            assert draw.shape == tuple(mean.shape), (draw.shape, mean.shape)
            return torch.from_numpy(draw.copy())

        torch.normal = fed_normal
        updates, states = [], {}
        try:
            for step in range(1, inputs["updates"] + 1):
                stepped.clear()
                info = agent.update(inputs["batch"])
                updates.append({
                    "losses": {"critic": info["Training/qf1_loss"] + info["Training/qf2_loss"],
                               "actor": info["Training/policy_loss"],
                               "alpha": info["Alpha_loss"]},
                    # as each of our optimisers steps: the two Qs' Adams are our critic's
                    "grad_norms": {"actor": stepped["actor"],
                                   "critic": float(np.hypot(stepped["critic0"],
                                                            stepped["critic1"])),
                                   "alpha": stepped["alpha"]},
                    # what clip_grad_norm_ returned: each network's norm before its clip
                    "clip_norms": {"actor": info["Training/pf_norm"],
                                   "critic0": info["Training/qf1_norm"],
                                   "critic1": info["Training/qf2_norm"]},
                    "critic_losses": [info["Training/qf1_loss"], info["Training/qf2_loss"]],
                })
                if step in RECORDED:
                    states[step] = {
                        **{f"{prefix}.{name}": tensor.detach().clone()
                           for prefix, module in modules.items()
                           for name, tensor in module.state_dict().items()},
                        "log_alpha": agent.log_alpha.detach().clone()}
        finally:
            torch.normal = drawn
        if next(draws, None) is not None:
            raise SystemExit("the update drew fewer noise tensors than the fixture holds")
        config = {"net": params["net"], "sac": params["sac"], "general_setting": general,
                  "config_file": CONFIG, "target_entropy": agent.target_entropy,
                  "torch": str(torch.__version__)}
    torch.save({"updates": updates, "states": states, "init": init,
                "agent_config": config}, result_path)


if __name__ == "__main__":
    sys.exit(main())
