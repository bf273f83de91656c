"""Every table the pipeline writes: its columns and types, its grain, one line on what it is.

Stages check their output against these (``check``); the README's table reference
is generated from them (``markdown``), and a test keeps the two equal.
"""

from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

TS = pa.timestamp("us", tz="UTC")


@dataclass(frozen=True)
class Table:
    """One table: its name, grain, a line on what it is, its columns (name, type, meaning).

    ``stage`` marks the stage tables (``stages/<name>/`` in the warehouse, one view each):
    those the SQL stages make and those the estimators write.
    """

    name: str
    grain: str
    description: str
    columns: tuple[tuple[str, pa.DataType, str], ...]
    stage: bool = False

    @property
    def schema(self) -> pa.Schema:
        """The arrow schema."""
        return pa.schema([(name, kind) for name, kind, _ in self.columns])

    @property
    def names(self) -> list[str]:
        """The column names, in order."""
        return [name for name, _, _ in self.columns]


def _t(name, grain, description, *columns, stage=False):
    return Table(name, grain, description, tuple(columns), stage)


PLOTS = _t(
    "plots",
    "one row per accepted plot",
    "Accepted plots, partitioned by day and radar, with geodetic and network-frame positions.",
    ("plot_id", pa.int64(), "unique plot id: ingest file number * 2^32 + row"),
    ("radar", pa.string(), "radar id, as in the sites file"),
    ("time", TS, "plot time (UTC) as reported"),
    ("range_m", pa.float64(), "measured slant range, metres"),
    ("azimuth_deg", pa.float64(), "measured azimuth, degrees clockwise from true north"),
    ("altitude_ft", pa.float64(), "reported altitude, feet; NULL for a primary-only plot"),
    ("address", pa.string(), "Mode S address, 6 upper-case hex digits"),
    ("mode3a", pa.string(), "Mode 3/A code, 4 octal digits"),
    ("track_number", pa.int64(), "the radar's own track number"),
    ("report_type", pa.string(), "ASTERIX I048/020 TYP (PSR, SSR, SSR+PSR, Mode S all-call, Mode S roll-call, ...+PSR); NULL from CSV"),
    ("mode3a_v", pa.bool_(), "I048/070 V: the Mode 3/A code is not validated (then mode3a is NULL); NULL when not given"),
    ("mode3a_g", pa.bool_(), "I048/070 G: the code is garbled (then mode3a is NULL); NULL when not given"),
    ("mode3a_l", pa.bool_(), "I048/070 L: the code was not extracted in this scan (the radar's smoothed code; kept by default, see ingest.mode3a_codes)"),
    ("fl_v", pa.bool_(), "I048/090 V: the flight level is not validated (then altitude_ft is NULL); NULL when not given"),
    ("fl_g", pa.bool_(), "I048/090 G: the flight level is garbled (then altitude_ft is NULL); NULL when not given"),
    ("aircraft_key", pa.string(), "S:<address>, else A:<mode3a>:<radar>:<track>, else T:<radar>:<track>"),
    ("lat_deg", pa.float64(), "WGS-84 latitude of the measured position; NULL without altitude"),
    ("lon_deg", pa.float64(), "WGS-84 longitude"),
    ("height_m", pa.float64(), "height above the ellipsoid, metres (from altitude_ft)"),
    ("east_m", pa.float64(), "network-frame east, metres"),
    ("north_m", pa.float64(), "network-frame north, metres"),
    ("up_m", pa.float64(), "network-frame up, metres"),
    ("source_sha256", pa.string(), "content hash of the file the plot came from"),
)

PLOT_FLAGS = ("mode3a_v", "mode3a_g", "mode3a_l", "fl_v", "fl_g")

REJECTS = _t(
    "rejects",
    "one row per rejected input row (or per unreadable file)",
    "Input that was not accepted, with where it was and why.",
    ("source", pa.string(), "input file path"),
    ("location", pa.string(), "'line N' (CSV, header is line 1), 'row N' (Parquet, from 0), 'byte N' (ASTERIX, from 0) or 'file'"),
    ("reason", pa.string(), "why it was rejected; several reasons are joined by '; '"),
    ("raw", pa.string(), "the row's values as JSON"),
    ("source_sha256", pa.string(), "content hash of the input file"),
)
# the rejects view adds `resolved`: NULL, or how a later ingest took the row in (table resolved)

