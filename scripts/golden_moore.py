"""A golden update from MOORE's own ``MTSAC.fit`` (AhmedMagdyHendawy/MOORE), as test data.

Our code builds the moore card's initial weights, a task-grouped MT10 batch (128
transitions of each of the 10 tasks: the card's 1280) and every update's noise draws
from seeds (``taco_bench/runner/golden.py``). This script converts those weights into
MOORE's parameter layout, loads them into MOORE's own ``MTSAC`` agent and its MOORE
networks (``MetaworldSACMixtureMHActorNetwork`` / ``...CriticNetwork`` with
``orthogonal``: k experts, Gram-Schmidt, task weights, tanh, a head per task), built
as its MT10 run script builds them, and runs its ``fit`` 10 times on mushroom-rl 1.9.2
(the version MOORE's environment file pins), each time on the same batch served by
per-task replay stubs and with our noise fed to its Gaussian's ``rsample``. It writes
``tests/data/golden/moore.json``: each update's losses (critic, actor, alpha) and each
network's gradient norm as its optimiser stepped on it, after updates 1 and 10 every
parameter (per-tensor sum, L2 norm and fixed slices, in our layout) and the
temperatures, and the law of MOORE's own initialisation. ``tests/test_golden_moore.py``
replays it with our update. MOORE's code never enters this repository: it runs from
the checkout given, in its own virtual environment, in a child process that imports
nothing of ours but ``scripts/golden_common.py`` (the standard library alone).

Fetch MOORE at the pinned commit and make its environment, outside the repository
(MOORE's moore_metaworld.yml pins Python 3.8, torch 2.0.1, numpy 1.24.4 and
opencv-python 4.8.0.76; Python 3.11 and torch 2.13 run its update unchanged)::

    git clone https://github.com/AhmedMagdyHendawy/MOORE /work/scratch/moore
    git -C /work/scratch/moore checkout a7550c5bbda7c8be760270db655fb16a8f95f39d
    python3.11 -m venv /work/scratch/moore-venv
    /work/scratch/moore-venv/bin/pip install torch==2.13.0 numpy==1.24.4 scipy==1.10.1 \\
        scikit-learn==1.3.2 tqdm pygame opencv-python-headless==4.8.0.76
    /work/scratch/moore-venv/bin/pip install --no-deps mushroom-rl==1.9.2

Regenerate the fixture (from the repository root, with the project's environment)::

    .venv/bin/python scripts/golden_moore.py --moore /work/scratch/moore \\
        --python /work/scratch/moore-venv/bin/python --out tests/data/golden

How MOORE is driven (nothing of its code or of mushroom-rl's is changed):

* the agent is MOORE's ``MTSAC`` with the arguments of its MT10 run
  (run/metaworld/run_metaworld_mt10_mhsac_mt_moore.sh, parsed by its own
  moore/utils/argparser.py, 4 experts, seed 0), its approximator and optimiser dicts
  built as run_metaworld_sac_mt.py:97-178 builds them, on the CPU (``--use_cuda`` off);
  its ``mdp_info`` is a MushroomRL ``MDPInfo`` of Meta-World's spaces (39 observation
  dims, 4 actions in [-1, 1]) and the run's gamma and horizon, no environment built;
* its 10 replay memories (mtsac.py:56) are stubs, always initialised and holding more
  than ``warmup_transitions`` (so every fit trains the actor, mtsac.py:81,109), whose
  ``get(128)`` returns task i's chunk of our batch as MushroomRL's ``ReplayMemory.get``
  returns a Meta-World run's samples: float64 states and rewards (Meta-World's
  observations and rewards), float32 actions (the policy's), bool absorbing; ``fit`` is
  given an empty dataset (nothing to add);
* our noise: torch.distributions.normal's ``_standard_normal``, which ``Normal.rsample``
  draws from (sac.py:133), returns the fixture's draws in the order fit makes them:
  the current observations' actions first (mtsac.py:110), then the next observations'
  (mtsac.py:155);
* what fit does not return is read where MOORE computes it: the actor loss is the value
  of its own ``_loss`` (mtsac.py:111,124-133), the temperature loss the value its own
  ``_update_alpha`` returns (mtsac.py:113,135-141), each critic's loss the ``loss_fit``
  MushroomRL's ``TorchApproximator.fit`` keeps (the critic loss is the sum of the two
  critics' MSE, as ours sums them); each optimiser's ``step`` first notes the global
  norm of the gradients it steps on (the critic's: both critics' Adams together).
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Any

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:  # imported by its path (a test): golden_common stands beside it
    sys.path.append(HERE)
import golden_common as common  # noqa: E402

MOORE_REPOSITORY = "AhmedMagdyHendawy/MOORE"
MOORE_COMMIT = "a7550c5bbda7c8be760270db655fb16a8f95f39d"
MUSHROOM = "mushroom-rl==1.9.2"
RUN_SCRIPT = "run/metaworld/run_metaworld_mt10_mhsac_mt_moore.sh"
METHOD = "moore"
WEIGHT_SEED, BATCH_SEED, NOISE_SEED = 0, 1, 2
UPDATES = 10
RECORDED = (1, 10)  # the updates after which every parameter is summarised
REGENERATE = ("python scripts/golden_moore.py --moore /work/scratch/moore "
              "--python /work/scratch/moore-venv/bin/python --out tests/data/golden")
COMPONENTS = ("actor", "critic.0", "critic.1", "target.0", "target.1")
OURS = {"actor": "actor", "critic.0": "critics.0", "critic.1": "critics.1",
        "target.0": "targets.0", "target.1": "targets.1"}


# -- the two layouts ------------------------------------------------------------------------
# Ours (nn/moore.py OrthogonalExperts): weights.i [k, in, out], biases.i [k, out],
# task_weights.weight [k, T], heads.weight [T, in, out], heads.bias [T, out].
# MOORE's (networks_sac.py:198-262, mixture_layers.py:67-91): expert e's layer i is
# _h.1.model_layers.e.backbone_layer_i ([out, in] and [out]), the task encoder
# _task_encoder.weight [k, T], task c's head _output_heads.c.head_c_out ([out, in], [out]).
def to_theirs(ours: dict[str, Any], experts: int, tasks: int) -> dict[str, dict[str, Any]]:
    """Our named tensors -> each MOORE network's state dict (COMPONENTS)."""
    states: dict[str, dict[str, Any]] = {}
    for component, prefix in OURS.items():
        state: dict[str, Any] = {}
        layer = 0
        while f"{prefix}.weights.{layer}" in ours:
            weight, bias = ours[f"{prefix}.weights.{layer}"], ours[f"{prefix}.biases.{layer}"]
            for e in range(experts):
                at = f"_h.1.model_layers.{e}.backbone_layer_{layer}"
                state[f"{at}.weight"] = weight[e].t().contiguous()
                state[f"{at}.bias"] = bias[e].clone()
            layer += 1
        state["_task_encoder.weight"] = ours[f"{prefix}.task_weights.weight"].clone()
        for c in range(tasks):
            state[f"_output_heads.{c}.head_{c}_out.weight"] = (
                ours[f"{prefix}.heads.weight"][c].t().contiguous())
            state[f"_output_heads.{c}.head_{c}_out.bias"] = ours[f"{prefix}.heads.bias"][c].clone()
        states[component] = state
    return states


