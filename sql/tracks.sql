-- tracks: one aircraft as seen by one radar, continuous in time.
-- Grain: one row per track (track_id).
-- Inputs: plots (accepted plots with an aircraft key).
-- Parameters:
--   gap_limit_s  a gap longer than this between consecutive plots of one aircraft key
--                from one radar starts a new track; a gap exactly at the limit does not.
-- Tracks are not cut at midnight: days are only a storage partition.
-- One sort of the plots: the plots of one radar and key in time order, each with the gaps to
-- the plots before and after it and its place k among them; a track is then told by its first
-- and last plot alone (a gap over the limit before or after), so the running count that numbers
-- the tracks runs over those few plots, not over all of them (a second sort of every plot).
WITH keyed AS (
    SELECT plot_id, radar, aircraft_key, address, mode3a, time
    FROM plots
    WHERE aircraft_key IS NOT NULL
),

neighbours AS (
    SELECT
        *,
        row_number() OVER by_key AS k,
        epoch(time) - epoch(lag(time) OVER by_key) AS gap_before_s,
        epoch(lead(time) OVER by_key) - epoch(time) AS gap_after_s,
        lag(mode3a) OVER by_key IS NULL AS after_no_code
    FROM keyed
    WINDOW by_key AS (PARTITION BY radar, aircraft_key ORDER BY time, plot_id)
),

-- the plots that open or close a track, and those that may be a track's first with a Mode 3/A
-- code (a plot with a code after one without; or the track's first plot, which opens it)
marks AS (
    SELECT *, gap_before_s IS NULL OR gap_before_s > getvariable('gap_limit_s') AS opens
    FROM neighbours
    WHERE gap_before_s IS NULL OR gap_before_s > getvariable('gap_limit_s')
        OR gap_after_s IS NULL OR gap_after_s > getvariable('gap_limit_s')
        OR (mode3a IS NOT NULL AND after_no_code)
),

numbered AS (
    SELECT
        *,
        sum(CASE WHEN opens THEN 1 ELSE 0 END)
            OVER (PARTITION BY radar, aircraft_key ORDER BY time, plot_id ROWS UNBOUNDED PRECEDING) AS track_seq
    FROM marks
)

SELECT
    substr(md5(radar || '|' || aircraft_key || '|' || strftime(min(time), '%Y-%m-%dT%H:%M:%S.%f')), 1, 16) AS track_id,
    radar,
    aircraft_key,
    -- a key's plots share their address (S:<address>; the other keys have none), so any of them has it
    min(address) AS address,
    arg_min(mode3a, time) FILTER (WHERE mode3a IS NOT NULL) AS mode3a,
    min(time) AS time_start,
    max(time) AS time_end,
    max(k) - min(k) + 1 AS n_plots
FROM numbered
GROUP BY radar, aircraft_key, track_seq
ORDER BY radar, time_start, track_id
