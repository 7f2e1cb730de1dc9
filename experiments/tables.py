"""Results tables like the paper's: one row per method, "mean ± std" cells, reference rows.

A `Table` renders as Markdown and saves as Markdown + CSV + JSON (`Table.save`); its cells are
`Cell`s built by `cell` from per-seed values with `wpjax.stats.mean_std`, so every table states
the sample std over seeds (ddof=1).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from experiments.rundir import save_csv, save_json
from wpjax import stats


@dataclasses.dataclass(frozen=True)
class Cell:
    """A table cell: mean ± std over seeds (std None for a single number), or plain text."""

    mean: float | None = None
    std: float | None = None
    n: int | None = None
    text: str | None = None

    def format(self, digits: int) -> str:
        """The text, or 'mean ± std' with `digits` decimals ('–' for no number)."""
        if self.text is not None:
            return self.text
        return stats.format_mean_std(self.mean, self.std, digits=digits)

    def to_json(self) -> Any:
        """The text, or {"mean", "std", "n"}."""
        if self.text is not None:
            return self.text
        return {"mean": self.mean, "std": self.std, "n": self.n}


def cell(values: Any, *, ddof: int = 1) -> Cell:
    """Cell from per-seed values (`wpjax.stats.mean_std`: mean ± sample std, ddof=1), a scalar,
    a str, or None."""
    if isinstance(values, Cell):
        return values
    if values is None:
        return Cell()
    if isinstance(values, str):
        return Cell(text=values)
    a = np.asarray(values, dtype=np.float64).reshape(-1)
    if a.size == 1 and np.ndim(values) == 0:
        return Cell(mean=float(a[0]))
    mean, std = stats.mean_std(a, ddof=ddof)
    return Cell(mean=float(mean), std=float(std), n=int(a.size))


@dataclasses.dataclass
class Table:
    """A results table like the paper's: one row per method, "mean ± std" cells, reference rows.

    `add(method, {col: per-seed values})` adds a measured row; `add_reference(label, {col: v})`
    adds the paper's number, rendered in italics with a "(paper, reference)" label so it cannot
    be mistaken for a measurement. `save(dir, stem)` writes .md, .csv and .json.
    """

    title: str
    columns: list[str]
    digits: int = 3
    note: str = ""
    row_header: str = "Method"
    rows: list[tuple[str, dict[str, Cell], bool]] = dataclasses.field(default_factory=list)

    def add(self, name: str, values: Mapping[str, Any]) -> Table:
        """Measured row; values per column: per-seed array, scalar, str or Cell."""
        self._check(values)
        self.rows.append((name, {k: cell(v) for k, v in values.items()}, False))
        return self

    def add_reference(self, name: str, values: Mapping[str, Any], source: str = "paper") -> Table:
        """Reference row (the paper's numbers), labelled '<name> (<source>, reference)'."""
        self._check(values)
        label = f"{name} ({source}, reference)"
        self.rows.append((label, {k: cell(v) for k, v in values.items()}, True))
        return self

    def _check(self, values: Mapping[str, Any]) -> None:
        bad = [k for k in values if k not in self.columns]
        if bad:
            raise ValueError(f"values: unknown columns {bad}; table columns are {self.columns}")

    def to_markdown(self) -> str:
        head = f"| {self.row_header} | " + " | ".join(self.columns) + " |"
        sep = "| --- | " + " | ".join("---:" for _ in self.columns) + " |"
        lines = [f"### {self.title}", "", head, sep]
        for name, cells, ref in self.rows:
            vals = [cells[c].format(self.digits) if c in cells else "" for c in self.columns]
            if ref:
                vals = [f"*{v}*" if v else "" for v in vals]
                name = f"*{name}*"
            lines.append(f"| {name} | " + " | ".join(vals) + " |")
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines) + "\n"

    def to_records(self) -> list[dict[str, Any]]:
        out = []
        for name, cells, ref in self.rows:
            r: dict[str, Any] = {self.row_header.lower(): name, "reference": ref}
            for c in self.columns:
                if c in cells:
                    ce = cells[c]
                    if ce.text is not None:
                        r[c] = ce.text
                    else:
                        r[f"{c} mean"] = ce.mean
                        r[f"{c} std"] = ce.std
            out.append(r)
        return out

    def to_json(self) -> dict[str, Any]:
        return {
            "title": self.title,
            "columns": self.columns,
            "note": self.note,
            "std": "sample std over seeds (ddof=1)",
            "rows": [
                {"method": n, "reference": ref, "cells": {k: v.to_json() for k, v in c.items()}}
                for n, c, ref in self.rows
            ],
        }

    def save(self, directory: str | os.PathLike, stem: str) -> dict[str, Path]:
        """Write <stem>.md, <stem>.csv, <stem>.json in `directory`; returns the paths."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        md = d / f"{stem}.md"
        md.write_text(self.to_markdown())
        return {
            "md": md,
            "csv": save_csv(d / f"{stem}.csv", self.to_records()),
            "json": save_json(d / f"{stem}.json", self.to_json()),
        }
