"""Plots from real smoke runs: real PNG files of the expected size."""

from __future__ import annotations

import matplotlib.image as mpimg
import pytest

from taco_bench import plot

pytestmark = pytest.mark.slow


def test_every_figure_renders_from_smoke_runs(smoke_runs, tmp_path):
    for method, protocol in (("paco", "transfer-3to1"), ("mtsac", "mtrl-mt10")):
        smoke_runs.get(method, protocol)
    out = tmp_path / "plots"
    runs = [str(smoke_runs.out / protocol) for protocol in ("transfer-3to1", "mtrl-mt10")]
    assert plot.main([*runs, "--out", str(out)]) == 0
    width, height = int(plot.FIGSIZE[0] * plot.DPI), int(plot.FIGSIZE[1] * plot.DPI)
    for name in ("success_curves.png", "transfer_cost.png", "w_pca.png"):
        image = mpimg.imread(out / name)
        assert image.shape[:2] == (height, width), name
        assert image.std() > 0.01, f"{name} is blank"
