-- encounters: one aircraft seen by two or more radars over a common time span.
-- Grain: one row per track taking part in an encounter (encounter_id, track_id).
-- Inputs: tracks, track_plots, primary_plots.
-- Parameters:
--   min_overlap_s        two tracks of different radars pair up only if they overlap this long
--   min_plots_per_radar  a track needs this many plots to take part
--   max_separation_m     and the median distance between its plots and its partner's
--                        (interpolated at the same instants) must not exceed this
--   max_identity_separation_m  the same gate, looser, for tracks that share a Mode S address
--                        (identity first: large biases must not break the pairs; the
--                        parametric estimator gates what is left on its residuals)
--   gap_limit_s          as tracks: a partner's plots further apart in time than this do
--                        not bracket a plot (no separation is taken across a gap)
-- Identity: Mode S tracks pair by address; Mode 3/A-only tracks by code, and then only if
-- they are close in space, so two aircraft squawking one code far apart stay apart.
-- An identity-less track linked by primary_plots takes its partner's identity; its pairs with its
-- partner tracks (and, by address, the aircraft's other Mode S tracks) need no separation check:
-- the link was gated after the association's bias estimate, and its measured positions carry
-- the radar's bias, which may be kilometres.
WITH links AS (
    SELECT DISTINCT track_id, partner_track_id, address, mode3a FROM primary_plots WHERE status = 'linked'
),

eligible AS (
    SELECT t.* REPLACE (coalesce(t.address, l.address) AS address, coalesce(t.mode3a, l.mode3a) AS mode3a),
        l.track_id IS NOT NULL AS primary_linked
    FROM tracks AS t
    LEFT JOIN (SELECT DISTINCT track_id, address, mode3a FROM links) AS l USING (track_id)
    WHERE n_plots >= getvariable('min_plots_per_radar')
),

candidate_pairs AS MATERIALIZED (
    SELECT
        -- one integer key for the time alignment's joins (numbered in a fixed order, computed once)
        row_number() OVER (ORDER BY a.track_id, b.track_id) AS pair_id,
        a.track_id AS track_a,
        b.track_id AS track_b,
        a.address IS NOT NULL AS by_address,
        greatest(a.time_start, b.time_start) AS overlap_start,
        least(a.time_end, b.time_end) AS overlap_end,
        (a.primary_linked AND (a.address IS NOT NULL
                       OR EXISTS (SELECT 1 FROM links AS k WHERE k.track_id = a.track_id AND k.partner_track_id = b.track_id)))
        OR (b.primary_linked AND (b.address IS NOT NULL
                          OR EXISTS (SELECT 1 FROM links AS k WHERE k.track_id = b.track_id AND k.partner_track_id = a.track_id)))
            AS vouched
    FROM eligible AS a
    JOIN eligible AS b
        ON a.radar < b.radar
        -- one equality (a hash join): the address, else 'A:' and the Mode 3/A code (an
        -- address is 6 hex digits, so the two never meet); an OR here made the join O(n^2)
        AND coalesce(a.address, 'A:' || a.mode3a) = coalesce(b.address, 'A:' || b.mode3a)
        AND epoch(least(a.time_end, b.time_end)) - epoch(greatest(a.time_start, b.time_start))
            >= getvariable('min_overlap_s')
),

-- the placed plots of the tracks that may pair up
pair_plots AS (
    SELECT track_id, plot_id, time, east_m, north_m
    FROM track_plots
    WHERE track_id IN (SELECT track_a FROM candidate_pairs UNION SELECT track_b FROM candidate_pairs)
),

a_side AS (
    SELECT c.pair_id, tp.time, tp.east_m, tp.north_m
    FROM candidate_pairs AS c
    JOIN pair_plots AS tp ON tp.track_id = c.track_a
    WHERE tp.time BETWEEN c.overlap_start AND c.overlap_end
),

-- track b's positions within gap_limit_s of the overlap (a plot further out brackets no plot of
-- a within the gap limit), one per instant (of two plots at one instant, the first by plot_id)
b_instants AS (
    SELECT c.pair_id, tp.time, arg_min(tp.east_m, tp.plot_id) AS east_m, arg_min(tp.north_m, tp.plot_id) AS north_m
    FROM candidate_pairs AS c
    JOIN pair_plots AS tp ON tp.track_id = c.track_b
    WHERE tp.time BETWEEN c.overlap_start - to_seconds(getvariable('gap_limit_s'))
                      AND c.overlap_end + to_seconds(getvariable('gap_limit_s'))
    GROUP BY c.pair_id, tp.time
),

