"""Association of plots without identity: a primary radar's tracks linked to the same aircraft's
tracks seen by radars with identity and altitude, so that its plots get a height and a position.

A primary radar measures slant range, azimuth and time; its tracker numbers its tracks. Such a
track (aircraft key ``T:<radar>:<track>``) is held against every track with identity (Mode S
address or Mode 3/A code) of another radar that overlaps it in time: at each of its plot times
the reference track's position is interpolated and seen from the primary site, giving the
residuals ``dr = measured range - predicted``, ``da = measured azimuth - predicted``. With the
primary radar's range and azimuth bias ``b`` removed, a pair's cost is the median over their
common plots of the distance ``sqrt((dr - b_r)^2 + (range (da - b_a))^2)``, metres.

- **A first estimate of b by vote**, so that large biases do not break the link: every pair's
  median residuals (over a sample of its plots) within the search window vote in a 2-D histogram;
  the true pairs pile up at ``b``, the others spread thinly. ``b`` is the median of the pairs in
  the densest cell and its neighbours.
- **Gate and unique assignment:** a pair links when its cost is within ``gate_m`` over at least
  ``min_common_plots`` common plots. A track whose second-best aircraft costs less than
  ``ambiguity_ratio`` times its best is ambiguous and not linked; two of a radar's tracks that
  overlap in time and claim one aircraft keep the clearly better (by the same ratio), else
  neither. Ambiguous tracks are counted.
- **Iterated with the estimate:** ``b`` is re-estimated from the linked pairs (median residuals),
  the pairs are gated again, until the links no longer change (at most ``iterations``).

A linked plot's height is the reference track's height interpolated at its time (the reported
altitude's height: the estimators fit each encounter's height offset for all its plots alike),
and its position is placed from its own measured range and azimuth at that height, as ingest
places any plot. The reference positions are taken as measured: their radars' biases (a few
hundred metres at most) are in the cost and are absorbed by the gate.

Pure: frames and sites in, a frame out (``associate``); the ``primary_plots`` stage runs it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline import geometry

LINKED, NO_PARTNER, AMBIGUOUS, OUTSIDE, HAS_SSR = (
    "linked", "no partner", "ambiguous link", "outside partner", "radar has SSR tracks",
)


@dataclass(frozen=True)
class AssociationSettings:
    """The association's settings (``[association]`` in the configuration, and ``gap_limit_s``)."""

    gate_m: float = 1000.0
    ambiguity_ratio: float = 2.0
    min_common_plots: int = 10
    search_range_m: float = 3000.0
    search_azimuth_deg: float = 2.0
    iterations: int = 6
    gap_limit_s: float = 60.0


OUTPUT_SCHEMA = {
    "plot_id": pl.Int64, "track_id": pl.Utf8, "radar": pl.Utf8, "status": pl.Utf8, "partner_track_id": pl.Utf8,
    "address": pl.Utf8, "mode3a": pl.Utf8, "link_cost_m": pl.Float64, "range_bias_m": pl.Float64,
    "azimuth_bias_deg": pl.Float64, "time_s": pl.Float64, "range_m": pl.Float64, "azimuth_deg": pl.Float64,
    "height_m": pl.Float64, "lat_deg": pl.Float64, "lon_deg": pl.Float64, "east_m": pl.Float64,
    "north_m": pl.Float64, "up_m": pl.Float64,
}


