"""Say what was left out: per radar, the plots an estimate used and those that took no part, why.

Every plot of a track (a plot with an aircraft key: an identity or the radar's own track
number) is counted once, under the first reason that applies:

- ``used``: it lies in an encounter the estimate used;
- ``encounter_left_out``: in an encounter the estimator left out (too short, a fit that failed);
- ``no_partner``: placed, but no other radar's track of the same aircraft overlaps it; for a plot
  without identity, its track found no track of another radar to link to (``primary_plots``);
- ``ambiguous_link``: its identity-less track agreed with two aircraft, or another track claimed
  the same aircraft (``primary_plots``): not linked;
- ``no_position``: no altitude and no linked height, so no position (a primary plot outside its
  partner's span, a plot of a radar whose tracks have no identity and were not linked).

``plots = used + encounter_left_out + no_partner + ambiguous_link + no_position`` for every radar.
A radar with plots and none used is left out of the estimate: ``left_out_warnings`` says so.
"""

from __future__ import annotations

import json

import polars as pl

REASONS = ("encounter_left_out", "no_partner", "ambiguous_link", "no_position")

# per radar: the tracked plots and where each went (used_encounters registered by the caller)
ACCOUNT_SQL = """
WITH tracked AS (
    SELECT radar, sum(n_plots)::BIGINT AS plots FROM tracks GROUP BY radar
),
placed AS (
    SELECT radar, track_id, count(*) AS n FROM track_plots GROUP BY radar, track_id
),
in_encounter AS (
    SELECT DISTINCT track_id, encounter_id FROM encounters
),
placed_by_radar AS (
    SELECT
        p.radar,
        sum(CASE WHEN u.encounter_id IS NOT NULL THEN p.n ELSE 0 END)::BIGINT AS used,
        sum(CASE WHEN e.encounter_id IS NOT NULL AND u.encounter_id IS NULL THEN p.n ELSE 0 END)::BIGINT
            AS encounter_left_out,
        sum(CASE WHEN e.encounter_id IS NULL THEN p.n ELSE 0 END)::BIGINT AS placed_alone,
        sum(p.n)::BIGINT AS placed
    FROM placed AS p
    LEFT JOIN in_encounter AS e USING (track_id)
    LEFT JOIN used_encounters AS u ON u.encounter_id = e.encounter_id
    GROUP BY p.radar
),
unplaced AS (  -- the identity-less plots the association could not link, by reason
    SELECT radar,
           count(*) FILTER (WHERE status = 'no partner') AS no_partner,
           count(*) FILTER (WHERE status = 'ambiguous link') AS ambiguous_link
    FROM primary_plots GROUP BY radar
)
SELECT
    t.radar,
    t.plots,
    coalesce(p.used, 0)::BIGINT AS used,
    coalesce(p.encounter_left_out, 0)::BIGINT AS encounter_left_out,
    (coalesce(p.placed_alone, 0) + coalesce(x.no_partner, 0))::BIGINT AS no_partner,
    coalesce(x.ambiguous_link, 0)::BIGINT AS ambiguous_link,
    (t.plots - coalesce(p.placed, 0) - coalesce(x.no_partner, 0) - coalesce(x.ambiguous_link, 0))::BIGINT AS no_position
FROM tracked AS t
LEFT JOIN placed_by_radar AS p USING (radar)
LEFT JOIN unplaced AS x USING (radar)
ORDER BY t.radar
"""

def account_json(account: pl.DataFrame) -> str:
    """The account as the version keeps it (``versions.plot_account``): JSON {radar: {plots, used, reasons...}}."""
    return json.dumps({row["radar"]: {k: int(v) for k, v in row.items() if k != "radar"} for row in account.to_dicts()},
                      sort_keys=True)


def left_out_warnings(account: pl.DataFrame) -> list[str]:
    """One warning per radar that has plots but none used: how many plots, and why they took no part."""
    out = []
    for row in account.filter((pl.col("plots") > 0) & (pl.col("used") == 0)).to_dicts():
        why = ", ".join(f"{row[r]:,} {r.replace('_', ' ')}" for r in REASONS if row[r])
        out.append(f"radar {row['radar']}: {row['plots']:,} plots and no estimate; they took no part: {why}")
    return out
