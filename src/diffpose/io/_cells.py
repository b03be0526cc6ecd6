"""The package's one CSV reader, and numeric cells with errors that name the file, line and
column.

Every CSV the package reads goes through `read_rows`: the XMALab, DeepLabCut and Autoscoper
readers, the command line's tables (bodies, clicks, tracks, cages, marker layouts) and its
pose files. Host-side NumPy only.
"""

from __future__ import annotations

import csv
import math
import os
import re
from typing import NoReturn

import numpy as np

_SPLIT_WS = re.compile(r"[,\s]+")


def fail(path: str, problem: str, line: int | None = None, column: int | None = None,
         label: str | None = None) -> NoReturn:
    """Raise a ValueError `"<path>: line L, column C (label): problem"`."""
    where = path
    if line is not None:
        where += f": line {line}"
        if column is not None:
            where += f", column {column}" + (f" ({label})" if label else "")
    raise ValueError(f"{where}: {problem}")


class MissingFileError(FileNotFoundError, ValueError):
    """A CSV file that does not exist: a `FileNotFoundError`, and a `ValueError` like every
    other bad input the CSV layer reports."""


def read_rows(path, *, comments: bool = False) -> tuple[str, list[tuple[int, list[str]]]]:
    """`(path, [(line_no, cells)])` of a comma-separated file.

    Blank lines are skipped (and, with `comments`, lines whose first non-blank character is
    `#`); a line of empty cells (`,,`) is a row; cells are stripped; a UTF-8 byte-order mark
    and CRLF line ends are accepted; a quoted cell may follow a comma and spaces. Line numbers
    are the file's own (1-based). Errors name the file: `MissingFileError` when it does not
    exist, `ValueError` when it cannot be read, is not text, is not valid CSV (quoted cells
    spanning lines included) or has no rows."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MissingFileError(f"{path}: no such file")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            text = f.read()
    except UnicodeDecodeError:
        fail(path, "not a text (CSV) file.")
    except OSError as err:
        fail(path, f"cannot read the file ({err.strerror}).")
    lines = [(no, line) for no, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not (comments and line.lstrip().startswith("#"))]
    try:
        table = list(csv.reader([line for _, line in lines], skipinitialspace=True))
    except csv.Error as err:
        fail(path, f"not a valid CSV file ({err}).")
    if len(table) != len(lines):
        fail(path, "quoted cells spanning several lines are not supported.")
    # a row of empty cells (",,") is data (e.g. a frame or bead not seen), not a blank line
    out = [(no, [c.strip() for c in row]) for (no, _), row in zip(lines, table, strict=True)]
    if not out:
        fail(path, "the file is empty.")
    return path, out


def is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def numbers(path: str, no: int, cells: list[str], labels=None, *, empty_is_nan: bool = True
            ) -> np.ndarray:
    """The cells of one row as float64; "NaN" (any case) is NaN; an empty cell is NaN when
    `empty_is_nan` (else an error); text or ±inf is an error naming line, column and label."""
    try:
        vals = [float(c) if c else math.nan for c in cells]
    except ValueError:
        vals = None
    if vals is not None:
        arr = np.asarray(vals, np.float64)
        bad = np.isinf(arr)
        if not empty_is_nan:
            bad |= np.array([c == "" for c in cells])
        if not bad.any():
            return arr
    for j, c in enumerate(cells):
        label = labels[j] if labels is not None and j < len(labels) else None
        if c == "":
            if empty_is_nan:
                continue
            fail(path, "the cell is empty (write NaN for a missing value).", no, j + 1, label)
        try:
            x = float(c)
        except ValueError:
            fail(path, f"{c!r} is not a number.", no, j + 1, label)
        if math.isinf(x):
            fail(path, f"{c!r} is not a finite number (use NaN for a missing value).", no,
                 j + 1, label)
    raise AssertionError("unreachable")  # pragma: no cover


def trim_trailing(cells: list[str], width: int) -> list[str]:
    """Drop empty cells after the first `width` (a trailing comma)."""
    if len(cells) > width and not any(cells[width:]):
        return cells[:width]
    return cells


def fmt(x: float) -> str:
    """Shortest round-trip text of a float; NaN as XMALab and Autoscoper write it."""
    x = float(x)
    if math.isnan(x):
        return "NaN"
    return repr(x)