class _References:
    """The reference tracks (with identity and positions) as sorted arrays, for interpolation."""

    def __init__(self, ref: pl.DataFrame, frame: geometry.Frame):
        ref = ref.sort("track_id", "time_s", "plot_id")
        self.track_ids, first = np.unique(ref["track_id"].to_numpy(), return_index=True)
        self.index = np.searchsorted(self.track_ids, ref["track_id"].to_numpy())
        self.t = ref["time_s"].to_numpy()
        enu = np.stack([ref["east_m"].to_numpy(), ref["north_m"].to_numpy(), ref["up_m"].to_numpy()], -1)
        self.ecef = frame.from_enu(enu)
        self.h = ref["height_m"].to_numpy()
        self.radar = ref["radar"].to_numpy()[first]
        self.address = ref["address"].to_numpy()[first]
        self.mode3a = ref["mode3a"].to_numpy()[first]
        self.identity = np.array([a if a is not None else f"A:{m}" for a, m in zip(self.address, self.mode3a)])
        self.start = np.minimum.reduceat(self.t, first) if first.size else np.array([])
        self.end = np.maximum.reduceat(self.t, first) if first.size else np.array([])
        span = max(float(self.t.max() - self.t.min()) if self.t.size else 0.0, 1.0) + 10.0
        self._t0 = float(self.t.min()) if self.t.size else 0.0
        self._span = span
        self._key = self.index * span + (self.t - self._t0)

    def at(self, j: np.ndarray, t: np.ndarray, gap_limit_s: float):
        """Reference tracks ``j`` interpolated at times ``t``: (ok, ecef, height); ok where two of
        its plots no further apart than the gap limit bracket the time."""
        key = j * self._span + (t - self._t0)
        hi = np.searchsorted(self._key, key, side="left")
        hi = np.clip(hi, 1, self._key.size - 1)
        lo = hi - 1
        exact = self._key[hi] == key
        lo = np.where(exact, hi, lo)
        ok = (self.index[lo] == j) & (self.index[hi] == j) & (self.t[lo] <= t) & (self.t[hi] >= t)
        ok &= (self.t[hi] - self.t[lo]) <= gap_limit_s
        dt = self.t[hi] - self.t[lo]
        w = np.where(dt > 0, (t - self.t[lo]) / np.where(dt > 0, dt, 1.0), 0.0)
        ecef = self.ecef[lo] + w[:, None] * (self.ecef[hi] - self.ecef[lo])
        h = self.h[lo] + w * (self.h[hi] - self.h[lo])
        return ok, ecef, h


def _residuals(site, rng, az, ecef):
    """Measured minus predicted range (m) and azimuth (deg) of plots against positions ``ecef``."""
    pr, pa, _ = geometry.ecef_to_plot(site.frame.origin_ecef, site.frame.rotation, ecef)
    return rng - pr, geometry.wrap_difference_deg(az - pa)


@dataclass
class _Pair:
    subject: int
    ref: int
    n: int
    cost: float


def _vote(dr: np.ndarray, da: np.ndarray, s: AssociationSettings) -> tuple[float, float]:
    """The densest cell (with its neighbours) of the pairs' median residuals: a first bias."""
    keep = (np.abs(dr) < s.search_range_m) & (np.abs(da) < s.search_azimuth_deg)
    if not keep.any():
        return 0.0, 0.0
    dr, da = dr[keep], da[keep]
    bins_r = np.arange(-s.search_range_m, s.search_range_m + 1e-9, 200.0)
    bins_a = np.arange(-s.search_azimuth_deg, s.search_azimuth_deg + 1e-9, 0.1)
    hist, _, _ = np.histogram2d(dr, da, [bins_r, bins_a])
    padded = np.pad(hist, 1)
    smooth = sum(padded[1 + i:padded.shape[0] - 1 + i, 1 + k:padded.shape[1] - 1 + k]
                 for i in (-1, 0, 1) for k in (-1, 0, 1))
    i, k = np.unravel_index(np.argmax(smooth), smooth.shape)
    near = (np.abs(dr - 0.5 * (bins_r[i] + bins_r[i + 1])) < 300.0) & (np.abs(da - 0.5 * (bins_a[k] + bins_a[k + 1])) < 0.15)
    return float(np.median(dr[near])), float(np.median(da[near]))


