"""Shared types of `diffpose.io`: the lazy frame sequence, geometry hints and the result.

Everything here is host-side NumPy; nothing is traced by JAX.
"""

from __future__ import annotations

import dataclasses
import math
import os
import warnings
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np


class RadiographReadError(ValueError):
    """A file could not be read as radiographs; the message names the file and the problem."""

    def __init__(self, path: str | os.PathLike[str], problem: str):
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


@dataclasses.dataclass(frozen=True)
class GeometryHints:
    """Acquisition geometry as written in the file's tags; `None` wherever the tag is missing.

    Nothing here is guessed or defaulted: a value is present only when the file holds the
    corresponding DICOM attribute with a usable value. These are *hints* for setting up an
    `XrayGeometry` (for example `XrayGeometry.from_sid(hints.sid_mm, hints.imager_pixel_spacing_mm,
    shape)`), not a calibration: scanners often write nominal values.

    Attributes:
        sid_mm: DistanceSourceToDetector (0018,1110), mm.
        sod_mm: DistanceSourceToPatient (0018,1111), mm (source to isocentre/patient).
        primary_angle_deg: PositionerPrimaryAngle (0018,1510) **in degrees, as stored in
            DICOM** (LAO positive / RAO negative); `primary_angle_rad` gives radians.
        secondary_angle_deg: PositionerSecondaryAngle (0018,1511) in degrees, as stored
            (cranial positive); `secondary_angle_rad` gives radians.
        imager_pixel_spacing_mm: ImagerPixelSpacing (0018,1164) at the detector plane,
            converted to our `(du, dv)` order (column spacing, row spacing); DICOM stores
            `[row spacing, column spacing]`.
        pixel_spacing_mm: PixelSpacing (0028,0030), also converted to `(du, dv)`. For projection
            radiographs this may be calibrated to the patient plane, not the detector.
        magnification_factor: EstimatedRadiographicMagnificationFactor (0018,1114).
        intensifier_size_mm: IntensifierSize (0018,1162), diameter of the image-intensifier
            input field, mm.
        manufacturer: Manufacturer (0008,0070).
        model: ManufacturerModelName (0008,1090).
        modality: Modality (0008,0060).
        photometric_interpretation: PhotometricInterpretation (0028,0004) as stored.
        transfer_syntax: name of the DICOM transfer syntax, e.g. "RLE Lossless".
    """

    sid_mm: float | None = None
    sod_mm: float | None = None
    primary_angle_deg: float | None = None
    secondary_angle_deg: float | None = None
    imager_pixel_spacing_mm: tuple[float, float] | None = None
    pixel_spacing_mm: tuple[float, float] | None = None
    magnification_factor: float | None = None
    intensifier_size_mm: float | None = None
    manufacturer: str | None = None
    model: str | None = None
    modality: str | None = None
    photometric_interpretation: str | None = None
    transfer_syntax: str | None = None

    @property
    def primary_angle_rad(self) -> float | None:
        """`primary_angle_deg` in radians (None if missing)."""
        return None if self.primary_angle_deg is None else math.radians(self.primary_angle_deg)

    @property
    def secondary_angle_rad(self) -> float | None:
        """`secondary_angle_deg` in radians (None if missing)."""
        if self.secondary_angle_deg is None:
            return None
        return math.radians(self.secondary_angle_deg)


def _normalise_index(i: Any, n: int) -> int:
    try:
        k = int(i)
    except TypeError:
        raise TypeError(f"frame indices must be integers, got {type(i).__name__}") from None
    if not -n <= k < n:
        raise IndexError(f"frame index {k} is out of range for {n} frames")
    return k + n if k < 0 else k


