"""The ranking: one row per source, the report that holds them, and the two orders (acting alone; CUP's
critic)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from cuprl.analysis.rank_sources.alone import AloneResult
from cuprl.analysis.rank_sources.evidence import CupEvidence
from cuprl.analysis.rank_sources.settings import CSV_COLUMNS


@dataclass
class SourceRow:
    """One line of ranking.csv."""

    source: str
    success_alone: float
    return_alone: float
    cup_select: float = math.nan
    cup_ea: float = math.nan
    success_sampled: float = math.nan
    return_sampled: float = math.nan
    action_distance: float = math.nan
    rank_alone: int = 0
    rank_cup: int | None = None


@dataclass
class SourceRanking:
    """The report: one row per source (best acting alone first), the CUP evidence, and the verdict."""

    target: str
    rows: list[SourceRow]
    target_alone: AloneResult | None
    """the target's early policy (the CUP run's, at its end) on the same episodes, deterministic"""
    cup: CupEvidence | None
    disagreement: str | None
    recommendation: str
    notes: list[str]
    settings: dict[str, Any]

    def table(self) -> list[dict[str, Any]]:
        """The rows as dicts with CSV_COLUMNS as keys (NaN where a column was not measured)."""
        return [{c: getattr(r, c) for c in CSV_COLUMNS} for r in self.rows]

    def to_dict(self) -> dict[str, Any]:
        cup = None
        if self.cup is not None:
            cup = {"run_dir": str(self.cup.run_dir), "kl_start": self.cup.kl_start, "select": self.cup.select,
                   "ea": self.cup.ea, "rows_used": list(self.cup.rows_used), "history": self.cup.history}
        return {"target": self.target, "rows": self.table(),
                "target_alone": dataclasses.asdict(self.target_alone) if self.target_alone else None,
                "cup": cup, "disagreement": self.disagreement, "recommendation": self.recommendation,
                "notes": self.notes, "settings": self.settings}


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)


def alone_key(r: SourceRow) -> tuple[float, float]:
    """Acting alone: success first, then return (NaN success, e.g. a task without one, counts as 0)."""
    return (r.success_alone if _finite(r.success_alone) else 0.0, r.return_alone)


def cup_key(r: SourceRow) -> tuple[float, float]:
    """The critic's view: selection share first, then mean expected advantage (which orders the sources
    while the critic still picks none of them, as in every short run of the cpu preset)."""
    return (r.cup_select, r.cup_ea if _finite(r.cup_ea) else -math.inf)


def assign_ranks(rows: list[SourceRow]) -> list[SourceRow]:
    """Sort best-alone first and number both rankings (1 = best; rank_cup None without CUP evidence)."""
    rows = sorted(rows, key=alone_key, reverse=True)
    for i, r in enumerate(rows):
        r.rank_alone = i + 1
    for i, r in enumerate(sorted((r for r in rows if _finite(r.cup_select)), key=cup_key, reverse=True)):
        r.rank_cup = i + 1
    return rows