def _radar_links(sub: pl.DataFrame, refs: _References, site, s: AssociationSettings):
    """Links of one primary radar's tracks: (per subject track: status, ref index, cost), bias."""
    tracks = sub.partition_by("track_id", maintain_order=True)
    n_sub = len(tracks)
    data = []
    for tr in tracks:
        t = tr["time_s"].to_numpy()
        cand = np.nonzero((refs.radar != site.id) & (refs.start <= t[-1]) & (refs.end >= t[0]))[0]
        data.append((t, tr["range_m"].to_numpy(), tr["azimuth_deg"].to_numpy(), cand))
    # 1. the vote, on a sample of each track's plots
    med_r, med_a, pair_s, pair_j = [], [], [], []
    for k, (t, rng, az, cand) in enumerate(data):
        if cand.size == 0:
            continue
        pick = np.unique(np.linspace(0, t.size - 1, min(t.size, 16)).round().astype(int))
        jj = np.repeat(cand, pick.size)
        ii = np.tile(pick, cand.size)
        ok, ecef, _ = refs.at(jj, t[ii], s.gap_limit_s)
        dr, da = _residuals(site, rng[ii], az[ii], ecef)
        dr, da = np.where(ok, dr, np.nan).reshape(cand.size, pick.size), np.where(ok, da, np.nan).reshape(cand.size, pick.size)
        enough = np.sum(ok.reshape(cand.size, pick.size), axis=1) >= min(4, pick.size)
        if not enough.any():
            continue
        with np.errstate(all="ignore"):
            med_r.append(np.nanmedian(dr[enough], axis=1))
            med_a.append(np.nanmedian(da[enough], axis=1))
        pair_s.append(np.full(int(enough.sum()), k))
        pair_j.append(cand[enough])
    status = np.full(n_sub, NO_PARTNER, dtype=object)
    best_ref = np.full(n_sub, -1)
    best_cost = np.full(n_sub, np.nan)
    if not med_r:
        return status, [[] for _ in range(n_sub)], best_cost, (0.0, 0.0)
    med_r, med_a = np.concatenate(med_r), np.concatenate(med_a)
    pair_s, pair_j = np.concatenate(pair_s), np.concatenate(pair_j)
    bias = _vote(med_r, med_a, s)
    spans = np.array([[d[0][0], d[0][-1]] for d in data])
    previous = None
    for _ in range(s.iterations):
        # 2. candidates near the current bias (by the sampled medians), then every common plot
        mean_range = np.array([np.median(data[k][1]) for k in pair_s])
        near = (np.abs(med_r - bias[0]) < 3 * s.gate_m) & (np.abs(np.radians(med_a - bias[1]) * mean_range) < 3 * s.gate_m)
        pairs: list[_Pair] = []
        resid_r, resid_a = {}, {}
        for k in np.unique(pair_s[near]):
            t, rng, az, _ = data[k]
            cand = pair_j[near & (pair_s == k)]
            jj = np.repeat(cand, t.size)
            ii = np.tile(np.arange(t.size), cand.size)
            ok, ecef, _ = refs.at(jj, t[ii], s.gap_limit_s)
            dr, da = _residuals(site, rng[ii], az[ii], ecef)
            dist = np.hypot(dr - bias[0], np.radians(da - bias[1]) * rng[ii])
            for m, j in enumerate(cand):
                sel = ok[m * t.size:(m + 1) * t.size]
                if sel.sum() < s.min_common_plots:
                    continue
                cost = float(np.median(dist[m * t.size:(m + 1) * t.size][sel]))
                if cost <= s.gate_m * s.ambiguity_ratio:
                    pairs.append(_Pair(int(k), int(j), int(sel.sum()), cost))
                    resid_r[(k, j)] = dr[m * t.size:(m + 1) * t.size][sel]
                    resid_a[(k, j)] = da[m * t.size:(m + 1) * t.size][sel]
        status, best_ref, best_cost = _assign(pairs, refs, spans, n_sub, s)
        linked = [(k, best_ref[k]) for k in range(n_sub) if status[k] == LINKED]
        if linked:
            all_r = np.concatenate([resid_r[p] for p in linked])
            all_a = np.concatenate([resid_a[p] for p in linked])
            new_bias = (float(np.median(all_r)), float(np.median(all_a)))
        else:
            new_bias = bias
        key = tuple(best_ref[k] if status[k] == LINKED else -1 for k in range(n_sub))
        moved = abs(new_bias[0] - bias[0]) > 1.0 or abs(new_bias[1] - bias[1]) > 0.001
        bias = new_bias
        if key == previous and not moved:
            break
        previous = key
    # every track of the linked aircraft that agreed within the gate, best first: heights from
    # the next where the best does not cover a plot
    partners = [[] for _ in range(n_sub)]
    for p in sorted(pairs, key=lambda p: p.cost):
        if status[p.subject] == LINKED and p.cost <= s.gate_m and refs.identity[p.ref] == refs.identity[best_ref[p.subject]]:
            partners[p.subject].append(p.ref)
    return status, partners, best_cost, bias