def to_ours(states: dict[str, dict[str, Any]], experts: int, tasks: int) -> dict[str, Any]:
    """Each MOORE network's state dict -> our named tensors (the inverse of to_theirs)."""
    import torch

    ours: dict[str, Any] = {}
    for component, prefix in OURS.items():
        state = states[component]
        layer = 0
        while f"_h.1.model_layers.0.backbone_layer_{layer}.weight" in state:
            at = [f"_h.1.model_layers.{e}.backbone_layer_{layer}" for e in range(experts)]
            ours[f"{prefix}.weights.{layer}"] = torch.stack([state[f"{a}.weight"].t()
                                                             for a in at])
            ours[f"{prefix}.biases.{layer}"] = torch.stack([state[f"{a}.bias"] for a in at])
            layer += 1
        ours[f"{prefix}.task_weights.weight"] = state["_task_encoder.weight"]
        heads = [f"_output_heads.{c}.head_{c}_out" for c in range(tasks)]
        ours[f"{prefix}.heads.weight"] = torch.stack([state[f"{h}.weight"].t() for h in heads])
        ours[f"{prefix}.heads.bias"] = torch.stack([state[f"{h}.bias"] for h in heads])
    return ours


# -- our side: inputs from our code, the fixture from MOORE's numbers --------------------
def build_inputs() -> tuple[Any, dict[str, Any], dict[str, str]]:
    """Our agent, the child's input file contents (MOORE's layout) and the digests."""
    from taco_bench.runner import golden

    agent = golden.golden_agent(METHOD, WEIGHT_SEED)
    batch = golden.golden_batch(agent, BATCH_SEED)
    noise = golden.golden_noise(batch, UPDATES, NOISE_SEED)
    cfg, spec = agent.config, agent.spec
    ours = golden.agent_tensors(agent)
    states = to_theirs(ours, cfg.num_experts, spec.num_tasks)
    if set(to_ours(states, cfg.num_experts, spec.num_tasks)) | {"log_alpha"} != set(ours):
        raise SystemExit("the layout map does not cover our moore agent's tensors")
    # each update's draws in the order MOORE's fit makes them: the current observations'
    # (noise[u, 1], the actor's) first, then the next observations' (noise[u, 0])
    draws = [noise[u, i].reshape(-1, spec.action_dim) for u in range(UPDATES) for i in (1, 0)]
    inputs = {
        "states": states,
        "log_alpha": ours["log_alpha"].clone(),
        "chunks": [{"state": batch.obs[i], "action": batch.action[i],
                    "reward": batch.reward[i], "next_state": batch.next_obs[i],
                    "absorbing": batch.terminated[i] > 0.5}
                   for i in range(batch.obs.shape[0])],
        "noise": draws,
        "updates": UPDATES,
        "recorded": list(RECORDED),
        "card": {"batch_per_task": cfg.batch_size // spec.num_tasks,
                 "hidden": list(cfg.hidden_sizes), "experts": cfg.num_experts,
                 "actor_lr": cfg.actor_lr, "critic_lr": cfg.critic_lr,
                 "alpha_lr": cfg.alpha_lr, "discount": cfg.discount, "tau": cfg.tau,
                 "log_std_bounds": [cfg.log_std_min, cfg.log_std_max],
                 "obs": spec.obs_dim, "action": spec.action_dim, "tasks": spec.num_tasks},
    }
    digests = {"weights": golden.digest(ours),
               "batch": golden.digest(golden.batch_tensors(batch)),
               "noise": golden.digest({"noise": noise})}
    return agent, inputs, digests