-- each with the one after it
b_side AS (
    SELECT pair_id, time, east_m, north_m,
        lead(time) OVER next AS next_time, lead(east_m) OVER next AS next_east_m, lead(north_m) OVER next AS next_north_m
    FROM b_instants
    WINDOW next AS (PARTITION BY pair_id ORDER BY time)
),

-- time alignment: track b's plots just before (or at) and just after each plot of track a; a
-- plot of b at the same instant is both
bracketed AS (
    SELECT
        a.pair_id, a.time, a.east_m, a.north_m,
        b.time AS time_0, b.east_m AS east_0_m, b.north_m AS north_0_m,
        CASE WHEN a.time = b.time THEN b.time ELSE b.next_time END AS time_1,
        CASE WHEN a.time = b.time THEN b.east_m ELSE b.next_east_m END AS east_1_m,
        CASE WHEN a.time = b.time THEN b.north_m ELSE b.next_north_m END AS north_1_m
    FROM a_side AS a
    ASOF JOIN b_side AS b ON a.pair_id = b.pair_id AND a.time >= b.time
),

separations AS (
    SELECT
        pair_id,
        coalesce((epoch(time) - epoch(time_0)) / nullif(epoch(time_1) - epoch(time_0), 0), 0) AS w,
        sqrt(
            (east_m - (east_0_m + w * (east_1_m - east_0_m))) ^ 2
            + (north_m - (north_0_m + w * (north_1_m - north_0_m))) ^ 2
        ) AS separation_m
    FROM bracketed
    WHERE epoch(time_1) - epoch(time_0) <= getvariable('gap_limit_s')
),

valid_pairs AS (
    SELECT c.track_a, c.track_b, median(s.separation_m) AS median_separation_m
    FROM separations AS s
    JOIN candidate_pairs AS c USING (pair_id)
    GROUP BY c.track_a, c.track_b, c.by_address
    HAVING median(s.separation_m) <= CASE WHEN c.by_address THEN getvariable('max_identity_separation_m')
                                          ELSE getvariable('max_separation_m') END
        OR bool_or(c.vouched)
),

linked AS (
    SELECT track_a AS track_id, track_b AS partner, median_separation_m FROM valid_pairs
    UNION ALL
    SELECT track_b AS track_id, track_a AS partner, median_separation_m FROM valid_pairs
),

-- one aircraft: Mode S by address; Mode 3/A-only through its validated partners
grouped AS (
    SELECT
        t.track_id, t.radar, t.aircraft_key, t.time_start, t.time_end,
        coalesce('S:' || t.address, 'L:' || least(t.track_id, min(l.partner))) AS group_key,
        median(l.median_separation_m) AS median_separation_m
    FROM eligible AS t
    JOIN linked AS l USING (track_id)
    GROUP BY t.track_id, t.radar, t.aircraft_key, t.time_start, t.time_end, t.address
),

-- islands of tracks of one aircraft that overlap in time
ordered AS (
    SELECT
        *,
        max(time_end) OVER (
            PARTITION BY group_key ORDER BY time_start, track_id
            ROWS BETWEEN UNBOUNDED PRECEDING AND 1 PRECEDING
        ) AS previous_end
    FROM grouped
),

islands AS (
    SELECT
        *,
        sum(CASE WHEN previous_end IS NULL OR time_start > previous_end THEN 1 ELSE 0 END)
            OVER (PARTITION BY group_key ORDER BY time_start, track_id ROWS UNBOUNDED PRECEDING) AS island
    FROM ordered
),

encounter_sizes AS (
    SELECT
        group_key,
        island,
        substr(md5(group_key || '|' || strftime(min(time_start), '%Y-%m-%dT%H:%M:%S.%f')), 1, 16) AS encounter_id,
        count(DISTINCT radar) AS n_radars
    FROM islands
    GROUP BY group_key, island
    HAVING count(DISTINCT radar) >= 2
)

SELECT
    s.encounter_id,
    i.track_id,
    i.radar,
    i.aircraft_key,
    i.time_start,
    i.time_end,
    i.median_separation_m,
    s.n_radars
FROM islands AS i
JOIN encounter_sizes AS s USING (group_key, island)
ORDER BY s.encounter_id, i.radar, i.time_start