def _assign(pairs, refs: _References, spans, n_sub, s: AssociationSettings):
    """Gate, ambiguity and unique assignment of the scored pairs."""
    status = np.full(n_sub, NO_PARTNER, dtype=object)
    best_ref = np.full(n_sub, -1)
    best_cost = np.full(n_sub, np.nan)
    by_subject: dict[int, dict[str, _Pair]] = {}
    for p in pairs:  # per subject track, the best pair of each aircraft (identity)
        ident = refs.identity[p.ref]
        mine = by_subject.setdefault(p.subject, {})
        if ident not in mine or p.cost < mine[ident].cost:
            mine[ident] = p
    claims: dict[str, list[int]] = {}
    for k, per_ident in by_subject.items():
        ranked = sorted(per_ident.values(), key=lambda p: p.cost)
        best = ranked[0]
        if best.cost > s.gate_m:
            continue
        if len(ranked) > 1 and ranked[1].cost < s.ambiguity_ratio * best.cost:
            status[k] = AMBIGUOUS
            continue
        status[k], best_ref[k], best_cost[k] = LINKED, best.ref, best.cost
        claims.setdefault(refs.identity[best.ref], []).append(k)
    for ks in claims.values():  # one aircraft, two of this radar's tracks at once: the clearly better, else none
        if len(ks) < 2:
            continue
        ks = sorted(ks, key=lambda k: best_cost[k])
        for a_i, a in enumerate(ks):
            for b in ks[a_i + 1:]:
                if spans[a][0] <= spans[b][1] and spans[b][0] <= spans[a][1]:
                    worse = b
                    status[worse] = AMBIGUOUS
                    if s.ambiguity_ratio * best_cost[a] > best_cost[b]:
                        status[a] = AMBIGUOUS
    for k in range(n_sub):
        if status[k] != LINKED:
            best_ref[k] = -1
    return status, best_ref, best_cost


def associate(plots: pl.DataFrame, sites, frame: geometry.Frame, settings: AssociationSettings) -> pl.DataFrame:
    """Link the identity-less tracks of ``plots`` and place their plots.

    ``plots`` holds rows of role ``subject`` (plots of identity-less tracks: track_id, radar,
    plot_id, time_s, range_m, azimuth_deg, radar_has_identity, is_psr) and ``reference`` (placed
    plots of tracks with identity: also address, mode3a, height_m, east_m, north_m, up_m). Returns
    one row per subject plot (``OUTPUT_SCHEMA``): its status (linked, no partner, ambiguous link,
    outside partner: linked but its time not covered by the partner; radar has SSR tracks: a
    radar with identity tracks of its own whose track is not of PSR plots), the partner and its
    identity, the link's cost, the radar's bias as the association estimated it, and for a
    linked plot its height and position."""
    subject = plots.filter(pl.col("role") == "subject").sort("radar", "track_id", "time_s", "plot_id")
    if subject.height == 0:
        return pl.DataFrame(schema=OUTPUT_SCHEMA)
    refs = _References(plots.filter(pl.col("role") == "reference"), frame)
    by_id = {site.id: site for site in sites}
    out = []
    for (radar,), whole in subject.partition_by("radar", as_dict=True, maintain_order=True).items():
        # a radar with identity tracks of its own links only its tracks of PSR plots (its PSR sensor)
        flags = whole.group_by("track_id").agg((~pl.col("radar_has_identity") | pl.col("is_psr")).all().alias("linkable"))
        whole = whole.join(flags, on="track_id").sort("track_id", "time_s", "plot_id")
        for linkable in (True, False):
            sub = whole.filter(pl.col("linkable") == linkable)
            if sub.height:
                out.append(_radar_plots(sub, linkable and refs.t.size > 0, refs, by_id[radar], frame, settings))
    return pl.concat(out).sort("plot_id")


