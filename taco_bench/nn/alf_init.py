"""ALF's initialisation of PaCo's networks (``init_scheme = "alf"``).

The PaCo code (TToTMooN/paco-mtrl on TToTMooN/alf, branch PaCo_ALF, ecf8ece3) starts each
network by the initialiser its ALF class picks, every bias at 0 (``CompositionalFC``'s
``bias_init_value``, alf/layers.py:777,925-926) and the K parameter sets of a layer as
copies of one draw (``kernel_identical_init``, paco/examples/metaworld_mt10_paco_conf.py:
150-153; alf/layers.py:904-914):

* actor hidden layers: torch's Xavier-uniform (``ActorDistributionCompositionalNetwork``,
  alf/networks/actor_distribution_networks.py:326-331);
* actor output, means and log-stds alike: ALF's variance scaling, fan-in, a normal
  truncated at 2 std, gain ``projection_output_init_gain`` 0.3 times the numerical gain
  of the identity (alf/networks/new_projection_networks.py:40-41,114-144;
  alf/initializers.py:77-151);
* critic hidden layers: variance scaling, fan-in, uniform, gain sqrt(1/3) times the
  identity's numerical gain, so a bound of about 1/sqrt(fan_in)
  (alf/networks/critic_networks.py:433-438);
* critic output: uniform in [-0.003, 0.003] (critic_networks.py:487-488);
* W: a standard normal (``TaskEncodingNetwork``'s last layer, no custom init:
  alf/networks/encoding_networks.py:1304-1310), as ``PaCoAgent.build_networks`` draws it.

Only the distributions are ALF's: the draws come from our seeded generator in our order.
``tests/test_alf_init.py`` compares each tensor with the one ALF itself draws
(``tests/data/golden/paco_init.json``, from ``scripts/golden_paco.py``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from taco_bench.nn.layers import CompositionalLinear

TRUNCATED_NORMAL_STD = 0.87962566  # std of a standard normal truncated to [-2, 2]
PROJECTION_GAIN = 0.3
CRITIC_GAIN = math.sqrt(1.0 / 3.0)
CRITIC_OUTPUT_BOUND = 0.003


def identity_gain() -> float:
    """ALF's numerical gain of the identity, 1 / sqrt(E[z^2]) with E[z^2] integrated as a
    float32 Riemann sum over [-5, 5) in steps of 0.01 (alf/initializers.py:25-51): a hair
    above 1, which ALF multiplies into every fan-in variance-scaled layer here."""
    z = torch.arange(-5.0, 5.0, 0.01)
    density = torch.exp(torch.distributions.Normal(0.0, 1.0).log_prob(z))
    return float(torch.sqrt(1.0 / ((density * z ** 2).sum() * 0.01)))


def _layers(net: nn.Module) -> list[CompositionalLinear]:
    layers = list(getattr(net, "layers", ()))
    if not layers or not all(isinstance(layer, CompositionalLinear) for layer in layers):
        raise ValueError(f"init_scheme 'alf' starts PaCo's compositional MLPs; "
                         f"{type(net).__name__} is not one")
    return layers


def _drawn(layer: CompositionalLinear) -> torch.Tensor:
    """An empty [in, out] like one set. ALF draws a set as [out, in]; every initialiser
    here is symmetric in the layout or element-wise, so the distribution is the same."""
    return torch.empty_like(layer.phi_weight[0])


def alf_actor_init_(actor: nn.Module) -> None:
    """The actor: Xavier-uniform hidden layers, the output scaled truncated normal."""
    *hidden, output = _layers(actor)
    for layer in hidden:
        layer.start_identical_(nn.init.xavier_uniform_(_drawn(layer)))
    fan_in = output.phi_weight.shape[1]
    std = PROJECTION_GAIN * identity_gain() / math.sqrt(fan_in) / TRUNCATED_NORMAL_STD
    first = nn.init.trunc_normal_(_drawn(output), a=-2.0, b=2.0).mul_(std)
    output.start_identical_(first)


def alf_critic_init_(critic: nn.Module) -> None:
    """A critic: variance-scaled uniform hidden layers, the output uniform in +-0.003."""
    *hidden, output = _layers(critic)
    for layer in hidden:
        fan_in = layer.phi_weight.shape[1]
        bound = math.sqrt(3.0) * CRITIC_GAIN * identity_gain() / math.sqrt(fan_in)
        layer.start_identical_(_drawn(layer).uniform_(-bound, bound))
    output.start_identical_(_drawn(output).uniform_(-CRITIC_OUTPUT_BOUND, CRITIC_OUTPUT_BOUND))
