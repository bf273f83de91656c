-- track_plots: the placed plots of every track; the one track -> plots join, which the later
-- stages (encounters, encounter_plots, segments, segment_plots) read instead of repeating it.
-- Grain: one row per plot with a position of a track (track_id, plot_id).
-- Inputs: tracks, plots, primary_plots.
-- Parameters: none. A track's plots are those of its radar and aircraft key between its
-- first and last plot: tracks of one key never overlap in time, so each plot has one track.
-- The plots of an identity-less track linked by primary_plots come with the height and the
-- position the link gave them. sensor: which sensor made the plot, from its I048/020 TYP (or
-- a CSV's sensor column): 'psr', 'ssr' or 'combined' (SSR + PSR); NULL when not given.
-- Not sorted: every reader joins, groups or orders it itself (sorting a million wide rows
-- was the stage's largest cost).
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
    p.up_m,
    CASE WHEN p.report_type = 'PSR' THEN 'psr' WHEN p.report_type LIKE '%+PSR' THEN 'combined'
         WHEN p.report_type IS NOT NULL THEN 'ssr' END AS sensor
FROM tracks AS t
JOIN plots AS p
    ON p.radar = t.radar
    AND p.aircraft_key = t.aircraft_key
    AND p.time BETWEEN t.time_start AND t.time_end
WHERE p.east_m IS NOT NULL
UNION ALL
SELECT
    t.track_id, t.radar, t.aircraft_key, l.plot_id, p.time, l.range_m, l.azimuth_deg, l.height_m,
    l.lat_deg, l.lon_deg, l.east_m, l.north_m, l.up_m,
    CASE WHEN p.report_type = 'PSR' THEN 'psr' WHEN p.report_type LIKE '%+PSR' THEN 'combined'
         WHEN p.report_type IS NOT NULL THEN 'ssr' END
FROM primary_plots AS l
JOIN tracks AS t USING (track_id)
JOIN plots AS p USING (plot_id)
WHERE l.status = 'linked' AND l.east_m IS NOT NULL
