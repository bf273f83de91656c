-- tracks: one aircraft as seen by one radar, continuous in time.
-- Grain: one row per track (track_id).
-- Inputs: plots (accepted plots with an aircraft key).
-- Parameters:
--   gap_limit_s  a gap longer than this between consecutive plots of one aircraft key
--                from one radar starts a new track; a gap exactly at the limit does not.
-- Tracks are not cut at midnight: days are only a storage partition.
WITH keyed AS (
    SELECT plot_id, radar, aircraft_key, address, mode3a, time
    FROM plots
    WHERE aircraft_key IS NOT NULL
),

gaps AS (
    SELECT
        *,
        epoch(time) - epoch(lag(time) OVER by_key) AS gap_s
    FROM keyed
    WINDOW by_key AS (PARTITION BY radar, aircraft_key ORDER BY time, plot_id)
),

numbered AS (
    SELECT
        *,
        sum(CASE WHEN gap_s IS NULL OR gap_s > getvariable('gap_limit_s') THEN 1 ELSE 0 END)
            OVER (PARTITION BY radar, aircraft_key ORDER BY time, plot_id ROWS UNBOUNDED PRECEDING) AS track_seq
    FROM gaps
)

SELECT
    substr(md5(radar || '|' || aircraft_key || '|' || strftime(min(time), '%Y-%m-%dT%H:%M:%S.%f')), 1, 16) AS track_id,
    radar,
    aircraft_key,
    min(address) AS address,
    arg_min(mode3a, time) FILTER (WHERE mode3a IS NOT NULL) AS mode3a,
    min(time) AS time_start,
    max(time) AS time_end,
    count(*) AS n_plots
FROM numbered
GROUP BY radar, aircraft_key, track_seq
ORDER BY radar, time_start, track_id