class LazyFrames:
    """A `(T, H, W)` sequence of frames that decodes a frame only when it is asked for.

    It behaves like a read-only array for the common uses: `len`, `.shape`, `.dtype`,
    `.ndim`, indexing (`frames[i]`, negative indices, slices, integer arrays, boolean
    masks, `frames[i, rows, cols]`), iteration and `np.asarray(frames)`.

    **Memory.** At most one decoded frame is held per `frames[i]` / iteration step, and
    nothing is cached: reading frame `i` twice decodes it twice. `frames[a:b]` allocates
    only the `(b - a, H, W)` result; `np.asarray(frames)` allocates the whole cine exactly
    once (`T*H*W*itemsize` bytes, see `.nbytes`; with `dtype=` it is allocated once in that
    dtype) and fills it frame by frame, so a long cine never needs to fit in memory twice.
    Every returned array is a fresh, writable array.
    """

    def __init__(
        self,
        n_frames: int,
        frame_shape: tuple[int, int],
        dtype: np.dtype[Any],
        read_frame: Callable[[int], np.ndarray],
        description: str = "",
        iterate: Callable[[], Iterator[np.ndarray]] | None = None,
    ):
        self._n = int(n_frames)
        self._frame_shape = (int(frame_shape[0]), int(frame_shape[1]))
        self._dtype = np.dtype(dtype)
        self._read_frame = read_frame
        self._description = description
        # Optional faster sequential reader (e.g. multi-page TIFF, where seeking to page k
        # walks k directory entries); it must yield exactly what read_frame(0..n-1) would.
        self._iterate = iterate

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self._n, *self._frame_shape)

    @property
    def dtype(self) -> np.dtype[Any]:
        return self._dtype

    @property
    def ndim(self) -> int:
        return 3

    @property
    def size(self) -> int:
        return self._n * self._frame_shape[0] * self._frame_shape[1]

    @property
    def nbytes(self) -> int:
        """Bytes that `np.asarray(frames)` allocates (the whole decoded cine)."""
        return self.size * self._dtype.itemsize

    def __len__(self) -> int:
        return self._n

    def __repr__(self) -> str:
        extra = f", {self._description}" if self._description else ""
        return f"LazyFrames(shape={self.shape}, dtype={self._dtype}{extra})"

    def frame(self, i: int) -> np.ndarray:
        """Decode frame `i` (negative indices count from the end) as an `(H, W)` array."""
        k = _normalise_index(i, self._n)
        return self._checked(k, self._read_frame(k))

    def _checked(self, k: int, out: np.ndarray) -> np.ndarray:
        if out.shape != self._frame_shape or out.dtype != self._dtype:
            # Sources check this themselves with the file's name; this guards the contract.
            raise RuntimeError(
                f"frame {k} decoded to {out.shape} {out.dtype}, expected "
                f"{self._frame_shape} {self._dtype}"
            )
        return out

    def _gather(self, indices: list[int], dtype: Any = None) -> np.ndarray:
        dtype = self._dtype if dtype is None else np.dtype(dtype)
        out = np.empty((len(indices), *self._frame_shape), dtype=dtype)
        if indices == list(range(self._n)):
            for j, frame in enumerate(self):
                out[j] = frame  # cast frame by frame: the cine is allocated once, as `dtype`
            return out
        for j, k in enumerate(indices):
            out[j] = self.frame(k)
        return out

    def _frame_indices(self, key: Any) -> int | list[int]:
        if isinstance(key, slice):
            return list(range(*key.indices(self._n)))
        if isinstance(key, (bool, np.bool_)):
            pass  # a scalar boolean is not a frame index (falls through to the error below)
        elif isinstance(key, (int, np.integer)):
            return _normalise_index(key, self._n)
        arr = np.asarray(key)
        if arr.dtype == bool and arr.ndim == 1:
            if arr.shape != (self._n,):
                raise IndexError(
                    f"boolean frame mask has shape {arr.shape}, expected ({self._n},)"
                )
            return [int(k) for k in np.flatnonzero(arr)]
        if arr.ndim == 1 and (arr.size == 0 or np.issubdtype(arr.dtype, np.integer)):
            return [_normalise_index(k, self._n) for k in arr]
        raise IndexError(
            "frames can be indexed by an int, a slice, a 1-D integer array or a boolean mask "
            f"along the frame axis, got {key!r}"
        )

    def __getitem__(self, key: Any) -> np.ndarray:
        if key is Ellipsis:
            return np.asarray(self)
        rest: tuple[Any, ...] = ()
        if isinstance(key, tuple):
            if any(k is Ellipsis for k in key):
                raise IndexError("Ellipsis is not supported when indexing LazyFrames")
            if len(key) > 3:
                raise IndexError(f"too many indices for a (T, H, W) sequence: {len(key)}")
            if not key:
                return np.asarray(self)
            key, rest = key[0], key[1:]
        which = self._frame_indices(key)
        if isinstance(which, int):
            out = self.frame(which)
            return out[rest] if rest else out
        if not rest:
            return self._gather(which)
        parts = [self.frame(k)[rest] for k in which]
        if not parts:
            probe = np.empty(self._frame_shape, self._dtype)[rest]
            return np.empty((0, *probe.shape), self._dtype)
        return np.stack(parts)

    def __iter__(self) -> Iterator[np.ndarray]:
        if self._iterate is None:
            for k in range(self._n):
                yield self.frame(k)
            return
        count = 0
        for k, out in enumerate(self._iterate()):
            yield self._checked(k, out)
            count += 1
        if count != self._n:
            raise RuntimeError(f"sequential reader yielded {count} frames, expected {self._n}")

    def __array__(self, dtype: Any = None, copy: bool | None = None) -> np.ndarray:
        if copy is False:
            raise ValueError("LazyFrames cannot be viewed without decoding (copy=False)")
        return self._gather(list(range(self._n)), dtype)


