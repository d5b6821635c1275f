"""A golden update from Meta-World+'s JAX ``MTSAC.update`` (rainx0r/metaworld-algorithms).

Our code builds the mtsac card's initial weights, a task-grouped MT10 batch (128
transitions of each of the 10 tasks: the card's 1280) and every update's noise draws
from seeds (``taco_bench/runner/golden.py``). This script converts those weights into
Meta-World+'s flax parameter trees (its ``ContinuousActionPolicy``, its ``Ensemble`` of
two ``QValueFunction`` and its ``MultiTaskTemperature``, rl/networks.py and
rl/algorithms/mtsac.py), runs its jitted ``MTSAC.update`` 10 times on the same batch,
with our noise fed where its policy draws the reparameterised action (twice: as it is,
and with its Adam's float32 rounding of the bias corrections taken out, the reference;
see the end), and writes
``tests/data/golden/mwplus-mtsac.json``: each update's losses (critic, actor, alpha) and
each optimiser's gradient norm, after updates 1 and 10 every parameter (per-tensor sum,
L2 norm and fixed slices, in our layout) and the temperatures.
``tests/test_golden_mwplus.py`` replays it with our update. Meta-World+'s code never
enters this repository: it runs from the checkout given, in its own virtual
environment, in a child process that imports nothing of ours but
``scripts/golden_common.py`` (the standard library alone; the inputs and results cross
as .npz files).

This is the reference for our mtsac's one-hot network: mtrl's documented MT-SAC gives
its actor no task id (39 -> 400 x 3 -> 8), where ours follows Meta-World's one-hot MT-SAC,
which Meta-World+'s is (the one-hot at the observation's end: mtsac.py:442).

Fetch Meta-World+'s algorithms at the pinned commit and make their environment, outside
the repository (the versions are their uv.lock's; CPU jax; metaworld and mujoco are not
needed, as no env is built)::

    git clone https://github.com/rainx0r/metaworld-algorithms /work/scratch/mwalgos
    git -C /work/scratch/mwalgos checkout 30c9991f5e1e6e119d3f98266add3828390a038e
    python3.12 -m venv /work/scratch/mwalgos-venv
    /work/scratch/mwalgos-venv/bin/pip install jax==0.10.0 jaxlib==0.10.0 flax==0.10.6 \\
        optax==0.2.4 distrax==0.1.8 chex==0.1.91 jaxtyping==0.3.2 \\
        orbax-checkpoint==0.11.40 gymnasium==1.1.1 numpy==2.2.5 scipy==1.15.3 \\
        wandb==0.27.0 tfp-nightly==0.26.0.dev20260519

Regenerate the fixture (from the repository root, with the project's environment)::

    .venv/bin/python scripts/golden_mwplus_mtsac.py --mwalgos /work/scratch/mwalgos \\
        --python /work/scratch/mwalgos-venv/bin/python --out tests/data/golden

How Meta-World+ is driven (``SHIMS`` holds the shims' text for the fixture):

* the agent is its own ``MTSAC.initialize`` from an ``MTSACConfig`` as its MT10 example
  builds it (examples/multi_task/mtsac_mt10.py:39-53), with the values below; its
  ``EnvConfig`` is a stub holding Meta-World's spaces with the one-hot (49 observation
  dims, 4 actions in [-1, 1]), no env built. Its initial parameters are then replaced
  by ours, and each optimiser's state made anew for them;
* the noise: distrax's ``Normal._sample_from_std_normal`` (the ``jax.random.normal``
  draw of the base Gaussian under its ``TanhMultivariateNormalDiag``, sampled at
  mtsac.py:273-275 for the next observations and mtsac.py:372-374 for the current ones)
  returns, for the PRNG key it is given, our draw for that key. The keys are the ones
  MTSAC's own splits make (mtsac.py:260,334,364,402: two splits in update_critic, two in
  update_actor, from its key), computed beforehand in that order; the lookup is a pure
  function of the key, so the update runs jitted as their runs do. Every call is seen
  (a ``jax.debug.callback``): each update's two keys must each be hit once, and MTSAC's
  key after each update must be the one foreseen;
* each optimiser is an ``OptimizerConfig`` subclass (their pattern: config/optim.py's
  DummyMultiTaskConfig, PCGradConfig) whose ``spawn`` is optax.adam(lr, eps) as theirs,
  behind two transforms: the first keeps the gradient it receives in its state (read
  after each update for the gradient norms, in float64), the second (the critic's only)
  doubles it; see the decisions below for the eps and the doubling.

Config, value by value (Meta-World+'s where it differs from our card, docs/FIDELITY.md):

* gradient clipping to global norm 1 (mtsac_mt10.py:44,49): exposed in their config
  (``OptimizerConfig.max_grad_norm``), set to our card's: none (``max_grad_norm``
  unset, mtrl's). [Their clip would take the two critics' gradient together, ours each
  critic's on its own: a difference the comparison does not reach.]
* Adam's eps 1e-5: hard-coded in ``OptimizerConfig.spawn`` (config/optim.py:26-27), and
  our card has no field for it (torch's 1e-8). Expressible neither way: the subclass's
  spawn gives their optax.adam our card's 1e-8 (EPS), for all three optimisers.
* the critic loss averaged over the two critics, ``((q_pred - y)^2).mean()`` over
  [2, B, 1] (mtsac.py:297-302), where ours sums the two critics' mean squared errors
  (twice theirs): hard-coded there, and our card has no field for it. Expressible neither
  way: their critic's gradient is doubled before its Adam (CRITIC_GRADIENT_SCALE), which
  is exactly (a power of two) the gradient of our sum; the fixture's critic loss and
  critic gradient norm are theirs doubled, and their own logged values are kept beside
  ("logged"). Undoubled, Adam's step would differ by its eps only (g / 2 against eps), but
  the loss and the gradient norm would be half.
* the log-std clipped to [-20, 2] (rl/networks.py:60-63): the bounds are exposed
  (``log_std_min``/``log_std_max``) and are our card's; the clip is hard-coded, and our
  card has the field: ours runs with ``log_std_transform = "clamp"`` (the card: tanh).
* the temperature loss, -log alpha (log pi + H) averaged over the batch (mtsac.py:
  425-428): hard-coded; ours runs with ``temperature_loss = "log_alpha"`` (card: alpha).
* log pi's tanh correction: distrax's Tanh bijector, 2 (log 2 - u - softplus(-2u))
  (hard-coded); ours runs with ``tanh_log_prob = "exact"`` (card: clamped). Their sample
  is then clipped to +-(1 - float32 eps) (nn/distributions.py:20-43), hard-coded with no
  card field, which acts only where |a| > 1 - 1.2e-7 (|u| > 8.3); in this fixture no
  draw comes near (measured on our replay: |u| at most 4.7, |a| at most 0.99984).
* initialisation He-uniform with zero biases (config/nn.py:15-20): exposed
  (``kernel_init``, ``bias_init``; the actor's ``head_kernel_init``/``head_bias_init``),
  set to our card's Xavier-uniform and zeros; the critic's head init uniform(3e-3) is
  hard-coded (rl/networks.py:226-228). None of it enters the update: every parameter is
  replaced by ours, whose digest the fixture keeps.
* the update order: theirs is update_critic (its Polyak right after the critics' step),
  update_actor on the updated critics, update_alpha on the actor pass's log pi, alpha as
  the update started for both losses (mtsac.py:441-485): our card's ``critic_first``
  (its Polyak after the actor's step, which reads no target: the same numbers).
* the values that agree: lr 3e-4 for all three, gamma 0.99, tau 0.005, initial
  temperature 1 per task, 2 critics, target entropy -|A|, 3 x 400 ReLU layers, batch
  1280, ``use_task_weights`` false; they are set in their config from our card's.
* the critic reads [action, observation, one-hot] (rl/networks.py:221), ours [observation,
  action, one-hot]: the first critic layer's rows are moved to match (the same sums).

Their update runs twice (BIAS_CORRECTION_SHIM): as it is (kept as "as_is_run"), and
with optax's Adam bias corrections 1 - b^t computed without float32's rounding of b
(-expm1(t log b)), the fixture's reference ("updates", "after"). optax computes
``1 - decay**count`` in float32 (optax/tree_utils/_tree_math.py, tree_bias_correction),
where 0.999 is 0.99900001287: 1 - b2 comes out 1.3e-5 low, and every early step of
their Adam is off the exact lr m_hat / sqrt(v_hat) by 6.6e-6 (step 1), 1.0e-5 (step
2), 3.6e-6 (step 3) relative (measured, optax.adam on a constant gradient), in every
tensor at once; through ten updates of the actor that grows to 3.3e-5 of a bias's sum
(tests/test_golden_mwplus.py says what is measured against which run).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

HERE = str(Path(__file__).resolve().parent)
if HERE not in sys.path:  # imported by its path (a test): golden_common stands beside it
    sys.path.append(HERE)
import golden_common as common  # noqa: E402

REPOSITORY = "rainx0r/metaworld-algorithms"
COMMIT = "30c9991f5e1e6e119d3f98266add3828390a038e"
METHOD = "mtsac"
WEIGHT_SEED, BATCH_SEED, NOISE_SEED = 0, 1, 2
UPDATES = 10
RECORDED = (1, 10)  # the updates after which every parameter is summarised
REGENERATE = ("python scripts/golden_mwplus_mtsac.py --mwalgos /work/scratch/mwalgos "
              "--python /work/scratch/mwalgos-venv/bin/python --out tests/data/golden")
# Our card's fields set to the values Meta-World+'s code hard-codes (see the docstring).
OUR_CHANGES = {"log_std_transform": "clamp", "temperature_loss": "log_alpha",
               "tanh_log_prob": "exact"}
BIAS_CORRECTION_SHIM = """\
optax's Adam divides its moments by 1 - b^t computed in float32 from the float32 b
(optax.tree_utils.tree_bias_correction): 0.999 is 0.99900001287 there, so 1 - b2 is
1.3e-5 low and each early step of their Adam is off lr m_hat / sqrt(v_hat) by some 1e-5
relative in every tensor, where torch's Adam (ours) computes it in double. The
reference ("updates", "after") is their update with 1 - b^t computed as -expm1(t log b)
(log b in double, then float32): their update, that rounding taken out, which our
update must meet at the tolerances of every other fixture. Their update as it is, is
kept as "as_is_run"."""
EPS = 1e-8  # our card's Adam eps (torch's), given to their optax.adam (theirs: 1e-5)
CRITIC_GRADIENT_SCALE = 2.0  # their critic loss averages the two critics; ours sums them
SHIMS = {
    "env config": "an EnvConfig subclass holding Box(-1, 1, (4,)) actions and a 49-wide "
                  "observation Box (Meta-World's 39 and the one-hot); no env is built",
    "noise": "distrax Normal._sample_from_std_normal returns the fixture's draw for the "
             "PRNG key it is given (a lookup in the keys MTSAC's own splits make, "
             "mtsac.py:260,334,364,402), each key checked to be hit once",
    "optimisers": f"an OptimizerConfig subclass whose spawn is optax.chain(keep the "
                  f"gradient, [critic: scale {CRITIC_GRADIENT_SCALE}], optax.adam(lr, "
                  f"eps={EPS})) where theirs is optax.adam(lr, eps=1e-5) (config/optim.py:"
                  f"23-35); max_grad_norm none",
    "bias correction (the reference run)": "optax.tree_utils.tree_bias_correction with "
        "1 - b^t as -expm1(t log b) in float32 (no rounding of b = 0.999 to float32 "
        "before the power); the as-is run has none of this",
    "parameters": "MTSAC.initialize's parameters replaced by ours (the critic's first "
                  "layer's rows moved to its [action, observation, one-hot] input), "
                  "each optimiser's state made anew for them",
}

# their parameter paths (jax keystr) under each TrainState's params
_ACTOR = "['params']['ContinuousActionPolicyTorso_0']['VanillaNetwork_0']['MLP_0']"
_CRITIC = "['params']['VmapQValueFunction_0']['VanillaNetwork_0']['MLP_0']"
_KINDS = {"weight": "kernel", "bias": "bias"}


# -- our side: inputs from our code, the fixture from their numbers ----------------------
def name_map(agent: Any) -> dict[str, tuple[str, str, int | None]]:
    """Our tensor name -> (their part, their path, index on the ensemble axis or None).
    Flax's Dense kernel is ``[in, out]``, as our layers' weights are."""
    names: dict[str, tuple[str, str, int | None]] = {
        "log_alpha": ("alpha", "['params']['log_alpha']", None)}
    for index in range(len(agent.nets.actor.layers)):
        for ours, theirs in _KINDS.items():
            names[f"actor.layers.{index}.{ours}"] = (
                "actor", f"{_ACTOR}['layer_{index}']['{theirs}']", None)
            for critic in range(2):
                for net, part in (("critics", "critic"), ("targets", "critic_target")):
                    names[f"{net}.{critic}.layers.{index}.{ours}"] = (
                        part, f"{_CRITIC}['layer_{index}']['{theirs}']", critic)
    return names


def critic_rows_to_theirs(weight, spec: Any):
    """Our first critic layer's rows [observation, action, one-hot] -> theirs [action,
    observation, one-hot] (rl/networks.py:221)."""
    import torch

    obs, act = spec.obs_dim, spec.action_dim
    return torch.cat([weight[obs:obs + act], weight[:obs], weight[obs + act:]])


def critic_rows_to_ours(weight, spec: Any):
    import torch

    obs, act = spec.obs_dim, spec.action_dim
    return torch.cat([weight[act:act + obs], weight[:act], weight[act + obs:]])


def is_first_critic_weight(name: str) -> bool:
    return name.startswith(("critics.", "targets.")) and name.endswith("layers.0.weight")


def build_inputs() -> tuple[Any, dict[str, Any], dict[str, Any], dict[str, str]]:
    """Our agent (the card with OUR_CHANGES), the name map, the child's arrays (their
    layout) and the inputs' digests."""
    import torch

    from taco_bench.runner import golden

    agent = golden.golden_agent(METHOD, WEIGHT_SEED, **OUR_CHANGES)
    ours = golden.agent_tensors(agent)
    card_weights = golden.agent_tensors(golden.golden_agent(METHOD, WEIGHT_SEED))
    if golden.digest(ours) != golden.digest(card_weights):
        raise SystemExit("OUR_CHANGES changed the initial weights: they must not")
    batch = golden.golden_batch(agent, BATCH_SEED)
    noise = golden.golden_noise(batch, UPDATES, NOISE_SEED)
    names = name_map(agent)
    if set(names) != set(ours):
        raise SystemExit(f"the name map misses {sorted(set(ours) ^ set(names))}")
    spec, cfg = agent.spec, agent.config
    arrays: dict[str, Any] = {}
    grouped: dict[str, dict[int | None, Any]] = {}
    for name, (part, path, index) in names.items():
        tensor = ours[name]
        if is_first_critic_weight(name):
            tensor = critic_rows_to_theirs(tensor, spec)
        grouped.setdefault(f"{part}{path}", {})[index] = tensor
    for key, by_index in grouped.items():
        stacked = (by_index[None] if None in by_index
                   else torch.stack([by_index[i] for i in sorted(by_index)]))
        arrays[key] = stacked.contiguous().numpy()
    flat = lambda x: x.reshape(-1, *x.shape[2:])  # noqa: E731 - [C, c, ...] -> [C c, ...]
    one_hot = torch.eye(spec.num_tasks)[batch.chunk_task]  # [C, T]

    def observed(obs):  # their observation: ours with the one-hot at its end
        return flat(torch.cat([obs, one_hot[:, None].expand(*obs.shape[:2], -1)], -1))

    arrays.update({
        "batch/observations": observed(batch.obs).numpy(),
        "batch/actions": flat(batch.action).numpy(),
        "batch/next_observations": observed(batch.next_obs).numpy(),
        "batch/dones": flat(batch.terminated).unsqueeze(1).numpy(),
        "batch/rewards": flat(batch.reward).unsqueeze(1).numpy(),
        # [updates, 2, B, A]: the next observations' draw, then the current ones'
        "noise": noise.flatten(2, 3).numpy(),
    })
    if cfg.max_grad_norm is not None:
        raise SystemExit("the card clips gradients: set their max_grad_norm to it")
    if (cfg.update_order, cfg.log_alpha_min, cfg.log_alpha_max) != ("critic_first", None, None):
        raise SystemExit("the card's order or log alpha bounds are not Meta-World+'s")
    settings = {
        "num_tasks": spec.num_tasks, "obs_dim": spec.obs_dim, "action_dim": spec.action_dim,
        "width": list(set(cfg.hidden_sizes)), "depth": len(cfg.hidden_sizes),
        "actor_lr": cfg.actor_lr, "critic_lr": cfg.critic_lr, "alpha_lr": cfg.alpha_lr,
        "gamma": cfg.discount, "tau": cfg.tau, "initial_temperature": cfg.init_temperature,
        "log_std_min": cfg.log_std_min, "log_std_max": cfg.log_std_max,
        "target_entropy": agent.target_entropy, "eps": EPS,
        "critic_gradient_scale": CRITIC_GRADIENT_SCALE, "updates": UPDATES,
        "recorded": list(RECORDED),
    }
    digests = {"weights": golden.digest(ours),
               "batch": golden.digest(golden.batch_tensors(batch)),
               "noise": golden.digest({"noise": noise})}
    return agent, names, {"arrays": arrays, "settings": settings}, digests


