"""Stage tables on disk: each a folder under ``stages/``, built aside and swapped in whole.

Which stages there are, and in which order they run, is ``pipeline.stages``' business;
this module only stores them. Every stage table is named in ``pipeline.schemas`` (with
``stage=True``), which is how the views know them.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import uuid
from pathlib import Path

import polars as pl
import pyarrow as pa

from pipeline import schemas
from pipeline.warehouse.layout import WarehouseError, write_parquet


def stage_names() -> list[str]:
    """Every stage table, as ``pipeline.schemas`` names them."""
    return [t.name for t in schemas.TABLES.values() if t.stage]


def stage_spec(name: str) -> schemas.Table:
    """The schema of stage table ``name``; a WarehouseError if ``pipeline.schemas`` names no such stage."""
    spec = schemas.TABLES.get(name)
    if spec is None or not spec.stage:
        raise WarehouseError(f"{name} is not a stage table: name it in pipeline/schemas.py with stage=True")
    return spec


class StageTables:
    """Stage table folders of a warehouse (a mixin of ``Warehouse``)."""

    def has_stage(self, name: str) -> bool:
        """Whether stage table ``name`` was ever built."""
        return self.stage_dir(name).exists()

    def new_stage_generation(self) -> str:
        """A new, empty stage generation (a folder under ``stages/``), not visible until
        ``publish_stage_generation``; the tables of the generation in force are linked into it
        (hard links: no copy), to be replaced one by one as the new ones are built."""
        generation = f"g-{uuid.uuid4().hex[:12]}"
        target = self.root / "stages" / generation
        target.mkdir(parents=True)
        for name in stage_names():
            current = self.stage_dir(name)
            if current.exists():
                shutil.copytree(current, target / name, copy_function=os.link)
        return generation

    def publish_stage_generation(self, generation: str) -> None:
        """Make ``generation`` the one in force, all its tables at once (one rename of the pointer);
        the one it replaces is kept for readers still on it, older ones and the folders of
        generations never published (a killed run) are removed."""
        previous = self.stage_generation()
        path = self.stage_generation_path
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        tmp.write_text(json.dumps({"generation": generation}))
        os.replace(tmp, path)
        keep = {generation, previous}
        for folder in (self.root / "stages").iterdir():
            if folder.is_dir() and (folder.name.startswith("g-") and folder.name not in keep or folder.name in stage_names()):
                shutil.rmtree(folder, ignore_errors=True)

    def replace_stage(self, name: str, built: Path, generation: str | None = None) -> None:
        """Swap a freshly built stage folder in place of the old one (of ``generation``, default
        the one in force)."""
        target = self.stage_dir(name, generation)
        target.parent.mkdir(parents=True, exist_ok=True)
        old = target.with_name(f".{name}.old.{uuid.uuid4().hex}")
        if target.exists():
            os.replace(target, old)
        os.replace(built, target)
        shutil.rmtree(old, ignore_errors=True)

    @contextlib.contextmanager
    def building_stage(self, name: str):
        """A new empty folder to build stage ``name`` in; its staging parent is removed on exit
        (after a ``replace_stage`` the folder itself is gone already)."""
        built = self.tmp_dir() / name
        built.mkdir(parents=True)
        try:
            yield built
        finally:
            shutil.rmtree(built.parent, ignore_errors=True)

    def write_stage_table(self, name: str, table: pa.Table, partition_by: str | None = None) -> None:
        """Write a whole stage table (one file, or one per value of ``partition_by``) and swap it in."""
        table = schemas.check(table, stage_spec(name))
        with self.building_stage(name) as built:
            if partition_by is None:
                write_parquet(table, built / "part-0.parquet")
            else:
                frame = pl.from_arrow(table)
                for (value,), part in frame.partition_by(partition_by, as_dict=True, maintain_order=True).items():
                    (built / f"{partition_by}={value}").mkdir()
                    write_parquet(part.to_arrow().cast(table.schema), built / f"{partition_by}={value}" / "part-0.parquet")
            with self.lock(f"stage {name}"):
                self.replace_stage(name, built)
