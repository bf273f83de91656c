-- epochs: the common instants of an encounter, and the radars whose tracks cover each one.
-- Grain: one row per encounter, epoch and radar (encounter_id, epoch_s, radar), only at
-- epochs that two or more radars cover. The nonparametric estimator evaluates each
-- radar's smoothed track there, making "artificial" simultaneous measurements.
-- Inputs: encounters.
-- Parameters:
--   epoch_spacing_s  time between epochs, from the start of the encounter
--   epoch_margin_s   an epoch must lie this far inside a track (smoothing is poor at its ends)
--   partitions       as encounter_plots: part = md5 of the encounter id modulo this
WITH spans AS (
    SELECT encounter_id, min(epoch(time_start)) AS start_s, max(epoch(time_end)) AS end_s,
        (md5_number(encounter_id) % getvariable('partitions'))::BIGINT AS part  -- hashed once per encounter
    FROM encounters
    GROUP BY encounter_id
),

instants AS (
    SELECT s.encounter_id, s.part, s.start_s + r.k * getvariable('epoch_spacing_s') AS epoch_s
    FROM spans AS s,
        unnest(range(0, CAST(floor((s.end_s - s.start_s) / getvariable('epoch_spacing_s')) AS BIGINT) + 1)) AS r(k)
),

-- each epoch's radars (a radar once, however many of its tracks cover it), kept where two or
-- more cover it: one group-by, not a DISTINCT and then a window over its rows
covered AS (
    SELECT i.encounter_id, i.part, i.epoch_s, list(DISTINCT e.radar) AS radars
    FROM instants AS i
    JOIN encounters AS e
        ON e.encounter_id = i.encounter_id
        AND i.epoch_s BETWEEN epoch(e.time_start) + getvariable('epoch_margin_s')
                          AND epoch(e.time_end) - getvariable('epoch_margin_s')
    GROUP BY i.encounter_id, i.part, i.epoch_s
    HAVING count(DISTINCT e.radar) >= 2
)

SELECT
    encounter_id,
    part,
    epoch_s,
    unnest(radars) AS radar
FROM covered
ORDER BY part, encounter_id, epoch_s, radar