RESOLVED = _t(
    "resolved",
    "one row per rejected row taken in later",
    "Rejects taken in by a later ingest of the same file (their radar was added to the sites file); "
    "the rejects view shows them in its column `resolved`.",
    ("source_sha256", pa.string(), "content hash of the file the reject is of"),
    ("location", pa.string(), "the reject's location"),
    ("resolution", pa.string(), "what happened: 'accepted as plot N on <time>: radar R is in the sites file now'"),
    ("resolved_by", pa.string(), "the manifest entry (source_sha256) that committed the plots taken in"),
)

MANIFEST = _t(
    "manifest",
    "one row per ingested file content",
    "Files ingested, by content hash; re-ingesting a listed hash is a no-op.",
    ("source_sha256", pa.string(), "content hash"),
    ("file_number", pa.int64(), "sequence number of the ingest (high bits of plot_id)"),
    ("source", pa.string(), "path as given at ingest"),
    ("size_bytes", pa.int64(), "file size"),
    ("ingested_at", TS, "when"),
    ("n_read", pa.int64(), "rows read (ASTERIX: records, and bad pieces between them)"),
    ("n_accepted", pa.int64(), "rows accepted (ASTERIX: plots and CAT034 service messages)"),
    ("n_rejected", pa.int64(), "rows rejected (n_read = n_accepted + n_rejected)"),
)

SERVICE_MESSAGES = _t(
    "service_messages",
    "one row per ASTERIX CAT034 record",
    "Monoradar service messages (north markers, sector crossings, ...), with the advisory site facts they carry.",
    ("location", pa.string(), "'byte N' in the input file"),
    ("sac", pa.int64(), "I034/010 system area code"),
    ("sic", pa.int64(), "I034/010 system identification code"),
    ("radar", pa.string(), "the site with this SAC/SIC; NULL when the sites file has none"),
    ("time", TS, "I034/030 time of day, dated as the plots are"),
    ("message_type", pa.string(), "I034/000: north marker, sector crossing, geographical filtering, jamming strobe"),
    ("sector_deg", pa.float64(), "I034/020 sector azimuth, degrees"),
    ("rotation_s", pa.float64(), "I034/041 antenna rotation period, seconds"),
    ("site_lat_deg", pa.float64(), "I034/120 site latitude (WGS-84)"),
    ("site_lon_deg", pa.float64(), "I034/120 site longitude"),
    ("site_height_m", pa.float64(), "I034/120 site height, metres"),
    ("source", pa.string(), "input file path"),
    ("source_sha256", pa.string(), "content hash of the input file"),
)

ADSB_REPORTS = _t(
    "adsb_reports",
    "one row per ASTERIX CAT021 record",
    "ADS-B target reports (CAT021 editions 0.23, 0.26, 2.x), for independent checks only: no estimator reads them.",
    ("location", pa.string(), "'byte N' in the input file"),
    ("sac", pa.int64(), "I021/010 system area code of the ground station"),
    ("sic", pa.int64(), "I021/010 system identification code"),
    ("time", TS, "time of applicability for position (I021/071; else of reception, I021/073; 0.2x: I021/030), dated as the plots are"),
    ("address", pa.string(), "I021/080 target address, 6 upper-case hex digits"),
    ("lat_deg", pa.float64(), "WGS-84 latitude (I021/131 high resolution, else I021/130)"),
    ("lon_deg", pa.float64(), "WGS-84 longitude"),
    ("flight_level", pa.float64(), "I021/145 flight level (pressure altitude / 100 ft)"),
    ("geometric_height_ft", pa.float64(), "I021/140 geometric height, feet (above the WGS-84 ellipsoid)"),
    ("nucp_nic", pa.int64(), "I021/090 NUCp (0.2x) or NIC (2.x)"),
    ("nacp", pa.int64(), "I021/090 NACp (2.x); NULL in 0.2x"),
    ("sil", pa.int64(), "I021/090 SIL (2.x); NULL in 0.2x"),
    ("ground", pa.bool_(), "I021/040 GBS: the target says it is on the ground"),
    ("edition", pa.string(), "the CAT021 edition the record was read by: 2 (2.x), 0.26 or 0.23"),
    ("source", pa.string(), "input file path"),
    ("source_sha256", pa.string(), "content hash of the input file"),
)