def fixture(agent: Any, digests: dict[str, str], result: dict[str, Any]) -> dict[str, Any]:
    """The JSON fixture: MOORE's numbers, our layout's names, and where they came from."""
    from taco_bench.runner import golden

    experts, tasks = agent.config.num_experts, agent.spec.num_tasks
    after = {}
    for update, state in result["states"].items():
        tensors = {**to_ours(state["networks"], experts, tasks), "log_alpha": state["log_alpha"]}
        after[str(update)] = {
            "params": {name: golden.summarise(tensor) for name, tensor in sorted(tensors.items())},
            "temperatures": state["log_alpha"].exp().tolist(),
        }
    init = to_ours(result["init"], experts, tasks)
    return {
        "what": "MOORE's MTSAC.fit (AhmedMagdyHendawy/MOORE on mushroom-rl 1.9.2) on the moore "
                "card's MT10 shapes, from our initial weights, batch and noise (see "
                "scripts/golden_moore.py)",
        "repository": MOORE_REPOSITORY,
        "commit": MOORE_COMMIT,
        "library": MUSHROOM,
        "regenerate": REGENERATE,
        # no stub package or patched module: only replay memories and the noise source
        "shims": {"replay memories": STUB_MEMORY, "noise": FED_NOISE},
        "driven": __doc__[__doc__.index("How MOORE is driven"):].strip(),
        "agent_config": result["agent_config"],
        "inputs": {"method": METHOD, "weight_seed": WEIGHT_SEED, "batch_seed": BATCH_SEED,
                   "noise_seed": NOISE_SEED, "updates": UPDATES, "digests": digests},
        "updates": result["updates"],
        "after": after,
        # MOORE's own draw of the initial weights (torch seed 0): what init_scheme must
        # match in law, per tensor in our layout (k experts or T heads together)
        "moore_init": {name: {"std": tensor.std().item(), "max_abs": tensor.abs().max().item(),
                              "all_zero": bool((tensor == 0).all())}
                       for name, tensor in sorted(init.items()) if not name.startswith("targets")},
    }


def main(argv: list[str] | None = None) -> int:
    parser = common.parser(__doc__, "--moore", MOORE_REPOSITORY, MOORE_COMMIT,
                           f"the Python of MOORE's environment (torch, {MUSHROOM})")
    args = common.parse(parser, "moore", argv)
    if args.side == "moore":
        run_moore(args.moore, args.inputs, args.result)
        return 0
    common.check_pinned(args.moore, MOORE_COMMIT)
    agent, inputs, digests = build_inputs()
    result = common.run_child(args.python, __file__, "moore", ["--moore", str(args.moore)],
                              inputs)
    common.write_fixture(args.out, METHOD, fixture(agent, digests, result),
                         f"{len(result['updates'])} updates")
    return 0


