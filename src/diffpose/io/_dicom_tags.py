"""DICOM attributes → `GeometryHints` and per-frame times; a missing or unusable tag is None.

A tag that is present but unusable (not a number, wrong length, non-positive) is ignored with a
readable note rather than repaired or guessed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydicom.dataset import Dataset
from pydicom.uid import UID

from ._radiographs import GeometryHints


def _value(ds: Dataset, keyword: str, notes: list[str]) -> Any:
    """A tag's value from the top level, else from the Enhanced multi-frame functional groups
    (shared, then the first frame's), else None."""
    value = ds.get(keyword, None)
    if value is not None and value != "":
        return value
    for group in ("SharedFunctionalGroupsSequence", "PerFrameFunctionalGroupsSequence"):
        items = ds.get(group, None)
        if not items:
            continue
        for elem in items[0]:
            if elem.VR != "SQ" or not elem.value:
                continue
            inner = elem.value[0].get(keyword, None)
            if inner is not None and inner != "":
                where = "shared" if group.startswith("Shared") else "first frame's"
                notes.append(f"{keyword} taken from the {where} functional group {elem.keyword}")
                return inner
    return None


def float_tag(ds: Dataset, keyword: str, notes: list[str]) -> float | None:
    value = _value(ds, keyword, notes)
    if value is None or value == "":
        return None
    try:
        out = float(value)
    except (TypeError, ValueError):
        notes.append(f"{keyword} = {value!r} is not a number; ignored")
        return None
    if not np.isfinite(out):
        notes.append(f"{keyword} = {value!r} is not finite; ignored")
        return None
    return out


def _spacing_uv(ds: Dataset, keyword: str, notes: list[str]) -> tuple[float, float] | None:
    """DICOM spacing `[row spacing, column spacing]` → our `(du, dv)` = (column, row)."""
    value = _value(ds, keyword, notes)
    if value is None or value == "":
        return None
    try:
        row_mm, col_mm = (float(x) for x in value)
    except (TypeError, ValueError):
        notes.append(f"{keyword} = {value!r} is not two numbers; ignored")
        return None
    if not (np.isfinite(row_mm) and np.isfinite(col_mm) and row_mm > 0 and col_mm > 0):
        notes.append(f"{keyword} = {value!r} is not two positive numbers; ignored")
        return None
    return (col_mm, row_mm)


def _text(ds: Dataset, keyword: str) -> str | None:
    value = ds.get(keyword, None)
    if value is None:
        return None
    text = str(value).strip()
    return text or None


def geometry_hints(ds: Dataset, notes: list[str]) -> GeometryHints:
    """The `GeometryHints` held in a dataset's tags (None for each missing one)."""
    meta = getattr(ds, "file_meta", None)
    tsyntax = None if meta is None else meta.get("TransferSyntaxUID", None)
    return GeometryHints(
        sid_mm=float_tag(ds, "DistanceSourceToDetector", notes),
        sod_mm=float_tag(ds, "DistanceSourceToPatient", notes),
        primary_angle_deg=float_tag(ds, "PositionerPrimaryAngle", notes),
        secondary_angle_deg=float_tag(ds, "PositionerSecondaryAngle", notes),
        imager_pixel_spacing_mm=_spacing_uv(ds, "ImagerPixelSpacing", notes),
        pixel_spacing_mm=_spacing_uv(ds, "PixelSpacing", notes),
        magnification_factor=float_tag(ds, "EstimatedRadiographicMagnificationFactor", notes),
        intensifier_size_mm=float_tag(ds, "IntensifierSize", notes),
        manufacturer=_text(ds, "Manufacturer"),
        model=_text(ds, "ManufacturerModelName"),
        modality=_text(ds, "Modality"),
        photometric_interpretation=_text(ds, "PhotometricInterpretation"),
        transfer_syntax=None if not tsyntax else UID(tsyntax).name,
    )


def frame_times(
    ds: Dataset, n_frames: int, notes: list[str]
) -> tuple[np.ndarray | None, str | None]:
    """Per-frame times (s, first frame at 0) from FrameTimeVector, FrameTime or CineRate."""
    vector = ds.get("FrameTimeVector", None)
    if vector is not None and vector != "":
        try:
            inc_ms = np.atleast_1d(np.asarray([float(x) for x in np.atleast_1d(vector)]))
        except (TypeError, ValueError):
            inc_ms = np.array([np.nan])
        if inc_ms.shape == (n_frames,) and np.all(np.isfinite(inc_ms)) and np.all(inc_ms[1:] > 0):
            # Increments between frames in ms; the first frame's increment is 0 by definition.
            return np.cumsum(np.concatenate([[0.0], inc_ms[1:]])) / 1000.0, "FrameTimeVector"
        notes.append(
            f"FrameTimeVector has {inc_ms.size} values for {n_frames} frames or non-positive "
            "increments; ignored"
        )
    frame_time_ms = float_tag(ds, "FrameTime", notes)
    if frame_time_ms is not None:
        if frame_time_ms > 0:
            return np.arange(n_frames) * (frame_time_ms / 1000.0), "FrameTime"
        notes.append(f"FrameTime = {frame_time_ms} ms is not positive; ignored")
    rate = float_tag(ds, "CineRate", notes)
    if rate is not None:
        if rate > 0:
            return np.arange(n_frames) / rate, "CineRate"
        notes.append(f"CineRate = {rate} is not positive; ignored")
    return None, None
