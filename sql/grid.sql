-- grid: the grid cell of each placed plot, in the network-local East-North plane.
-- Grain: one row per plot with a position (plot_id).
-- Inputs: plots, primary_plots (the linked plots, placed by their link).
-- Parameters:
--   cell_size_m  square cell size, metres; the cell id carries it, so ids are stable for a
--                given grid configuration: '<cell_size_m>_E<col>_N<row>', col = floor(east_m / size).
WITH placed AS (
    SELECT
        plot_id,
        floor(east_m / getvariable('cell_size_m'))::BIGINT AS cell_col,
        floor(north_m / getvariable('cell_size_m'))::BIGINT AS cell_row
    FROM (
        SELECT plot_id, east_m, north_m FROM plots WHERE east_m IS NOT NULL
        UNION ALL
        SELECT plot_id, east_m, north_m FROM primary_plots WHERE status = 'linked' AND east_m IS NOT NULL
    )
)

SELECT
    plot_id,
    concat(getvariable('cell_size_m')::BIGINT, '_E', cell_col, '_N', cell_row) AS cell,
    cell_col,
    cell_row
FROM placed
ORDER BY plot_id