def _radar_plots(sub: pl.DataFrame, linkable: bool, refs: _References, site, frame: geometry.Frame,
                 settings: AssociationSettings) -> pl.DataFrame:
    """One radar's identity-less plots (sorted by track and time): linked and placed (``linkable``),
    else all of status 'radar has SSR tracks'."""
    n = sub.height
    cols = {c: np.full(n, np.nan) for c in ("link_cost_m", "height_m", "lat_deg", "lon_deg", "east_m", "north_m", "up_m")}
    status = np.full(n, HAS_SSR, dtype=object)
    partner = np.full(n, None, dtype=object)
    address, mode3a = partner.copy(), partner.copy()
    bias = (np.nan, np.nan)
    if linkable:
        tstatus, tpartners, tcost, bias = _radar_links(sub, refs, site, settings)
        track_of_plot = np.unique(sub["track_id"].to_numpy(), return_inverse=True)[1]
        # partition_by keeps first-seen order; the frame is sorted by track_id, so the two agree
        status = tstatus[track_of_plot].copy()
        cols["link_cost_m"] = tcost[track_of_plot]
        t, rng, az = sub["time_s"].to_numpy(), sub["range_m"].to_numpy(), sub["azimuth_deg"].to_numpy()
        linked = status == LINKED
        ref_of_plot = np.full(n, -1)
        h = np.full(n, np.nan)
        for rank in range(max((len(p) for p in tpartners), default=0)):
            j = np.array([p[rank] if len(p) > rank else -1 for p in tpartners])[track_of_plot]
            todo = linked & (ref_of_plot < 0) & (j >= 0)
            if not todo.any():
                continue
            ok, _, hj = refs.at(np.where(todo, j, 0), t, settings.gap_limit_s)
            take = todo & ok
            ref_of_plot[take], h[take] = j[take], hj[take]
        status[linked & (ref_of_plot < 0)] = OUTSIDE
        reachable = np.isfinite(h) & (rng > np.abs(np.nan_to_num(h) - site.alt_m) + 1.0)
        status[linked & (ref_of_plot >= 0) & ~reachable] = OUTSIDE
        place = linked & (ref_of_plot >= 0) & reachable
        if place.any():
            ecef = geometry.plot_to_ecef(site.frame.origin_ecef, site.frame.rotation, rng[place], az[place], h[place])
            lat, lon, _ = geometry.ecef_to_geodetic(ecef)
            enu = frame.to_enu(ecef)
            cols["height_m"][place], cols["lat_deg"][place], cols["lon_deg"][place] = h[place], lat, lon
            cols["east_m"][place], cols["north_m"][place], cols["up_m"][place] = enu[:, 0], enu[:, 1], enu[:, 2]
        best = np.array([p[0] if p else -1 for p in tpartners])[track_of_plot]
        named = np.where(ref_of_plot >= 0, ref_of_plot, best)
        has = linked & (named >= 0)
        partner[has] = refs.track_ids[named[has]]
        address[has] = refs.address[named[has]]
        mode3a[has] = refs.mode3a[named[has]]
    return pl.DataFrame({
        "plot_id": sub["plot_id"], "track_id": sub["track_id"], "radar": sub["radar"],
        "status": pl.Series(status.astype(str)), "partner_track_id": pl.Series(partner.tolist(), dtype=pl.Utf8),
        "address": pl.Series(address.tolist(), dtype=pl.Utf8), "mode3a": pl.Series(mode3a.tolist(), dtype=pl.Utf8),
        "link_cost_m": pl.Series(cols["link_cost_m"], nan_to_null=True),
        "range_bias_m": pl.Series(np.full(n, bias[0]), nan_to_null=True),
        "azimuth_bias_deg": pl.Series(np.full(n, bias[1]), nan_to_null=True),
        "time_s": sub["time_s"], "range_m": sub["range_m"], "azimuth_deg": sub["azimuth_deg"],
        **{c: pl.Series(cols[c], nan_to_null=True) for c in ("height_m", "lat_deg", "lon_deg", "east_m", "north_m", "up_m")},
    }, schema=OUTPUT_SCHEMA)