# -- MOORE's side: its MTSAC, its networks, its fit ------------------------------------------
STUB_MEMORY = """\
class ChunkMemory:
    '''MOORE's per-task replay memory (moore/utils/replay_memory.py) as MTSAC.fit uses it:
    initialised, past warmup, get(n) giving this task's fixed chunk.'''

    def __init__(self, chunk, size):
        self._chunk, self.size, self.initialized = chunk, size, True

    def add(self, dataset):
        assert not dataset

    def get(self, n_samples):
        state, action, reward, next_state, absorbing = self._chunk
        assert n_samples == len(state), (n_samples, len(state))
        return state, action, reward, next_state, absorbing, np.zeros(len(state), bool)
"""
FED_NOISE = """\
torch.distributions.normal._standard_normal = fed(draws): each call returns the next
draw (its shape checked against the one asked for), cloned; the fixture holds exactly
the draws fit makes (two per update)."""


def _exec_stub() -> type:
    import numpy as np

    namespace: dict[str, Any] = {"np": np}
    exec(STUB_MEMORY, namespace)  # the class as the fixture stores it
    return namespace["ChunkMemory"]


def run_args(moore: Path, experts: int) -> Any:
    """The MT10 run's arguments, parsed by MOORE's own argparser from its run script."""
    sys.path.insert(0, str(moore))
    from moore.utils.argparser import argparser

    text = (moore / RUN_SCRIPT).read_text().replace("\\\n", " ")
    command = next(line for line in text.splitlines() if "run_metaworld_sac_mt.py" in line)
    words = shlex.split(command.replace("${N_EXPERTS}", str(experts)).replace("${SEED}", "0"))
    words = words[words.index("run_metaworld_sac_mt.py"):]
    argv, sys.argv = sys.argv, words  # its argparser parses sys.argv (argparser.py:109)
    try:
        return argparser()
    finally:
        sys.argv = argv


