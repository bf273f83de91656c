-- primary_plots: the plots of tracks without identity (a primary radar's own track numbers only)
-- and what became of them: linked to the same aircraft's track of a radar with identity and
-- altitude, with a height and a position from it, or why not.
-- Grain: one row per plot of an identity-less track (plot_id).
-- Inputs: tracks, plots.
-- Parameters:
--   gap_limit_s  as tracks: a reference track's plots further apart than this do not bracket a time
--   gate_m, ambiguity_ratio, min_common_plots, search_range_m, search_azimuth_deg, iterations
--                the association's settings ([association]; read by pipeline/association.py)
-- Two steps: this SELECT gathers the identity-less plots (role 'subject') and, for reference, the
-- placed plots of the tracks with identity that overlap one of them in time (role 'reference');
-- on a radar that has tracks with identity too, only tracks of PSR plots (TYP, or the sensor
-- column) are linked: the parametric estimator gives its PSR plots constants of their own;
-- pipeline/association.py links the tracks and places the linked plots. Without identity-less
-- tracks the reference part is empty and the stage makes no rows.
WITH subject_tracks AS (
    SELECT t.*, EXISTS (
        SELECT 1 FROM tracks AS o WHERE o.radar = t.radar AND o.aircraft_key NOT LIKE 'T:%'
    ) AS radar_has_identity
    FROM tracks AS t
    WHERE t.aircraft_key LIKE 'T:%'
),

reference_tracks AS (
    SELECT t.*
    FROM tracks AS t
    WHERE t.aircraft_key NOT LIKE 'T:%'
        AND EXISTS (
            SELECT 1 FROM subject_tracks AS s
            WHERE s.radar <> t.radar AND s.time_start <= t.time_end AND s.time_end >= t.time_start
        )
)

SELECT
    'subject' AS role, t.track_id, t.radar, t.radar_has_identity, NULL::VARCHAR AS address,
    NULL::VARCHAR AS mode3a, coalesce(p.report_type = 'PSR', false) AS is_psr, p.plot_id,
    epoch_us(p.time) / 1e6 AS time_s, p.range_m, p.azimuth_deg,
    NULL::DOUBLE AS height_m, NULL::DOUBLE AS east_m, NULL::DOUBLE AS north_m, NULL::DOUBLE AS up_m
FROM subject_tracks AS t
JOIN plots AS p
    ON p.radar = t.radar AND p.aircraft_key = t.aircraft_key AND p.time BETWEEN t.time_start AND t.time_end
WHERE p.east_m IS NULL
UNION ALL
SELECT
    'reference', t.track_id, t.radar, true, t.address, t.mode3a, false, p.plot_id, epoch_us(p.time) / 1e6,
    p.range_m, p.azimuth_deg, p.height_m, p.east_m, p.north_m, p.up_m
FROM reference_tracks AS t
JOIN plots AS p
    ON p.radar = t.radar AND p.aircraft_key = t.aircraft_key AND p.time BETWEEN t.time_start AND t.time_end
WHERE p.east_m IS NOT NULL
ORDER BY role, track_id, time_s, plot_id