SITES = _t(
    "sites",
    "one row per site record; a changed site is a new record",
    "Radar sites as ingested; the newest record per radar is in force.",
    ("radar", pa.string(), "radar id"),
    ("lat_deg", pa.float64(), "site latitude"),
    ("lon_deg", pa.float64(), "site longitude"),
    ("alt_m", pa.float64(), "site height above the ellipsoid, metres"),
    ("rotation_s", pa.float64(), "antenna rotation period, seconds"),
    ("sigma_range_m", pa.float64(), "range noise, 1 sigma"),
    ("sigma_azimuth_deg", pa.float64(), "azimuth noise, 1 sigma"),
    ("sac", pa.int64(), "ASTERIX SAC"),
    ("sic", pa.int64(), "ASTERIX SIC"),
    ("altitude_reference", pa.string(), "'pressure' (the default: reported altitudes are pressure altitudes) or 'geometric'"),
    ("recorded_at", TS, "when this record was first ingested"),
    ("site_sha256", pa.string(), "hash of the record's values"),
)

TRACKS = _t(
    "tracks",
    "one row per track (one aircraft seen by one radar, no gap over tracks.gap_limit_s)",
    "Tracks from sql/tracks.sql.",
    ("track_id", pa.string(), "stable id: hash of radar, aircraft key and first plot time"),
    ("radar", pa.string(), "radar id"),
    ("aircraft_key", pa.string(), "as in plots"),
    ("address", pa.string(), "Mode S address, if any"),
    ("mode3a", pa.string(), "Mode 3/A code of the first plot that has one"),
    ("time_start", TS, "first plot"),
    ("time_end", TS, "last plot"),
    ("n_plots", pa.int64(), "plots in the track"),
    stage=True,
)

TRACK_PLOTS = _t(
    "track_plots",
    "one row per plot with a position of a track",
    "The placed plots of every track, from sql/track_plots.sql: the track -> plots join the later stages read.",
    ("track_id", pa.string(), "track"),
    ("radar", pa.string(), "radar id"),
    ("aircraft_key", pa.string(), "aircraft key"),
    ("plot_id", pa.int64(), "plot"),
    ("time", TS, "plot time (UTC) as reported"),
    ("range_m", pa.float64(), "measured slant range"),
    ("azimuth_deg", pa.float64(), "measured azimuth"),
    ("height_m", pa.float64(), "height from the reported altitude"),
    ("lat_deg", pa.float64(), "measured position"),
    ("lon_deg", pa.float64(), "measured position"),
    ("east_m", pa.float64(), "network frame"),
    ("north_m", pa.float64(), "network frame"),
    ("up_m", pa.float64(), "network frame"),
    ("sensor", pa.string(), "which sensor made the plot: 'psr', 'ssr' or 'combined' (SSR + PSR), from plots.report_type; NULL when not given"),
    stage=True,
)

PRIMARY_PLOTS = _t(
    "primary_plots",
    "one row per plot of a track without identity (a radar's own track numbers only)",
    "The association of plots without identity, from sql/primary_plots.sql and pipeline/association.py: "
    "each identity-less track linked to the same aircraft's track of a radar with identity and altitude, "
    "its plots given that track's height and placed, or the reason not.",
    ("plot_id", pa.int64(), "plot"),
    ("track_id", pa.string(), "its (identity-less) track"),
    ("radar", pa.string(), "radar id"),
    ("status", pa.string(), "'linked'; 'no partner' (no track agreed within the gate); 'ambiguous link' (two "
                            "aircraft agreed, or two tracks claimed one aircraft); 'outside partner' (linked, but "
                            "its time is not covered by the partner track); 'radar has SSR tracks' (a radar with "
                            "identity tracks: its PSR plots are not linked)"),
    ("partner_track_id", pa.string(), "the linked track (with identity)"),
    ("address", pa.string(), "the partner's Mode S address"),
    ("mode3a", pa.string(), "the partner's Mode 3/A code"),
    ("link_cost_m", pa.float64(), "median distance between the track's plots and the partner, seen from the site, "
                                  "after the bias below, metres"),
    ("range_bias_m", pa.float64(), "the radar's range bias as the association estimated it (relative to the "
                                   "reference radars' measured positions)"),
    ("azimuth_bias_deg", pa.float64(), "its azimuth bias, likewise"),
    ("time_s", pa.float64(), "plot time, seconds since the Unix epoch"),
    ("range_m", pa.float64(), "measured slant range"),
    ("azimuth_deg", pa.float64(), "measured azimuth"),
    ("height_m", pa.float64(), "the partner's height (from its reported altitude) at the plot's time; NULL unless linked"),
    ("lat_deg", pa.float64(), "the plot placed at that height"),
    ("lon_deg", pa.float64(), "the plot placed at that height"),
    ("east_m", pa.float64(), "network frame"),
    ("north_m", pa.float64(), "network frame"),
    ("up_m", pa.float64(), "network frame"),
    stage=True,
)