def blank_frames(frames: Any, *, min_range: float = 1.0) -> np.ndarray:
    """`(T,)` bool: True for frames with no image content (all black, saturated or constant).

    A frame is blank when `max - min < min_range` over its pixels, or when it holds a NaN. Such
    frames carry no bead information; tracking should skip them rather than report fitted poses.
    Works frame by frame on a `LazyFrames` (one decoded frame in memory at a time) or on any
    `(T, H, W)` array.

    Raises:
        ValueError: `frames` is not `(T, H, W)` or `min_range` is not positive.
    """
    shape = getattr(frames, "shape", None)
    if shape is None:
        frames = np.asarray(frames)
        shape = frames.shape
    if len(shape) != 3:
        raise ValueError(f"frames must have shape (T, H, W), got {tuple(shape)}")
    if not (np.isfinite(min_range) and min_range > 0):
        raise ValueError(f"min_range must be finite and > 0, got {min_range!r}")
    out = np.zeros(int(shape[0]), dtype=bool)
    for t in range(int(shape[0])):
        frame = np.asarray(frames[t])
        lo, hi = np.min(frame), np.max(frame)
        out[t] = bool(not np.isfinite(hi - lo) or float(hi) - float(lo) < min_range)
    return out


@dataclasses.dataclass(frozen=True, eq=False)
class Radiographs:
    """A sequence of radiographs with the metadata the file holds.

    Attributes:
        frames: `(T, H, W)` frames, a `LazyFrames` (decoded on access; see its memory notes)
            or a NumPy array. Pixel `(u, v)` = (column, row) is `frames[t, v, u]`; the centre
            of the top-left pixel is `(0, 0)`. Polarity is that of DICOM MONOCHROME2
            (larger value = brighter on a display) unless `read_radiographs(invert=False)`
            was asked to keep MONOCHROME1 data as stored; `inverted` says whether values
            were flipped.
        pixel_spacing_mm: `(du, dv)` = (column spacing, row spacing) in mm, the order of
            `XrayGeometry.pixel_spacing_mm`, or None. Taken from ImagerPixelSpacing (at the
            detector, what calibration needs) when present, else from PixelSpacing (which
            may be calibrated to the patient plane); `pixel_spacing_source` says which.
        pixel_spacing_source: "ImagerPixelSpacing", "PixelSpacing" or None.
        times_s: `(T,)` acquisition time of each frame in seconds relative to the
            first frame (0.0), or None when the file holds no timing.
        times_source: "FrameTimeVector", "FrameTime", "CineRate" or None.
        geometry_hints: `GeometryHints` from the tags (all None for TIFF/PNG).
        paths: the file(s) read, in frame order (one per file for stacks and series).
        inverted: True if stored values were inverted (MONOCHROME1 → MONOCHROME2 polarity).
        rescaled: True if RescaleSlope/RescaleIntercept were applied (frames are float32).
        notes: readable notes on conversions and on tags that were present but unusable.
    """

    frames: LazyFrames | np.ndarray
    pixel_spacing_mm: tuple[float, float] | None
    pixel_spacing_source: str | None
    times_s: np.ndarray | None
    times_source: str | None
    geometry_hints: GeometryHints
    paths: tuple[str, ...]
    inverted: bool = False
    rescaled: bool = False
    notes: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        t, h, w = (int(x) for x in self.frames.shape)
        if self.times_s is None:
            timing = "no times"
        else:
            span = float(self.times_s[-1])
            timing = f"{t} times over {span:.4g} s ({self.times_source})"
        spacing = (
            f"{self.pixel_spacing_mm} mm ({self.pixel_spacing_source})"
            if self.pixel_spacing_mm is not None
            else "no spacing"
        )
        source = self.paths[0] if len(self.paths) == 1 else f"{len(self.paths)} files"
        return (
            f"Radiographs({t} x {h} x {w} {self.frames.dtype}, {spacing}, {timing}, "
            f"sid_mm={self.geometry_hints.sid_mm}, from {source})"
        )

    @property
    def frame_time_s(self) -> np.ndarray | None:
        """Deprecated name of `times_s` (per-frame times; DICOM's FrameTime is the interval)."""
        warnings.warn("Radiographs.frame_time_s is renamed times_s", DeprecationWarning,
                      stacklevel=2)
        return self.times_s

    @property
    def frame_time_source(self) -> str | None:
        """Deprecated name of `times_source`."""
        warnings.warn("Radiographs.frame_time_source is renamed times_source",
                      DeprecationWarning, stacklevel=2)
        return self.times_source

    def describe(self) -> str:
        """A multi-line, human-readable account: frames, spacing, timing, every geometry hint
        (missing ones shown as "-"), the conversions made and the notes (for a CLI `info`)."""
        t, h, w = (int(x) for x in self.frames.shape)
        lines = [
            f"source: {self.paths[0] if len(self.paths) == 1 else f'{len(self.paths)} files'}",
            f"frames: {t} x {h} x {w} {self.frames.dtype} (T x rows x cols)",
        ]
        if self.pixel_spacing_mm is None:
            lines.append("pixel spacing: - (no ImagerPixelSpacing or PixelSpacing)")
        else:
            du, dv = self.pixel_spacing_mm
            lines.append(
                f"pixel spacing: du = {du:g} mm, dv = {dv:g} mm ({self.pixel_spacing_source})"
            )
        if self.times_s is None:
            lines.append("frame times: - (no FrameTimeVector, FrameTime or CineRate)")
        elif t > 1:
            step = float(np.median(np.diff(self.times_s)))
            lines.append(
                f"frame times: 0 to {float(self.times_s[-1]):.6g} s, median step "
                f"{step * 1000:.4g} ms ({self.times_source})"
            )
        else:
            lines.append(f"frame times: one frame ({self.times_source})")
        for field in dataclasses.fields(self.geometry_hints):
            value = getattr(self.geometry_hints, field.name)
            lines.append(f"{field.name}: {'-' if value is None else value}")
        lines.append(f"inverted: {self.inverted}, rescaled: {self.rescaled}")
        lines.extend(f"note: {n}" for n in self.notes)
        return "\n".join(lines)

    @property
    def shape(self) -> tuple[int, int]:
        """`(rows, cols)` of one frame, the order of `XrayGeometry.shape`."""
        return (int(self.frames.shape[1]), int(self.frames.shape[2]))

    def nominal_geometry(self) -> Any:
        """`XrayGeometry.from_sid(sid_mm, pixel_spacing_mm, shape)` from the file's tags.

        A *nominal* geometry for a first look or a simulation from files: source on the
        detector normal through the image centre, no distortion, SID as the scanner wrote it.
        It is not a calibration (use `calibrate_cage` for measurements). Uses
        `geometry_hints.sid_mm` and `pixel_spacing_mm` (whose `pixel_spacing_source` may be
        PixelSpacing at the patient plane; check it).

        Raises:
            ValueError: the file has no DistanceSourceToDetector or no pixel spacing tag.
        """
        missing = []
        if self.geometry_hints.sid_mm is None:
            missing.append("DistanceSourceToDetector (sid_mm)")
        if self.pixel_spacing_mm is None:
            missing.append("ImagerPixelSpacing/PixelSpacing (pixel_spacing_mm)")
        if missing:
            raise ValueError(
                f"{self.paths[0] if self.paths else 'radiographs'}: no nominal geometry, the "
                f"file lacks {' and '.join(missing)}; calibrate instead or pass them yourself"
            )
        from ..geometry import XrayGeometry

        return XrayGeometry.from_sid(self.geometry_hints.sid_mm, self.pixel_spacing_mm, self.shape)
