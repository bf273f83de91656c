"""Pairing by identity first: a badly aligned radar (1.5 deg, 1 km) keeps its encounters."""

from __future__ import annotations

import dataclasses

import pytest

from conftest import build_network
from pipeline.simulation.simulate import SCENARIOS

BIG = {"KOLT": (1000.0, 1.5), "BERZ": (-600.0, -1.2), "SYSE": (40.0, 0.2)}


def scenario(big: bool):
    base = dataclasses.replace(SCENARIOS["tiny"], hours=0.5, n_flights=50)
    if not big:
        return base
    radars = tuple(dataclasses.replace(r, range_bias_m=BIG[r.site.id][0], azimuth_bias_deg=BIG[r.site.id][1])
                   for r in base.radars)
    return dataclasses.replace(base, radars=radars)


@pytest.mark.parametrize("identity_gate_m, expect_kept", [(20_000.0, True), (3_000.0, False)])
def test_large_biases_keep_the_encounters(tmp_path_factory, config, identity_gate_m, expect_kept):
    """The same traffic with small biases and with 1.5 deg / 1 km: every radar keeps at least 90 %
    of its encounters with the identity gate (20 km), and loses many with the old 3 km gate (the
    check can fail)."""
    cfg = config.override(encounters__max_identity_separation_m=identity_gate_m,
                          encounters__max_separation_m=identity_gate_m)
    counts = {}
    for big in (False, True):
        net = build_network(tmp_path_factory, f"pair{int(big)}", scenario(big), 8, cfg)
        counts[big] = dict(net["warehouse"].query(
            "SELECT radar, count(DISTINCT encounter_id) AS n FROM encounters GROUP BY radar").rows())
    kept = {radar: counts[True].get(radar, 0) / n for radar, n in counts[False].items()}
    assert min(counts[False].values()) >= 20
    if expect_kept:
        assert min(kept.values()) >= 0.9, kept
    else:
        assert kept["KOLT"] < 0.9, kept
