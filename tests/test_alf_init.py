"""PaCo's networks start as the official PaCo code's (``init_scheme = "alf"``).

``tests/data/golden/paco_init.json`` summarises each tensor as ALF itself draws it
(``scripts/golden_paco.py`` builds the code's ``PaCoMTSacAlgorithm`` from its MT10 config
with torch seeded, before our weights are loaded): whether a layer's K sets are copies
of one draw, whether it is all zero, and the first set's percentiles 1..99. Our draw
comes from our generator in our order, so the test is of the distribution: at each of
ALF's percentiles q_p, the share of our values at or below q_p is p / 100 within the
two-sample Kolmogorov-Smirnov bound at a false-alarm rate of 1e-6 per tensor,
c sqrt(1/n + 1/m) with c = sqrt(ln(2 / 1e-6) / 2) = 2.69 (n = m, the set's size), plus
1/m for ALF's percentiles being interpolated. The seeds are fixed, so the test is
deterministic; the control below shows it tells torch's default initialisation apart.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from taco_bench.nn.alf_init import identity_gain
from taco_bench.runner import golden

FIXTURE = Path(__file__).parent / "data" / "golden" / "paco_init.json"
FALSE_ALARM = 1e-6


@pytest.fixture(scope="module")
def alf() -> dict:
    return json.loads(FIXTURE.read_text())


def first_set(name: str, tensor: torch.Tensor) -> torch.Tensor:
    return tensor[0] if ".layers." in name else tensor


def departures(alf: dict, **changes) -> dict[str, str]:
    """Each tensor of our PaCo agent (its card, ``changes`` set otherwise) whose start
    is not ALF's, with what differs."""
    agent = golden.golden_agent("paco", alf["weight_seed"], **changes)
    ours = golden.agent_tensors(agent)
    assert set(ours) == set(alf["tensors"]), "the fixture names other tensors than ours"
    found: dict[str, str] = {}
    levels = [p / 100 for p in alf["percentiles"]]
    for name, theirs in alf["tensors"].items():
        tensor = ours[name]
        first = first_set(name, tensor).double().flatten()
        if list(tensor.shape) != theirs["shape"]:
            found[name] = f"shape {list(tensor.shape)}, ALF's {theirs['shape']}"
        elif theirs["sets_identical"] is not None and \
                bool((tensor == tensor[0]).all()) != theirs["sets_identical"]:
            found[name] = "the K sets start otherwise than ALF's"
        elif theirs["all_zero"]:
            if bool(first.any()):
                found[name] = f"not zero (largest {first.abs().max().item():.3g})"
        else:
            n = first.numel()
            bound = math.sqrt(math.log(2 / FALSE_ALARM) / 2) * math.sqrt(2 / n) + 1 / n
            at = torch.tensor(theirs["percentiles"], dtype=torch.float64)
            cdf = (torch.searchsorted(first.sort().values, at, right=True) / n).tolist()
            worst = max(abs(c - p) for c, p in zip(cdf, levels))
            if worst > bound:
                found[name] = f"distribution: KS distance {worst:.3f} > {bound:.3f}"
    return found


def test_every_tensor_starts_as_alf_draws_it(alf):
    assert departures(alf) == {}


def test_the_test_tells_torchs_default_apart(alf):
    found = departures(alf, init_scheme="torch_default")
    biases = {name for name in alf["tensors"] if name.endswith("phi_bias")}
    # torch's default draws every bias; its critic hidden weights are ALF's law (uniform
    # within 1/sqrt(fan_in), gain sqrt(1/3) times sqrt(3)), everything else differs
    differing = biases | {f"{net}.layers.{i}.phi_weight" for net in ("actor",)
                          for i in range(4)} | {
        f"{net}.{j}.layers.3.phi_weight" for net in ("critics", "targets") for j in range(2)}
    assert set(found) == differing


def test_the_critics_start_apart_and_the_targets_as_copies(alf):
    agent = golden.golden_agent("paco", alf["weight_seed"])
    ours = golden.agent_tensors(agent)
    for i in range(4):
        for kind in ("phi_weight", "phi_bias"):
            for j in range(2):
                assert torch.equal(ours[f"targets.{j}.layers.{i}.{kind}"],
                                   ours[f"critics.{j}.layers.{i}.{kind}"])
        theirs = [alf["tensors"][f"critics.{j}.layers.{i}.phi_weight"]["percentiles"]
                  for j in range(2)]
        assert theirs[0] != theirs[1]  # ALF draws its two critics apart, as we do
        assert not torch.equal(ours[f"critics.0.layers.{i}.phi_weight"],
                               ours[f"critics.1.layers.{i}.phi_weight"])


def test_the_fixture_names_its_source_and_shims(alf):
    assert alf["repository"] == "TToTMooN/paco-mtrl" and len(alf["commit"]) == 40
    assert alf["alf"]["branch"] == "PaCo_ALF" and len(alf["alf"]["commit"]) == 40
    assert alf["regenerate"].startswith("python scripts/golden_paco.py")
    assert alf["shims"] == json.loads((FIXTURE.parent / "paco.json").read_text())["shims"]


def test_the_identity_gain_is_alfs_numerical_integral():
    # alf/initializers.py:25-51: 1 / sqrt(sum(pdf(z) z^2) dz) over [-5, 5) in float32
    assert identity_gain() == pytest.approx(1.0000076, abs=1e-7)
