"""The report's story across nights: the detected changes section and the trend pictures."""

from __future__ import annotations

import base64
from datetime import datetime, timedelta, timezone

import polars as pl

from pipeline.products.history import changes_html, history_figures, trend_html, trend_plots
from pipeline.products.report import render

T0 = datetime(2026, 3, 1, 8, 0, tzinfo=timezone.utc)


def frames():
    history = pl.DataFrame([
        {"version": v, "algorithm": "parametric", "variant": "nonlinear", "radar": radar, "term": term,
         "unit": unit, "time_from": T0 + timedelta(days=v - 1), "time_to": T0 + timedelta(days=v - 1, hours=1),
         "estimate": base + (0.08 if (radar, term, v >= 6) == ("KOLT", "azimuth", True) else 0.0), "sd": sd}
        for v in range(1, 11) for radar in ("KOLT", "BERZ")
        for term, unit, base, sd in (("azimuth", "deg", 0.15, 0.001), ("range", "m", 120.0, 0.5))])
    changes = pl.DataFrame([{"radar": "KOLT", "term": "azimuth", "unit": "deg", "detected_in_version": 6,
                             "algorithm": "parametric", "change_time": T0 + timedelta(days=5, minutes=30),
                             "change_time_sd_s": 60.0, "before": 0.15, "after": 0.23, "delta": 0.08, "delta_sd": 0.003,
                             "significance": 26.0, "threshold": 5.8, "n_encounters": 240}])
    return history, changes


def test_changes_come_first_and_the_trend_has_a_picture_per_term():
    history, changes = frames()
    section = changes_html(changes)
    assert "KOLT" in section and "+0.08 deg" in section and "2026-03-06 08:30 UTC" in section and "26.0 / 5.8" in section
    assert "No change" in changes_html(changes.clear())
    plots = trend_plots(history, changes)
    assert [t for t, _ in plots] == ["azimuth", "range"]
    for _, src in plots:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    figures = history_figures(history, changes)
    assert figures["trend_versions"] == list(range(1, 11)) and figures["changes"][0]["delta"] == 0.08
    v = {"version": 10, "algorithm": "parametric", "created_at": T0, "time_from": T0, "time_to": T0, "n_plots": 1,
         "gauge": "none"}
    page = render({"version": v, "consistency_per_pair_before": [], "consistency_per_pair_after": [], "warnings": [],
                   "consistency_rms_before_m": 1.0, "consistency_rms_after_m": 1.0, "consistency_improvement": 1.0,
                   "radar_bias": []}, [], "", "", changes=section, trend=trend_html(plots))
    assert page.index("Detected changes") < page.index("Consistency between radars") < page.index("Trend over the versions")
