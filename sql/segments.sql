-- segments: nearly straight pieces of tracks, for the time-robust estimator.
-- Grain: one row per segment (segment_id).
-- Inputs: track_plots.
-- Parameters:
--   heading_window_plots  headings into and out of a plot are taken over this many plots,
--                         to average the measurement noise
--   max_turn_rate_deg_s   a plot where the heading turns faster than this ends a segment
--   min_duration_s, min_plots  a segment must last this long and hold this many plots
WITH timed AS (
    SELECT track_id, radar, aircraft_key, plot_id, time, epoch(time) AS time_s, east_m, north_m
    FROM track_plots
),

headings AS (
    SELECT
        *,
        degrees(atan2(
            east_m - lag(east_m, getvariable('heading_window_plots')) OVER along,
            north_m - lag(north_m, getvariable('heading_window_plots')) OVER along
        )) AS heading_in_deg,
        degrees(atan2(
            lead(east_m, getvariable('heading_window_plots')) OVER along - east_m,
            lead(north_m, getvariable('heading_window_plots')) OVER along - north_m
        )) AS heading_out_deg,
        lead(time_s, getvariable('heading_window_plots')) OVER along
            - lag(time_s, getvariable('heading_window_plots')) OVER along AS span_s
    FROM timed
    WINDOW along AS (PARTITION BY track_id ORDER BY time, plot_id)
),

flagged AS (
    SELECT
        *,
        coalesce(
            abs(((heading_out_deg - heading_in_deg + 540) % 360) - 180) / (span_s / 2)
                > getvariable('max_turn_rate_deg_s'),
            false
        ) AS turning
    FROM headings
),

runs AS (
    SELECT
        *,
        sum(CASE WHEN turning THEN 1 ELSE 0 END)
            OVER (PARTITION BY track_id ORDER BY time, plot_id ROWS UNBOUNDED PRECEDING) AS run
    FROM flagged
),

pieces AS (
    SELECT
        track_id,
        run,
        any_value(radar) AS radar,
        any_value(aircraft_key) AS aircraft_key,
        min(time) AS time_start,
        max(time) AS time_end,
        count(*) AS n_plots,
        arg_max(east_m, time) - arg_min(east_m, time) AS delta_east_m,
        arg_max(north_m, time) - arg_min(north_m, time) AS delta_north_m
    FROM runs
    WHERE NOT turning
    GROUP BY track_id, run
    HAVING count(*) >= getvariable('min_plots')
        AND epoch(max(time)) - epoch(min(time)) >= getvariable('min_duration_s')
)

SELECT
    substr(md5(track_id || '|' || run::VARCHAR), 1, 16) AS segment_id,
    track_id,
    radar,
    aircraft_key,
    time_start,
    time_end,
    n_plots,
    (degrees(atan2(delta_east_m, delta_north_m)) + 360) % 360 AS heading_deg,
    sqrt(delta_east_m ^ 2 + delta_north_m ^ 2) AS length_m
FROM pieces
ORDER BY track_id, time_start
