"""The time-robust estimate does not amplify rounding in the heights.

On the pinned golden network a (cell, radar) pair with one segment pair has a direction of
its shift no offset sees, held only by the stage-2 ridge (1e-9 of the data's scale): its
value is rounding noise divided by the ridge. The time biases and the within-cell
gradients took it for a shift, so a change of 1e-13 in the fitted heights (the compiled
height fit's difference from the plain one) moved the time biases by 1.7e-6 relative.
They now use only the cells where the field is published (``time_robust.min_pairs``).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.estimators.time_robust import TimeRobustEstimator
from pipeline.run import run_ingest, run_stages
from pipeline.warehouse import Warehouse
from pipeline.warehouse.cluster import WarehouseParts

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from test_golden import INPUT  # noqa: E402


@pytest.fixture(scope="module")
def golden_warehouse(tmp_path_factory, config):
    # lambda fixed near the one GCV picks here (1.5e-4): one factorisation per solve, not a search
    cfg = config.override(warehouse__path=str(tmp_path_factory.mktemp("rounding") / "warehouse"),
                          nonparametric__lambda_method="fixed", nonparametric__lambda_fallback=1.5e-4)
    warehouse = Warehouse.from_config(cfg, create=True)
    run_ingest([INPUT / "plots.parquet"], INPUT / "sites.toml", warehouse, cfg)
    run_stages(warehouse, cfg)
    return warehouse, cfg


def _fit(warehouse, cfg, relative_change: float, monkeypatch) -> TimeRobustEstimator:
    """The time-robust estimate in this process, each encounter's heights changed by
    ``relative_change`` (alternating signs)."""
    fit_heights = TimeRobustEstimator._fit_heights

    def changed(self, source):
        fit_heights(self, source)
        signs = np.random.default_rng(0)
        self.fitted_heights_ = {
            e: dataclasses.replace(h, values=h.values * (1 + relative_change * signs.choice([-1, 1], h.values.size)))
            for e, h in sorted(self.fitted_heights_.items())}

    monkeypatch.setattr(TimeRobustEstimator, "_fit_heights", changed)
    source = WarehouseParts(warehouse, cfg)
    try:
        return TimeRobustEstimator.from_config(cfg).fit(source)
    finally:
        source.close()


def test_time_biases_move_no_more_than_the_heights_rounding(golden_warehouse, monkeypatch):
    warehouse, cfg = golden_warehouse
    same = _fit(warehouse, cfg, 0.0, monkeypatch)
    moved = _fit(warehouse, cfg, 1e-13, monkeypatch)
    assert np.isfinite(same.time_bias_).all() and np.abs(same.time_bias_).max() > 1.0  # +1.5 / -2 s simulated
    tau_change = np.abs(moved.time_bias_ - same.time_bias_).max() / np.abs(same.time_bias_).max()
    assert tau_change < 1e-9  # 1.7e-6 when the time biases used the ridge-held cell
    field = lambda e: e.bias_field_.select("shift_east_m", "shift_north_m").to_numpy()  # noqa: E731
    assert np.abs(field(moved) - field(same)).max() / np.abs(field(same)).max() < 1e-9