GRID = _t(
    "grid",
    "one row per placed plot",
    "Grid cell of each plot in the network frame, from sql/grid.sql.",
    ("plot_id", pa.int64(), "plot"),
    ("cell", pa.string(), "cell id '<size_m>_E<col>_N<row>', stable for a grid configuration"),
    ("cell_col", pa.int64(), "floor(east_m / cell_size_m)"),
    ("cell_row", pa.int64(), "floor(north_m / cell_size_m)"),
    stage=True,
)

ENCOUNTERS = _t(
    "encounters",
    "one row per track in an encounter",
    "One aircraft seen by two or more radars over a common span, from sql/encounters.sql.",
    ("encounter_id", pa.string(), "stable id"),
    ("track_id", pa.string(), "a track taking part"),
    ("radar", pa.string(), "its radar"),
    ("aircraft_key", pa.string(), "its aircraft key"),
    ("time_start", TS, "the track's first plot"),
    ("time_end", TS, "the track's last plot"),
    ("median_separation_m", pa.float64(), "median time-aligned distance to its partner tracks"),
    ("n_radars", pa.int64(), "radars in the encounter"),
    stage=True,
)

ENCOUNTER_PLOTS = _t(
    "encounter_plots",
    "one row per plot of an encounter; partitioned by part",
    "The input of the per-encounter fits: each Dask task reads one part.",
    ("encounter_id", pa.string(), "encounter"),
    ("part", pa.int64(), "partition (hash of encounter_id mod encounters.partitions)"),
    ("plot_id", pa.int64(), "plot"),
    ("radar", pa.string(), "radar id"),
    ("time_s", pa.float64(), "plot time, seconds since the Unix epoch"),
    ("range_m", pa.float64(), "measured slant range"),
    ("azimuth_deg", pa.float64(), "measured azimuth"),
    ("height_m", pa.float64(), "height from the reported altitude"),
    ("lat_deg", pa.float64(), "measured position"),
    ("lon_deg", pa.float64(), "measured position"),
    ("east_m", pa.float64(), "network frame"),
    ("north_m", pa.float64(), "network frame"),
    ("up_m", pa.float64(), "network frame"),
    ("cell", pa.string(), "grid cell"),
    ("sensor", pa.string(), "which sensor made the plot: 'psr', 'ssr' or 'combined' (SSR + PSR), from plots.report_type; NULL when not given"),
    stage=True,
)

EPOCHS = _t(
    "epochs",
    "one row per encounter, epoch and covering radar; partitioned by part",
    "Common instants of an encounter covered by two or more radars, from sql/epochs.sql.",
    ("encounter_id", pa.string(), "encounter"),
    ("part", pa.int64(), "partition, as in encounter_plots"),
    ("epoch_s", pa.float64(), "the instant, seconds since the Unix epoch"),
    ("radar", pa.string(), "a radar whose track covers it"),
    stage=True,
)

TUPLES = _t(
    "tuples",
    "one row per encounter, epoch and radar; partitioned by cell_group",
    "Artificial simultaneous measurements: each radar's smoothed track at an epoch (nonparametric stage 1).",
    ("encounter_id", pa.string(), "encounter"),
    ("epoch_s", pa.float64(), "the instant"),
    ("radar", pa.string(), "radar"),
    ("east_m", pa.float64(), "smoothed position, network frame"),
    ("north_m", pa.float64(), "smoothed position, network frame"),
    ("w_ee", pa.float64(), "information (inverse covariance) of the position, east-east, 1/m^2"),
    ("w_en", pa.float64(), "east-north"),
    ("w_nn", pa.float64(), "north-north"),
    ("height_m", pa.float64(), "height of the aircraft then"),
    ("cell", pa.string(), "grid cell of the tuple's mean position"),
    ("cell_col", pa.int64(), "its column"),
    ("cell_row", pa.int64(), "its row"),
    ("cell_group", pa.int64(), "partition of cells: one Dask task each"),
    stage=True,
)

