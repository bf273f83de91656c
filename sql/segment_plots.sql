-- segment_plots: the plots of the straight segments of tracks that take part in encounters,
-- the input of the time-robust estimator.
-- Grain: one row per plot of a segment (segment_id, plot_id); written partitioned by part.
-- Inputs: segments, encounters, track_plots.
-- Parameters:
--   partitions  as encounter_plots: part = md5 of the encounter id modulo this
SELECT
    e.encounter_id,
    e.part,
    s.segment_id,
    s.radar,
    p.plot_id,
    epoch_us(p.time) / 1e6 AS time_s,
    p.east_m,
    p.north_m,
    p.height_m
FROM segments AS s
JOIN (
    -- the partition of each encounter, hashed once per track rather than once per plot
    SELECT encounter_id, track_id, (md5_number(encounter_id) % getvariable('partitions'))::BIGINT AS part
    FROM encounters
) AS e USING (track_id)
JOIN track_plots AS p
    ON p.track_id = s.track_id
    AND p.time BETWEEN s.time_start AND s.time_end
ORDER BY part, e.encounter_id, s.segment_id, time_s, p.plot_id
