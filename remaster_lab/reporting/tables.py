"""
Tables of the lab's reports: the text of a mean ± S.E.M. (:func:`format_mean_sem`), a Markdown
table (:func:`markdown_table`), a CSV file of rows (:func:`write_csv`), and how variants are named
and ordered in them (:func:`label`, :func:`variant_order`).
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from remaster_lab.experiments.variants import VARIANTS


def format_mean_sem(
    mean: float,
    sem: float,
    n: int | None = None,
    *,
    digits: int = 3,
    count: str = "n={n}",
    missing: str = "-",
) -> str:
    """
    ``"0.912 ± 0.014 (n=5)"``: a mean, its spread where it is finite (the S.E.M. of :func:`mean_sem`,
    or a std) and the count.

    :param mean: The mean (``missing`` if it is not finite).
    :param sem: The spread, left out where it is not finite (one seed has none).
    :param n: The count (``missing`` if 0); None: no count.
    :param digits: Decimals of the mean and the spread.
    :param count: Format of the count in the brackets (``"{n}"``: just the number).
    :param missing: The text where there is nothing to show.
    """
    if (n is not None and n == 0) or not np.isfinite(mean):
        return missing
    text = f"{mean:.{digits}f}"
    if np.isfinite(sem):
        text += f" ± {sem:.{digits}f}"
    if n is not None:
        text += " (" + count.format(n=n) + ")"
    return text


def format_number(value: float, digits: int) -> str:
    """A table cell: the value to ``digits`` decimals, "-" where there is none (NaN)."""
    return f"{value:.{digits}f}" if np.isfinite(value) else "-"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table (every cell as ``str``), ending in a newline."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_csv(
    path: str | os.PathLike[str],
    rows: Sequence[Mapping[str, Any]],
    fieldnames: Sequence[str] | None = None,
    *,
    digits: int | None = None,
) -> Any:
    """
    Write rows (dicts) as a CSV file, creating its folder; returns ``path``.

    :param fieldnames: The columns (default: every key of the rows, in order of appearance); a row
        without one has an empty cell.
    :param digits: None: values as Python writes them (``str``, full precision, ``nan``). An int:
        floats to that many significant digits with NaN as an empty cell, and lists and arrays
        space-separated (the analyses' files).
    """
    Path(os.path.abspath(path)).parent.mkdir(parents=True, exist_ok=True)
    if fieldnames is None:
        fieldnames = list(dict.fromkeys(key for row in rows for key in row))
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(fieldnames))
        writer.writeheader()
        for row in rows:
            writer.writerow({key: _csv_value(row.get(key, ""), digits) for key in fieldnames})
    return path


def _csv_value(value: Any, digits: int | None) -> Any:
    if digits is None:
        return value
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.{digits}g}"
    if isinstance(value, (list, tuple, np.ndarray)):
        return " ".join(str(v) for v in np.asarray(value).reshape(-1).tolist())
    return value


def label(variant: str) -> str:
    """The variant's name in figures and tables (its registered label)."""
    return VARIANTS[variant].label if variant in VARIANTS else variant


def relative(path: Path, start: Path) -> str:
    """``path`` relative to ``start`` with forward slashes (a link in a page)."""
    return os.path.relpath(path, start).replace(os.sep, "/")


def variant_order(names: Iterable[str]) -> list[str]:
    """Registered variants in their registration order, then the others alphabetically."""
    names = set(names)
    known = [name for name in VARIANTS if name in names]
    return known + sorted(names - set(known))
