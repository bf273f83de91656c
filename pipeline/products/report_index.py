"""The index page of the reports in a warehouse: ``<warehouse>/reports/index.html``.

One row per version that has a report (``bias/radar_bias/version=N/report.json``), newest
first: the algorithm, when it was published, its data window, the first screen's verdict
and the consistency before and after, each linking to its report. Self-contained (links
only to the reports beside it in the warehouse).
"""

from __future__ import annotations

import html
import os
import json
from pathlib import Path

from pipeline.products.report import CSS as REPORT_CSS
from pipeline.products.report_format import number, utc

INDEX = Path("reports") / "index.html"
CSS = REPORT_CSS + "table.index td { white-space: nowrap; text-align: left; } table.index td.verdict { white-space: normal; }"


def report_entries(root: Path) -> list[dict]:
    """Per report in the warehouse at ``root``: its version, algorithm, times, verdict,
    consistency and relative link, newest version first (unreadable report.json files skipped)."""
    entries = []
    for path in (root / "bias" / "radar_bias").glob("version=*/report.json"):
        try:
            r = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        v = r.get("version") or {}
        health = (r.get("sections") or {}).get("health") or {}
        entries.append({
            "version": v.get("version"), "algorithm": v.get("algorithm"), "created_at": v.get("created_at"),
            "time_from": v.get("time_from"), "time_to": v.get("time_to"), "verdict": health.get("verdict"),
            "overall": health.get("overall", "none"), "before_m": r.get("consistency_rms_before_m"),
            "after_m": r.get("consistency_rms_after_m"), "n_warnings": len(r.get("warnings") or []),
            "href": f"../bias/radar_bias/{path.parent.name}/report.html",
        })
    return sorted(entries, key=lambda e: -(e["version"] or 0))


def render_index(entries: list[dict], root: Path) -> str:
    """The index page's HTML."""
    rows = []
    for e in entries:
        klass = e["overall"] if e["overall"] in ("green", "amber", "red") else ""
        rows.append(
            f"<tr><td><a href=\"{html.escape(e['href'])}\">version {e['version']}</a></td>"
            f"<td>{html.escape(str(e['algorithm']))}</td><td>{utc(e['created_at'])}</td>"
            f"<td>{utc(e['time_from'])} to<br>{utc(e['time_to'])}</td>"
            f"<td class=\"{klass} verdict\">{html.escape(str(e['verdict'] or '-'))}</td>"
            f"<td>{number(e['before_m'], 'm')}</td><td>{number(e['after_m'], 'm')}</td><td>{e['n_warnings']}</td></tr>")
    body = "".join(rows) or '<tr><td colspan="8">no reports yet</td></tr>'
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>radar-bias reports</title><style>{CSS}</style></head><body>
<h1>radar-bias reports</h1>
<p>Warehouse {html.escape(str(root))}: {len(entries)} report(s), newest first.</p>
<table class="index"><tr><th>report</th><th>algorithm</th><th>published</th><th>data</th><th>first screen</th>
<th>consistency before, m RMS</th><th>after, m RMS</th><th>warnings</th></tr>{body}</table>
</body></html>
"""


def write_index(warehouse) -> Path:
    """Rewrite the warehouse's report index (written whole, then renamed into place)."""
    path = warehouse.root / INDEX
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".index-{os.getpid()}.tmp")
    tmp.write_text(render_index(report_entries(warehouse.root), warehouse.root))
    tmp.replace(path)
    return path