def summaries(agent: Any, names: dict[str, tuple[str, str, int | None]],
              result: dict[str, Any]) -> dict[str, Any]:
    """One run's numbers in the fixture's form: its updates and, after the recorded ones,
    every parameter summarised in our layout and the temperatures."""
    import torch

    from taco_bench.runner import golden

    arrays, meta = result["arrays"], result["meta"]
    after = {}
    for step in RECORDED:
        params = {}
        for name, (part, path, index) in sorted(names.items()):
            tensor = torch.from_numpy(arrays[f"after{step}/{part}{path}"])
            tensor = tensor if index is None else tensor[index]
            if is_first_critic_weight(name):
                tensor = critic_rows_to_ours(tensor, agent.spec)
            params[name] = golden.summarise(tensor)
        log_alpha = torch.from_numpy(arrays[f"after{step}/alpha['params']['log_alpha']"])
        after[str(step)] = {"params": params, "temperatures": log_alpha.exp().tolist()}
    updates = []
    for logged, norms in zip(meta["logs"], meta["grad_norms"]):
        updates.append({
            "losses": {"critic": CRITIC_GRADIENT_SCALE * logged["losses/qf_loss"],
                       "actor": logged["losses/actor_loss"],
                       "alpha": logged["losses/alpha_loss"]},
            "grad_norms": {"actor": norms["actor"],
                           "critic": CRITIC_GRADIENT_SCALE * norms["critic"],
                           "alpha": norms["alpha"]},
            "logged": logged})
    return {"updates": updates, "after": after}


