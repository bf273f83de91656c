"""The SQL stages (``sql/*.sql``): which file makes which table, in which order."""

from pipeline.stages.registry import STAGES, Stage

__all__ = ["STAGES", "Stage"]