def run_moore(moore: Path, inputs_path: Path, result_path: Path) -> None:
    """In MOORE's environment: its MTSAC from our weights, its fit, its numbers."""
    import numpy as np
    import torch
    import torch.distributions.normal as normal_module
    import torch.nn.functional as F
    import torch.optim as optim

    inputs = torch.load(inputs_path)
    card = inputs["card"]
    args = run_args(moore, card["experts"])
    args.use_cuda = False  # the run script's --use_cuda: this update runs on the CPU
    import moore.utils.networks_sac as Network
    from moore.algorithms.actor_critic import MTSAC
    from mushroom_rl.core import MDPInfo
    from mushroom_rl.utils.spaces import Box

    ours = {"batch_size": card["batch_per_task"], "lr_actor": card["actor_lr"],
            "lr_critic": card["critic_lr"], "lr_alpha": card["alpha_lr"],
            "gamma": card["discount"], "tau": card["tau"],
            "log_std_min": card["log_std_bounds"][0], "log_std_max": card["log_std_bounds"][1],
            "n_experts": card["experts"], "actor_n_features": card["hidden"],
            "critic_n_features": card["hidden"]}
    for key, value in ours.items():
        if getattr(args, key) != value:
            raise SystemExit(f"MOORE's run has {key} = {getattr(args, key)!r}, our card {value!r}")
    tasks = card["tasks"]
    mdp_info = MDPInfo(Box(-np.inf, np.inf, shape=(card["obs"],)),
                       Box(-1.0, 1.0, shape=(card["action"],)), args.gamma, args.horizon)

    def params(network: str, features: list[int], input_shape: tuple[int, ...],
               output_shape: tuple[int, ...], **more: Any) -> dict[str, Any]:
        # run_metaworld_sac_mt.py:101-113 (the actor) and 150-164 (the critic)
        return dict(network=getattr(Network, network), n_features=features,
                    input_shape=input_shape, output_shape=output_shape,
                    use_cuda=args.use_cuda, n_contexts=tasks, activation=args.activation,
                    orthogonal=args.orthogonal, n_experts=args.n_experts,
                    agg_activation=args.agg_activation, **more)

    def make_agent() -> Any:
        actor_params = params(args.actor_network, args.actor_n_features,
                              mdp_info.observation_space.shape, mdp_info.action_space.shape,
                              shared_mu_sigma=args.shared_mu_sigma)
        critic_params = params(
            args.critic_network, args.critic_n_features,
            (card["obs"] + card["action"],), (1,),
            optimizer={"class": optim.Adam,
                       "params": {"lr": args.lr_critic, "betas": (0.9, 0.999)}},
            loss=F.mse_loss)
        actor_optimizer = {"class": optim.Adam,  # run_metaworld_sac_mt.py:144-145
                           "params": {"lr": args.lr_actor, "betas": (0.9, 0.999)}}
        # run_metaworld_sac_mt.py:180-188
        return MTSAC(mdp_info=mdp_info, batch_size=args.batch_size,
                     initial_replay_size=args.initial_replay_size,
                     max_replay_size=int(args.max_replay_size),
                     warmup_transitions=args.warmup_transitions, tau=args.tau,
                     lr_alpha=args.lr_alpha, actor_params=actor_params,
                     actor_mu_params=None, actor_sigma_params=None,
                     actor_optimizer=actor_optimizer, critic_params=critic_params,
                     target_entropy=args.target_entropy, critic_fit_params=None,
                     log_std_min=args.log_std_min, log_std_max=args.log_std_max,
                     shared_mu_sigma=args.shared_mu_sigma, n_contexts=tasks)

    def networks(agent: Any) -> dict[str, Any]:
        return {"actor": agent.policy._approximator.model.network,
                **{f"critic.{i}": agent._critic_approximator[i].network for i in range(2)},
                **{f"target.{i}": agent._target_critic_approximator[i].network
                   for i in range(2)}}

    torch.manual_seed(0)  # MOORE's own initialisation, for its law
    init = {name: {key: tensor.detach().clone() for key, tensor in net.state_dict().items()}
            for name, net in networks(make_agent()).items()}
    agent = make_agent()
    for name, net in networks(agent).items():
        net.load_state_dict(inputs["states"][name], strict=True)
    with torch.no_grad():
        agent._log_alpha.copy_(inputs["log_alpha"])

    memory = _exec_stub()
    size = args.warmup_transitions + 1  # past warmup: fit trains the actor (mtsac.py:109)
    agent._replay_memory = [memory((chunk["state"].double().numpy(),
                                    chunk["action"].numpy(),
                                    chunk["reward"].double().numpy(),
                                    chunk["next_state"].double().numpy(),
                                    chunk["absorbing"].numpy()), size)
                            for chunk in inputs["chunks"]]

    draws = iter(inputs["noise"])

    def fed(shape, dtype, device):
        draw = next(draws)
        assert tuple(draw.shape) == tuple(shape), (draw.shape, shape)
        return draw.clone().to(dtype=dtype, device=device)

    normal_module._standard_normal = fed  # what Normal.rsample draws from

    norms: dict[str, float] = {}
    critic_optimizers = [agent._critic_approximator[i]._optimizer for i in range(2)]
    for part, optimizer in (("actor", agent._optimizer), ("alpha", agent._alpha_optim),
                            ("critic.0", critic_optimizers[0]),
                            ("critic.1", critic_optimizers[1])):
        optimizer.step = common.recording_step(optimizer, part, norms)
    losses: dict[str, float] = {}
    own_loss, own_update_alpha = agent._loss, agent._update_alpha

    def kept_loss(*args: Any, **kwargs: Any) -> Any:
        loss = own_loss(*args, **kwargs)
        losses["actor"] = loss.item()
        return loss

    def kept_update_alpha(*args: Any, **kwargs: Any) -> Any:
        loss = own_update_alpha(*args, **kwargs)
        losses["alpha"] = loss.item()
        return loss

    agent._loss, agent._update_alpha = kept_loss, kept_update_alpha
    updates, states = [], {}
    for step in range(1, inputs["updates"] + 1):
        losses.clear()
        agent.fit([])
        critic = sum(agent._critic_approximator[i].loss_fit for i in range(2))
        updates.append({"losses": {"critic": float(critic), "actor": losses["actor"],
                                   "alpha": losses["alpha"]},
                        "grad_norms": {"critic": float(np.hypot(norms["critic.0"],
                                                                norms["critic.1"])),
                                       "actor": norms["actor"], "alpha": norms["alpha"]}})
        if step in inputs["recorded"]:
            states[step] = {
                "networks": {name: {key: t.detach().clone() for key, t in net.state_dict().items()}
                             for name, net in networks(agent).items()},
                "log_alpha": agent._log_alpha.detach().clone()}
    if next(draws, None) is not None:
        raise SystemExit("MOORE's fit drew fewer noise tensors than the fixture holds")
    config = {key: value for key, value in sorted(vars(args).items())
              if key not in ("wandb", "wandb_entity", "results_dir")}
    config["network_classes"] = [args.actor_network, args.critic_network]
    torch.save({"updates": updates, "states": states, "init": init,
                "agent_config": json.loads(json.dumps(config, default=str))}, result_path)


if __name__ == "__main__":
    sys.exit(main())
