-- segments: nearly straight pieces of tracks, for the time-robust estimator.
-- Grain: one row per segment (segment_id).
-- Inputs: track_plots, tracks.
-- Parameters:
--   heading_window_plots  headings into and out of a plot are taken over this many plots,
--                         to average the measurement noise
--   max_turn_rate_deg_s   a plot where the heading turns faster than this ends a segment
--   min_duration_s, min_plots  a segment must last this long and hold this many plots
-- A segment is a run of plots that do not turn, between turning plots (or its track's ends),
-- numbered by the turning plots before it. One sort of the plots: each plot's place k in its
-- track, whether it turns, and its neighbours' time and position; the runs are then told by the
-- turning plots and the track's ends alone (a run lies between two of them, its first and last
-- plots are their neighbours), not by a running count over every plot (a second sort of all).
-- The sort carries a plot's track id alone: its radar and aircraft key come from tracks at the end,
-- once per segment, not as two more text columns through the sort of every plot.
WITH headings AS (
    SELECT
        track_id, time, east_m, north_m,
        row_number() OVER along AS k,
        degrees(atan2(
            east_m - lag(east_m, getvariable('heading_window_plots')) OVER along,
            north_m - lag(north_m, getvariable('heading_window_plots')) OVER along
        )) AS heading_in_deg,
        degrees(atan2(
            lead(east_m, getvariable('heading_window_plots')) OVER along - east_m,
            lead(north_m, getvariable('heading_window_plots')) OVER along - north_m
        )) AS heading_out_deg,
        lead(epoch(time), getvariable('heading_window_plots')) OVER along
            - lag(epoch(time), getvariable('heading_window_plots')) OVER along AS span_s,
        lag(time) OVER along AS prev_time,
        lag(east_m) OVER along AS prev_east_m,
        lag(north_m) OVER along AS prev_north_m,
        lead(time) OVER along AS next_time,
        lead(east_m) OVER along AS next_east_m,
        lead(north_m) OVER along AS next_north_m
    FROM track_plots
    WINDOW along AS (PARTITION BY track_id ORDER BY time, plot_id)
),

flagged AS MATERIALIZED (
    SELECT
        *,
        coalesce(
            abs(((heading_out_deg - heading_in_deg + 540) % 360) - 180) / (span_s / 2)
                > getvariable('max_turn_rate_deg_s'),
            false
        ) AS turning
    FROM headings
    WHERE prev_time IS NULL OR next_time IS NULL
        OR coalesce(
            abs(((heading_out_deg - heading_in_deg + 540) % 360) - 180) / (span_s / 2)
                > getvariable('max_turn_rate_deg_s'),
            false
        )
),

-- the ends of the runs: each turning plot, with its neighbours' time and position, and a mark
-- before a track's first plot and after its last (their neighbour: that plot)
marks AS (
    SELECT track_id, k, true AS turning, prev_time, prev_east_m, prev_north_m,
        next_time, next_east_m, next_north_m
    FROM flagged
    WHERE turning
    UNION ALL
    SELECT track_id, 0, false, NULL, NULL, NULL, time, east_m, north_m
    FROM flagged
    WHERE prev_time IS NULL
    UNION ALL
    SELECT track_id, k + 1, false, time, east_m, north_m, NULL, NULL, NULL
    FROM flagged
    WHERE next_time IS NULL
),

-- the run after each mark, to the next mark of its track
pieces AS (
    SELECT
        track_id,
        sum(CASE WHEN turning THEN 1 ELSE 0 END) OVER (PARTITION BY track_id ORDER BY k ROWS UNBOUNDED PRECEDING) AS run,
        next_time AS time_start,
        lead(prev_time) OVER by_k AS time_end,
        lead(k) OVER by_k - k - 1 AS n_plots,
        lead(prev_east_m) OVER by_k - next_east_m AS delta_east_m,
        lead(prev_north_m) OVER by_k - next_north_m AS delta_north_m
    FROM marks
    WINDOW by_k AS (PARTITION BY track_id ORDER BY k)
)

SELECT
    substr(md5(track_id || '|' || run::VARCHAR), 1, 16) AS segment_id,
    track_id,
    t.radar,
    t.aircraft_key,
    time_start,
    time_end,
    n_plots,
    (degrees(atan2(delta_east_m, delta_north_m)) + 360) % 360 AS heading_deg,
    sqrt(delta_east_m ^ 2 + delta_north_m ^ 2) AS length_m
FROM pieces
JOIN (SELECT track_id, radar, aircraft_key FROM tracks) AS t USING (track_id)
WHERE n_plots > 0 AND n_plots >= getvariable('min_plots')  -- (two marks side by side: no run)
    AND epoch(time_end) - epoch(time_start) >= getvariable('min_duration_s')
ORDER BY track_id, time_start
