"""Published versions (the catalog and the bias tables) and corrected plots.

A version is visible once it is listed in the catalog (``bias/versions.parquet``),
which is replaced whole after the version's folders are renamed into place; so a
publish is all or nothing, and a version once listed is never changed.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pyarrow as pa

from pipeline import schemas
from pipeline.faults import checkpoint
from pipeline.warehouse.layout import read_snapshot, utcnow, write_parquet, write_table_atomic

BIAS_TABLES = (schemas.RADAR_BIAS, schemas.BIAS_FIELD, schemas.HEIGHT_OFFSETS, schemas.RADAR_BIAS_BLOCKS)  # of a version


class Catalog:
    """Versions and corrected plots of a warehouse (a mixin of ``Warehouse``)."""

    def read_catalog(self) -> pa.Table:
        """The catalog as a snapshot: one row per published version (empty before the first)."""
        if not self.catalog_path.exists():
            return schemas.VERSIONS.schema.empty_table()
        catalog = read_snapshot(self.catalog_path)
        for name in schemas.VERSIONS.names:  # a catalog written before a column was added: NULL there
            if name not in catalog.column_names:
                catalog = catalog.append_column(name, pa.nulls(catalog.num_rows, schemas.VERSIONS.schema.field(name).type))
        return catalog.select(schemas.VERSIONS.names)

    def _next_version(self, catalog: pa.Table) -> int:
        """One more than any version listed or left on disk (by a publish killed before its catalog row)."""
        listed = catalog.column("version").to_pylist()
        on_disk = [
            int(p.name.split("=", 1)[1]) for spec in BIAS_TABLES for p in (self.root / "bias" / spec.name).glob("version=*")
        ]
        return max(listed + on_disk + [0]) + 1

    def publish(self, radar_bias: pa.Table, bias_field: pa.Table, version_row: dict,
                height_offsets: pa.Table | None = None, radar_bias_blocks: pa.Table | None = None) -> int:
        """Publish a new immutable version; returns its number. All or nothing."""
        if height_offsets is None:
            height_offsets = schemas.HEIGHT_OFFSETS.schema.empty_table()
        if radar_bias_blocks is None:
            radar_bias_blocks = schemas.RADAR_BIAS_BLOCKS.schema.empty_table()
        staging = self.tmp_dir()
        try:
            with self.lock("publish"):
                catalog = self.read_catalog()
                version = self._next_version(catalog)
                for table, spec in zip((radar_bias, bias_field, height_offsets, radar_bias_blocks), BIAS_TABLES):
                    table = table.set_column(
                        table.column_names.index("version"), "version", pa.array([version] * table.num_rows, pa.int64())
                    )
                    part = staging / spec.name / "part-0.parquet"
                    part.parent.mkdir(parents=True)
                    write_parquet(schemas.check(table, spec), part)
                for spec in BIAS_TABLES:
                    target = self.version_dir(spec.name, version)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(staging / spec.name, target)
                    checkpoint("publish-before-catalog")
                row = {**version_row, "version": version, "created_at": utcnow()}
                new_catalog = pa.concat_tables([catalog, pa.Table.from_pylist([row], schema=schemas.VERSIONS.schema)])
                write_table_atomic(new_catalog, self.catalog_path)
                return version
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    def write_changes(self, version: int, table: pa.Table) -> Path:
        """The bias_changes rows version ``version`` found (possibly none), as one file written
        atomically after the version's publish (view ``bias_changes``)."""
        path = self.changes_path(version)
        write_table_atomic(schemas.check(table, schemas.BIAS_CHANGES), path)
        return path

    # ---- corrected plots ---------------------------------------------------
    def write_corrected_part(self, staging: Path, name: str, table: pa.Table) -> None:
        """Write one part of a version's corrected plots into a staging folder (see ``swap_corrected``)."""
        write_table_atomic(table, staging / "corrected" / f"part-{name}.parquet")

    def swap_corrected(self, version: int, staging: Path) -> Path:
        """Make a version's corrected plots (written part by part under ``staging``) visible whole:
        a rename of the folder; an earlier correction of the version is replaced (it is the same)."""
        target = self.corrected_path(version)
        target.parent.mkdir(parents=True, exist_ok=True)
        built = staging / "corrected"
        built.mkdir(parents=True, exist_ok=True)
        if target.exists():
            old = staging / "replaced"
            os.replace(target, old)
        os.replace(built, target)
        return target
