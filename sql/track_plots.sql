-- track_plots: the placed plots of every track; the one track -> plots join, which the later
-- stages (encounters, encounter_plots, segments, segment_plots) read instead of repeating it.
-- Grain: one row per plot with a position of a track (track_id, plot_id).
-- Inputs: tracks, plots.
-- Parameters: none. A track's plots are those of its radar and aircraft key between its
-- first and last plot: tracks of one key never overlap in time, so each plot has one track.
SELECT
    t.track_id,
    t.radar,
    t.aircraft_key,
    p.plot_id,
    p.time,
    p.range_m,
    p.azimuth_deg,
    p.height_m,
    p.lat_deg,
    p.lon_deg,
    p.east_m,
    p.north_m,
    p.up_m
FROM tracks AS t
JOIN plots AS p
    ON p.radar = t.radar
    AND p.aircraft_key = t.aircraft_key
    AND p.time BETWEEN t.time_start AND t.time_end
WHERE p.east_m IS NOT NULL
ORDER BY t.track_id, p.time, p.plot_id