def fixture(agent: Any, names: dict[str, tuple[str, str, int | None]],
            digests: dict[str, str], results: dict[bool, dict[str, Any]]) -> dict[str, Any]:
    """The JSON fixture: their numbers, our layout's names, and where they came from."""
    meta = results[True]["meta"]
    return {
        "what": "Meta-World+'s JAX MTSAC.update (metaworld_algorithms/rl/algorithms/"
                "mtsac.py) on mtsac's MT10 shapes, from our initial weights, batch and "
                "noise (see scripts/golden_mwplus_mtsac.py)",
        "repository": REPOSITORY,
        "commit": COMMIT,
        "library": meta["versions"],
        "regenerate": REGENERATE,
        "shims": SHIMS,
        "driven": __doc__[__doc__.index("How Meta-World+ is driven"):].strip(),
        "agent_config": meta["config"],
        "our_changes": OUR_CHANGES,
        "bias_correction": BIAS_CORRECTION_SHIM,
        "inputs": {"method": METHOD, "weight_seed": WEIGHT_SEED, "batch_seed": BATCH_SEED,
                   "noise_seed": NOISE_SEED, "updates": UPDATES, "digests": digests},
        **summaries(agent, names, results[True]),  # the reference: exact bias corrections
        "as_is_run": summaries(agent, names, results[False]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = common.parser(__doc__, "--mwalgos", REPOSITORY, COMMIT,
                           "the Python of its environment (jax, flax, optax, distrax)")
    args = common.parse(parser, "mwplus", argv)
    if args.side == "mwplus":
        run_mwplus(args.mwalgos, args.inputs, args.result)
        return 0
    import numpy as np

    common.check_pinned(args.mwalgos, COMMIT)
    agent, names, inputs, digests = build_inputs()
    results = {}
    for exact in (True, False):  # the reference, then their update as it is
        settings = {**inputs["settings"], "exact_bias_correction": exact}
        arrays = common.run_child(
            args.python, __file__, "mwplus", ["--mwalgos", str(args.mwalgos)],
            {"settings": json.dumps(settings), **inputs["arrays"]},
            save=lambda named, path: np.savez(path, **named), load=read_npz, suffix=".npz",
            env={**os.environ, "JAX_PLATFORMS": "cpu"})
        results[exact] = {"meta": json.loads(str(arrays.pop("meta"))), "arrays": arrays}
    common.write_fixture(args.out, f"mwplus-{METHOD}", fixture(agent, names, digests, results),
                         f"{len(results[True]['meta']['logs'])} updates, twice")
    return 0


def read_npz(path: Path) -> dict[str, Any]:
    """Every array of an .npz file (the inputs and results cross as these)."""
    import numpy as np

    with np.load(path) as loaded:
        return {key: loaded[key] for key in loaded.files}


# -- Meta-World+'s side: their MTSAC, their update -----------------------------------------
def run_mwplus(mwalgos: Path, inputs_path: Path, result_path: Path) -> None:
    """In their environment: their MTSAC from our weights, their update, its numbers."""
    sys.path.insert(0, str(mwalgos))
    import collections
    import dataclasses
    import functools
    from importlib.metadata import version

    import distrax._src.distributions.normal as distrax_normal
    import gymnasium as gym
    import jax
    import jax.numpy as jnp
    import numpy as np
    import optax
    from metaworld_algorithms.config.envs import EnvConfig
    from metaworld_algorithms.config.networks import (
        ContinuousActionPolicyConfig,
        QValueFunctionConfig,
    )
    from metaworld_algorithms.config.nn import VanillaNetworkConfig
    from metaworld_algorithms.config.optim import OptimizerConfig
    from metaworld_algorithms.config.utils import Initializer, Optimizer
    from metaworld_algorithms.rl.algorithms import MTSAC, MTSACConfig
    from metaworld_algorithms.types import ReplayBufferSamples

    inputs = read_npz(inputs_path)
    s = json.loads(str(inputs.pop("settings")))
    if s["exact_bias_correction"]:  # the reference run: BIAS_CORRECTION_SHIM
        import math

        def exact_bias_correction(moment, decay, count):
            correction = -jnp.expm1(count.astype(jnp.float32) * math.log(decay))
            return jax.tree.map(lambda t: t / correction.astype(t.dtype), moment)

        optax.tree_utils.tree_bias_correction = exact_bias_correction

    # the state of keep_gradient: the last gradient received (a pytree node)
    KeptGradient = collections.namedtuple("KeptGradient", "grad")

    def keep_gradient() -> optax.GradientTransformation:
        def init(params):
            return KeptGradient(jax.tree.map(jnp.zeros_like, params))

        def update(updates, state, params=None):
            return updates, KeptGradient(updates)

        return optax.GradientTransformation(init, update)

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class MatchedAdamConfig(OptimizerConfig):
        """Their OptimizerConfig (max_grad_norm none), its Adam given our eps, the
        gradient kept first and (the critic's) scaled: see the module docstring."""

        eps: float
        gradient_scale: float = 1.0

        def spawn(self) -> optax.GradientTransformation:
            assert self.optimizer == Optimizer.Adam and self.max_grad_norm is None
            scale = [] if self.gradient_scale == 1.0 else [optax.scale(self.gradient_scale)]
            return optax.chain(keep_gradient(), *scale,
                               optax.adam(learning_rate=self.lr, eps=self.eps))

    (width,) = s["width"]

    def network(lr: float, gradient_scale: float = 1.0) -> VanillaNetworkConfig:
        return VanillaNetworkConfig(
            width=width, depth=s["depth"], kernel_init=Initializer.XAVIER_UNIFORM,
            bias_init=Initializer.ZEROS,
            optimizer=MatchedAdamConfig(lr=lr, max_grad_norm=None, eps=s["eps"],
                                        gradient_scale=gradient_scale))

    config = MTSACConfig(  # mtsac_mt10.py:39-53, with the values of the docstring
        num_tasks=s["num_tasks"], gamma=s["gamma"],
        actor_config=ContinuousActionPolicyConfig(
            network_config=network(s["actor_lr"]), log_std_min=s["log_std_min"],
            log_std_max=s["log_std_max"], head_kernel_init=Initializer.XAVIER_UNIFORM,
            head_bias_init=Initializer.ZEROS),
        critic_config=QValueFunctionConfig(
            network_config=network(s["critic_lr"], s["critic_gradient_scale"])),
        temperature_optimizer_config=MatchedAdamConfig(lr=s["alpha_lr"], max_grad_norm=None,
                                                       eps=s["eps"]),
        initial_temperature=s["initial_temperature"], num_critics=2, tau=s["tau"])

    class Spaces(EnvConfig):
        """Meta-World's spaces with the one-hot; nothing else is asked of an env here."""

        @functools.cached_property
        def action_space(self):
            return gym.spaces.Box(-1.0, 1.0, (s["action_dim"],), np.float32)

        @functools.cached_property
        def observation_space(self):
            return gym.spaces.Box(-np.inf, np.inf, (s["obs_dim"] + s["num_tasks"],),
                                  np.float64)

        def spawn(self, seed: int = 1):
            raise NotImplementedError

        spawn_rendered = spawn_test = spawn

        def evaluate(self, *args, **kwargs):
            raise NotImplementedError

        evaluate_metalearning = evaluate_metalearning_on_train = evaluate

    agent = MTSAC.initialize(config, Spaces("MT10"), seed=0)
    assert agent.target_entropy == s["target_entropy"]
    assert not agent.use_task_weights and not agent.split_critic_losses

    def ours(part: str, template):
        def take(path, leaf):
            value = jnp.asarray(inputs[f"{part}{jax.tree_util.keystr(path)}"])
            assert value.shape == leaf.shape and value.dtype == leaf.dtype, (path, value.shape)
            return value
        return jax.tree_util.tree_map_with_path(take, template)

    actor, critic, alpha = (ours(part, getattr(agent, part).params)
                            for part in ("actor", "critic", "alpha"))
    agent = agent.replace(
        actor=agent.actor.replace(params=actor, opt_state=agent.actor.tx.init(actor)),
        critic=agent.critic.replace(params=critic, target_params=ours(
            "critic_target", critic), opt_state=agent.critic.tx.init(critic)),
        alpha=agent.alpha.replace(params=alpha, opt_state=agent.alpha.tx.init(alpha)))

    # the keys MTSAC's own splits make, in the order its update draws with them
    keys, expected, key = [], [], agent.key
    for _ in range(s["updates"]):
        key, critic_key = jax.random.split(key)  # update_critic, mtsac.py:260
        key, _ = jax.random.split(key)  # its optimizer key, mtsac.py:334
        key, actor_key = jax.random.split(key)  # update_actor, mtsac.py:364
        key, _ = jax.random.split(key)  # mtsac.py:402
        keys += [critic_key, actor_key]
        expected.append(np.asarray(key))
    table = jnp.stack(keys)  # [2 U, 2] uint32
    noise = inputs["noise"]  # [U, 2, B, A]: next observations, then current
    draws = jnp.asarray(noise.reshape(-1, *noise.shape[2:]))
    hits: list[list[int]] = []

    def seen(hit) -> None:
        hits.append(np.flatnonzero(np.asarray(hit)).tolist())

    def fed_std_normal(self, key, n):
        """Our draw for ``key`` where distrax draws jax.random.normal(key, ...)."""
        hit = jnp.all(table == key, axis=-1)
        jax.debug.callback(seen, hit)
        draw = draws[jnp.argmax(hit)]
        assert draw.shape == (*self.batch_shape,), (draw.shape, self.batch_shape)
        return draw.reshape((n, *self.batch_shape)).astype(
            jnp.result_type(self._loc, self._scale))

    distrax_normal.Normal._sample_from_std_normal = fed_std_normal

    data = ReplayBufferSamples(**{field: inputs[f"batch/{field}"]
                                  for field in ReplayBufferSamples._fields})

    def norm(tree) -> float:
        return float(np.sqrt(sum(np.sum(np.asarray(leaf, np.float64) ** 2)
                                 for leaf in jax.tree.leaves(tree))))

    logs, grad_norms, out = [], [], {}
    for step in range(1, s["updates"] + 1):
        agent, logged = agent.update(data)
        jax.effects_barrier()
        assert np.array_equal(np.asarray(agent.key), expected[step - 1]), "MTSAC's key"
        # every draw hit its key, once (the callbacks are unordered: sorted)
        assert sorted(hits) == [[i] for i in range(2 * step)], hits
        logs.append({k: float(v) for k, v in logged.items()})
        grad_norms.append({part: norm(getattr(agent, part).opt_state[0].grad)
                           for part in ("actor", "critic", "alpha")})
        if step in s["recorded"]:
            trees = {"actor": agent.actor.params, "critic": agent.critic.params,
                     "critic_target": agent.critic.target_params, "alpha": agent.alpha.params}
            for part, tree in trees.items():
                for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
                    out[f"after{step}/{part}{jax.tree_util.keystr(path)}"] = np.asarray(leaf)
    meta = {"logs": logs, "grad_norms": grad_norms, "config": repr(config),
            "versions": {name: version(name) for name in (
                "jax", "jaxlib", "flax", "optax", "distrax")}}
    np.savez(result_path, meta=json.dumps(meta), **out)


if __name__ == "__main__":
    sys.exit(main())