CELL_SETS = _t(
    "cell_sets",
    "one row per grid cell",
    "Uncertainty sets: per cell the quadratic q(s) = s'As - 2b's + c in the stacked shifts of its radars. With "
    "nonparametric.gradient_radius_cells > 0, from the tuples moved to their cell's centre by the first field's "
    "gradient, so not rebuilt from tuples alone.",
    ("cell", pa.string(), "grid cell"),
    ("cell_col", pa.int64(), "column"),
    ("cell_row", pa.int64(), "row"),
    ("radars", pa.list_(pa.string()), "radars in the cell, in the order of the unknowns (east, north each)"),
    ("a", pa.list_(pa.float64()), "A, row-major, (2m)^2 values"),
    ("b", pa.list_(pa.float64()), "b, 2m values"),
    ("c", pa.float64(), "c"),
    ("n_tuples", pa.int64(), "tuples in the cell"),
    ("n_by_radar", pa.list_(pa.int64()), "tuples each radar takes part in"),
    ("dof", pa.float64(), "expected value of q at the true shifts: sum over tuples of 2 (radars - 1)"),
    ("set_dim", pa.int64(), "dimension of the uncertainty set (2 = only the common shift is free)"),
    ("mean_height_m", pa.float64(), "mean aircraft height of the tuples"),
    stage=True,
)

SEGMENTS = _t(
    "segments",
    "one row per straight segment of a track",
    "Nearly straight pieces of tracks, from sql/segments.sql (time-robust estimator).",
    ("segment_id", pa.string(), "stable id"),
    ("track_id", pa.string(), "track"),
    ("radar", pa.string(), "radar id"),
    ("aircraft_key", pa.string(), "aircraft key"),
    ("time_start", TS, "first plot"),
    ("time_end", TS, "last plot"),
    ("n_plots", pa.int64(), "plots"),
    ("heading_deg", pa.float64(), "direction from first to last plot, clockwise from north"),
    ("length_m", pa.float64(), "distance from first to last plot"),
    stage=True,
)

SEGMENT_PLOTS = _t(
    "segment_plots",
    "one row per plot of a straight segment of an encounter's track; partitioned by part",
    "The input of the time-robust estimator, from sql/segment_plots.sql.",
    ("encounter_id", pa.string(), "encounter"),
    ("part", pa.int64(), "partition, as in encounter_plots"),
    ("segment_id", pa.string(), "segment"),
    ("radar", pa.string(), "radar id"),
    ("plot_id", pa.int64(), "plot"),
    ("time_s", pa.float64(), "plot time, seconds since the Unix epoch"),
    ("east_m", pa.float64(), "network frame"),
    ("north_m", pa.float64(), "network frame"),
    ("height_m", pa.float64(), "height from the reported altitude"),
    stage=True,
)

SEGMENT_PAIRS = _t(
    "segment_pairs",
    "one row per pair of segments of one aircraft seen by two radars over the same stretch; partitioned by cell_group",
    "Cross-track offsets between two radars' lines of one straight flight (time-robust stage 1).",
    ("encounter_id", pa.string(), "encounter"),
    ("segment_a", pa.string(), "segment of radar_a"),
    ("segment_b", pa.string(), "segment of radar_b"),
    ("radar_a", pa.string(), "radar"),
    ("radar_b", pa.string(), "radar"),
    ("normal_east", pa.float64(), "unit normal to the direction of flight, east"),
    ("normal_north", pa.float64(), "north"),
    ("cross_m", pa.float64(), "normal . (line b - line a) at the middle of the common stretch: measures normal . (s_b - s_a)"),
    ("cross_var_m2", pa.float64(), "its variance"),
    ("along_m", pa.float64(), "direction . (b - a) at a common instant (NULL if the segments do not overlap in time)"),
    ("along_var_m2", pa.float64(), "its variance"),
    ("direction_east", pa.float64(), "unit direction of flight, east"),
    ("direction_north", pa.float64(), "north"),
    ("speed_mps", pa.float64(), "ground speed"),
    ("height_m", pa.float64(), "mean height"),
    ("middle_east_m", pa.float64(), "the middle of the common stretch, where the offsets are measured (network frame, east)"),
    ("middle_north_m", pa.float64(), "north"),
    ("cell", pa.string(), "grid cell of the middle of the common stretch"),
    ("cell_col", pa.int64(), "its column"),
    ("cell_row", pa.int64(), "its row"),
    ("cell_group", pa.int64(), "partition of cells"),
    stage=True,
)

