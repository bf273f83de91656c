-- encounter_plots: the plots of every encounter, the input of the per-encounter fits.
-- Grain: one row per plot of an encounter (encounter_id, plot_id); written partitioned by
-- part, so that each Dask task reads its own partition.
-- Inputs: encounters, track_plots.
-- Parameters:
--   partitions   number of partitions; part = md5 of the encounter id modulo this
--   cell_size_m  as grid: the plot's cell, from its position by the same macro as grid.sql
--                (grid_cell, pipeline/grid.py) rather than by a join with all of grid's rows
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
    grid_cell(p.east_m, p.north_m, getvariable('cell_size_m')) AS cell,
    p.sensor
FROM (
    -- the partition of each encounter, hashed once per track rather than once per plot
    SELECT encounter_id, track_id, (md5_number(encounter_id) % getvariable('partitions'))::BIGINT AS part
    FROM encounters
) AS e
JOIN track_plots AS p ON p.track_id = e.track_id
ORDER BY part, e.encounter_id, time_s, p.plot_id
