-- encounter_plots: the plots of every encounter, the input of the per-encounter fits.
-- Grain: one row per plot of an encounter (encounter_id, plot_id); written partitioned by
-- part, so that each Dask task reads its own partition.
-- Inputs: encounters, track_plots, grid.
-- Parameters:
--   partitions  number of partitions; part = md5 of the encounter id modulo this
SELECT
    e.encounter_id,
    e.part,
    p.plot_id,
    p.radar,
    epoch_us(p.time) / 1e6 AS time_s,
    p.range_m,
    p.azimuth_deg,
    p.height_m,
    p.lat_deg,
    p.lon_deg,
    p.east_m,
    p.north_m,
    p.up_m,
    g.cell,
    p.sensor
FROM (
    -- the partition of each encounter, hashed once per track rather than once per plot
    SELECT encounter_id, track_id, (md5_number(encounter_id) % getvariable('partitions'))::BIGINT AS part
    FROM encounters
) AS e
JOIN track_plots AS p ON p.track_id = e.track_id
JOIN grid AS g USING (plot_id)
ORDER BY part, e.encounter_id, time_s, p.plot_id