ENCOUNTER_HEIGHTS = _t(
    "encounter_heights",
    "one row per encounter and height-fit settings",
    "The field estimators' height pass: each encounter's height unknowns from one linearised fit with its own "
    "constants free, kept so that the next field estimate of the same plots and settings need not fit them again.",
    ("encounter_id", pa.string(), "encounter"),
    ("reference_m", pa.float64(), "mean reported height of its plots (the slope's origin), metres"),
    ("values", pa.list_(pa.float64()), "the height unknowns, in heights.terms order (offset m, slope m per km)"),
    ("cov", pa.list_(pa.float64()), "their covariance, row-major, in units of the site sigmas"),
    ("prior_mean", pa.list_(pa.float64()), "the prior mean they were fitted under (0, or the weather table's), as values"),
    ("n_plots", pa.int64(), "plots of the encounter when fitted"),
    ("plots_checksum", pa.int64(), "xor of their plots' hashes (id, time, range, azimuth, position, height) when fitted"),
    ("settings_key", pa.string(), "hash of the fit settings and the weather table the heights were fitted with"),
    stage=True,
)

CROSS_TRACK_SETS = Table(
    "cross_track_sets",
    "one row per grid cell",
    "As cell_sets, from the cross-track offsets of segment pairs only (time-robust estimator).",
    CELL_SETS.columns,
    stage=True,
)

RADAR_BIAS = _t(
    "radar_bias",
    "one row per radar per version",
    "Constant biases per radar.",
    ("version", pa.int64(), "version"),
    ("algorithm", pa.string(), "parametric, nonparametric or time-robust"),
    ("radar", pa.string(), "radar id"),
    ("range_bias_m", pa.float64(), "constant range bias, metres"),
    ("range_bias_sd_m", pa.float64(), "its standard deviation"),
    ("range_gain_ppm", pa.float64(), "range gain; NULL where not estimated"),
    ("range_gain_sd_ppm", pa.float64(), "its standard deviation"),
    ("azimuth_bias_deg", pa.float64(), "constant azimuth bias, degrees"),
    ("azimuth_bias_sd_deg", pa.float64(), "its standard deviation"),
    ("time_bias_s", pa.float64(), "time-stamp bias, seconds (relative: see versions.gauge); NULL where not estimated"),
    ("time_bias_sd_s", pa.float64(), "its standard deviation"),
    ("n_tracks", pa.int64(), "tracks of this radar used"),
    ("n_plots", pa.int64(), "plots of this radar used"),
    ("psr_range_bias_m", pa.float64(), "parametric, a radar reporting PSR and SSR plots: the range bias of its PSR "
                                       "plots (the columns above are then its SSR's; combined plots count as "
                                       "parametric.combined_plots says); NULL otherwise"),
    ("psr_range_bias_sd_m", pa.float64(), "its standard deviation"),
    ("psr_range_gain_ppm", pa.float64(), "the range gain of its PSR plots; NULL where not estimated"),
    ("psr_range_gain_sd_ppm", pa.float64(), "its standard deviation"),
    ("psr_azimuth_bias_deg", pa.float64(), "the azimuth bias of its PSR plots"),
    ("psr_azimuth_bias_sd_deg", pa.float64(), "its standard deviation"),
)

PSR_COLUMNS = ("psr_range_bias_m", "psr_range_bias_sd_m", "psr_range_gain_ppm", "psr_range_gain_sd_ppm",
               "psr_azimuth_bias_deg", "psr_azimuth_bias_sd_deg")

BIAS_FIELD = _t(
    "bias_field",
    "one row per radar per grid cell per version",
    "Position-dependent bias as a horizontal shift per cell.",
    ("version", pa.int64(), "version"),
    ("algorithm", pa.string(), "estimator"),
    ("radar", pa.string(), "radar id"),
    ("cell", pa.string(), "grid cell id"),
    ("center_lat_deg", pa.float64(), "cell centre latitude"),
    ("center_lon_deg", pa.float64(), "cell centre longitude"),
    ("shift_east_m", pa.float64(), "measured minus true horizontal position, east, metres"),
    ("shift_north_m", pa.float64(), "north, metres"),
    ("sd_east_m", pa.float64(), "standard deviation of shift_east_m (field estimators: the sandwich by encounter with the smoothing prior, floored at the model's; parametric: from its constants' covariance)"),
    ("sd_north_m", pa.float64(), "standard deviation of shift_north_m"),
    ("range_bias_m", pa.float64(), "the shift as this radar's local slant-range bias at the cell centre"),
    ("azimuth_bias_deg", pa.float64(), "the shift as this radar's local azimuth bias: degrees(across / ground_range)"),
    ("n_samples", pa.int64(), "measurements behind the estimate"),
)

