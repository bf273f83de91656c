-- grid: the grid cell of each placed plot, in the network-local East-North plane.
-- Grain: one row per plot with a position (plot_id).
-- Inputs: plots, primary_plots (the linked plots, placed by their link).
-- Parameters:
--   cell_size_m  square cell size, metres; the cell id carries it, so ids are stable for a
--                given grid configuration: '<cell_size_m>_E<col>_N<row>', col = floor(east_m / size).
SELECT
    plot_id,
    grid_cell(east_m, north_m, getvariable('cell_size_m')) AS cell,  -- macros of pipeline/grid.py
    grid_index(east_m, getvariable('cell_size_m')) AS cell_col,
    grid_index(north_m, getvariable('cell_size_m')) AS cell_row
FROM (
    SELECT plot_id, east_m, north_m FROM plots WHERE east_m IS NOT NULL
    UNION ALL
    SELECT plot_id, east_m, north_m FROM primary_plots WHERE status = 'linked' AND east_m IS NOT NULL
)
ORDER BY plot_id
