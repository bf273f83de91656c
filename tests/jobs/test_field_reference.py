"""The field estimators' plain reference (``jobs/field_reference``): the same field as the estimate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.estimators import make_estimator
from pipeline.jobs.field_reference import field_apart, field_reference
from pipeline.run import run_ingest
from pipeline.warehouse import Warehouse
from pipeline.warehouse.cluster import WarehouseParts

GOLDEN_INPUT = Path(__file__).parents[1] / "fixtures" / "golden" / "input"


@pytest.fixture(scope="module")
def small_warehouse(tmp_path_factory, config):
    """The golden run's pinned input (3 radars, 30 minutes, a few thousand plots), ingested with its stages."""
    cfg = config.override(warehouse__path=str(tmp_path_factory.mktemp("field-ref") / "warehouse"))
    warehouse = Warehouse.from_config(cfg, create=True)
    run_ingest([GOLDEN_INPUT / "plots.parquet"], GOLDEN_INPUT / "sites.toml", warehouse, cfg)
    return warehouse, cfg


@pytest.mark.parametrize("algorithm", ["nonparametric", "time-robust"])
def test_plain_reference_gives_the_estimates_field(algorithm, small_warehouse):
    warehouse, cfg = small_warehouse
    estimate = make_estimator(algorithm, cfg).fit(WarehouseParts(warehouse, cfg, None))
    ref = field_reference(warehouse, cfg, algorithm)
    assert ref.estimator.compiled is False and estimate.compiled is True
    assert ref.seconds > 0
    apart = field_apart(ref.estimator, estimate)
    # the numpy kernels are ~1e-9 m (the raising Newton) and ~1e-13 relative (the smoothing) from
    # the compiled ones, against sds of metres: the same cells, and a field apart by far less than
    # 1e-6 sd; a different lambda, cell set or gauge would move it by a good part of an sd
    assert apart["cells_only_one"] == 0
    assert apart["shift"] > 0  # the numpy kernels ran (measured 4e-12 and 1.5e-11 sd: not the compiled bits)
    assert estimate.bias_field_.height > 20
    assert apart["shift"] < 1e-6, apart
    if algorithm == "time-robust":
        assert np.isfinite(estimate.time_bias_).all()
        assert apart["time_bias"] < 1e-6, apart


def test_the_reference_is_for_the_field_estimators_only(small_warehouse):
    warehouse, cfg = small_warehouse
    with pytest.raises(ValueError, match="reference_fit"):
        field_reference(warehouse, cfg, "parametric")