HEIGHT_OFFSETS = _t(
    "height_offsets",
    "one row per encounter per version (every estimator with height unknowns: parametric, fitted with the "
    "global constants; nonparametric and time-robust, with each encounter's own constants free)",
    "Each encounter's fitted true height minus its reported (pressure) altitude: a meteorological "
    "by-product to hold against the day's QNH and temperature. View height_offsets_latest: the newest "
    "version of each algorithm; height_offsets_by_cell_hour: mean offset per cell and hour.",
    ("version", pa.int64(), "version"),
    ("algorithm", pa.string(), "estimator"),
    ("encounter_id", pa.string(), "encounter"),
    ("time_from", TS, "first plot"),
    ("time_to", TS, "last plot"),
    ("cell", pa.string(), "grid cell of the encounter's mean position"),
    ("mean_lat_deg", pa.float64(), "mean position of its plots"),
    ("mean_lon_deg", pa.float64(), "mean position of its plots"),
    ("reported_altitude_ft", pa.float64(), "mean reported altitude (the slope's origin)"),
    ("offset_m", pa.float64(), "true height minus reported altitude at reported_altitude_ft, metres"),
    ("offset_sd_m", pa.float64(), "its standard deviation"),
    ("slope_m_per_km", pa.float64(), "change of the offset per km of reported altitude; NULL where not estimated"),
    ("slope_sd_m_per_km", pa.float64(), "its standard deviation"),
    ("n_plots", pa.int64(), "plots of the encounter"),
)

VERSIONS = _t(
    "versions",
    "one row per published version (the catalog)",
    "What each version was computed from, how, and with which gauge.",
    ("version", pa.int64(), "version number, from 1"),
    ("created_at", TS, "publication time"),
    ("algorithm", pa.string(), "estimator"),
    ("variant", pa.string(), "estimator variant (parametric: nonlinear or linearized)"),
    ("terms", pa.string(), "estimated constants, comma-separated"),
    ("time_from", TS, "first plot time used"),
    ("time_to", TS, "last plot time used"),
    ("n_plots", pa.int64(), "plots used"),
    ("n_encounters", pa.int64(), "encounters used"),
    ("gauge", pa.string(), "how the unobservable part was fixed"),
    ("warnings", pa.string(), "observability and data warnings, one per line"),
    ("config_sha256", pa.string(), "hash of the configuration"),
    ("config_json", pa.string(), "the configuration itself"),
    ("input_fingerprint", pa.string(), "hash of the ingested files' content hashes"),
    ("code_version", pa.string(), "radar-bias version"),
    ("residual_sd", pa.float64(), "normalised residual standard deviation of the fit (1 = as the site sigmas)"),
    ("smoothing_lambda", pa.float64(), "field estimators: the smoothing weight used"),
    ("lambda_method", pa.string(), "field estimators: how it was chosen (discrepancy principle or fallback)"),
    ("residual_rms_by_radar", pa.string(),
     "parametric: RMS of each radar's normalised residuals, JSON {radar: rms} (1 = noise as the site sigmas)"),
    ("encounter_spread", pa.float64(),
     "parametric: spread of the encounters' own estimates about the fused one, in their own sds "
     "(sqrt of chi-square per degree of freedom; 1 when the model fits)"),
    ("sd_inflation", pa.float64(),
     "factor the published sds were multiplied by because the model does not fit (1: not inflated)"),
    ("plot_account", pa.string(),
     "per radar, JSON {radar: {plots, used, encounter_left_out, no_partner, ambiguous_link, no_position}}: "
     "every tracked plot once, used or under the reason it took no part (the sum is plots)"),
)

RADAR_BIAS_BLOCKS = _t(
    "radar_bias_blocks",
    "one row per radar, term and time block per version (parametric with --time-blocks; none without)",
    "Each radar's constants per time block of the version's window (README, Biases within the window): "
    "piecewise constant in time, neighbouring blocks tied by a random walk (parametric.block_walk_*), the "
    "gauge in every block. Blocks where the radar has no plot are not listed. radar_bias keeps the "
    "whole-window constants.",
    ("version", pa.int64(), "version"),
    ("algorithm", pa.string(), "estimator"),
    ("radar", pa.string(), "radar id"),
    ("term", pa.string(), "range, gain, azimuth or time (as --terms names them)"),
    ("unit", pa.string(), "m, ppm, deg or s"),
    ("time_from", TS, "start of the block (blocks of parametric.time_block_s, aligned to the epoch)"),
    ("time_to", TS, "end of the block (exclusive)"),
    ("estimate", pa.float64(), "the constant in the block"),
    ("sd", pa.float64(), "its standard deviation"),
    ("n_plots", pa.int64(), "plots of this radar in the block, in the encounters used"),
)

BIAS_HISTORY = _t(
    "bias_history",
    "one row per radar, term and version (a view over radar_bias and versions)",
    "Each radar's constants over the published versions, one term a row: `SELECT * FROM bias_history WHERE "
    "radar = 'KOLT' AND term = 'azimuth' ORDER BY time_from` is its trend. Terms a version did not estimate "
    "have no row.",
    ("version", pa.int64(), "version"),
    ("algorithm", pa.string(), "estimator"),
    ("variant", pa.string(), "estimator variant"),
    ("radar", pa.string(), "radar id"),
    ("term", pa.string(), "range, gain, azimuth or time (as --terms names them)"),
    ("unit", pa.string(), "m, ppm, deg or s"),
    ("time_from", TS, "first plot time of the version's window"),
    ("time_to", TS, "last plot time of the version's window"),
    ("created_at", TS, "publication time of the version"),
    ("estimate", pa.float64(), "the constant (radar_bias column of the term)"),
    ("sd", pa.float64(), "its standard deviation"),
    ("n_plots", pa.int64(), "plots of this radar the version used"),
)

BIAS_CHANGES = _t(
    "bias_changes",
    "one row per detected change (a step in one term of one radar), in the version that first found it",
    "Changes found by the alarm after each parametric estimate (README, Biases over time): a step "
    "within the version's window, located by a likelihood-ratio search over the encounters' own "
    "estimates (with --time-blocks: in the estimator's joint normal equations), significant beyond the threshold set by changes.false_alarm_rate and larger than "
    "changes.min_delta_*. A change already reported by an earlier version is not reported again.",
    ("radar", pa.string(), "radar id"),
    ("term", pa.string(), "range, gain, azimuth or time"),
    ("unit", pa.string(), "m, ppm, deg or s"),
    ("detected_in_version", pa.int64(), "the version whose estimate found it"),
    ("algorithm", pa.string(), "estimator of that version"),
    ("change_time", TS, "best estimate of when the step happened (UTC)"),
    ("change_time_sd_s", pa.float64(), "its standard deviation, seconds (from where the likelihood ratio drops by 1)"),
    ("before", pa.float64(), "the constant before the step"),
    ("after", pa.float64(), "the constant after the step"),
    ("delta", pa.float64(), "after - before"),
    ("delta_sd", pa.float64(), "its standard deviation"),
    ("significance", pa.float64(), "|delta| / delta_sd at the best change time (the likelihood ratio's square root)"),
    ("threshold", pa.float64(), "the significance a change had to exceed (from changes.false_alarm_rate)"),
    ("n_encounters", pa.int64(), "encounters of this radar in the search"),
)

TABLES: dict[str, Table] = {
    t.name: t
    for t in (
        PLOTS, REJECTS, RESOLVED, SERVICE_MESSAGES, ADSB_REPORTS, MANIFEST, SITES, TRACKS, PRIMARY_PLOTS, TRACK_PLOTS, GRID, ENCOUNTERS,
        ENCOUNTER_PLOTS, EPOCHS, SEGMENTS, TUPLES, CELL_SETS,
        SEGMENT_PLOTS, SEGMENT_PAIRS, CROSS_TRACK_SETS, ENCOUNTER_HEIGHTS,
        RADAR_BIAS, BIAS_FIELD, HEIGHT_OFFSETS, RADAR_BIAS_BLOCKS, VERSIONS, BIAS_HISTORY, BIAS_CHANGES,
    )
}


class SchemaError(RuntimeError):
    """A table that does not fit its schema (a missing column)."""


def check(table: pa.Table, spec: Table) -> pa.Table:
    """The table cast to the spec's schema, in its column order; raises if a column is missing."""
    missing = [n for n in spec.names if n not in table.column_names]
    if missing:
        raise SchemaError(f"{spec.name}: missing column(s) {', '.join(missing)}")
    return table.select(spec.names).cast(spec.schema)


def markdown() -> str:
    """The README's table reference."""
    out = []
    for t in TABLES.values():
        out.append(f"### `{t.name}`\n\n{t.description} Grain: {t.grain}.\n")
        out.append("| column | type | meaning |\n|---|---|---|")
        for name, kind, meaning in t.columns:
            out.append(f"| `{name}` | {kind} | {meaning} |")
        out.append("")
    return "\n".join(out)
