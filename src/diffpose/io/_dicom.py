"""Reading DICOM radiographs (single- and multi-frame, native or compressed) lazily.

Decoding goes through pydicom 3's pixel-data decoders (`pydicom.pixels.get_decoder`), which use
pillow, pylibjpeg (libjpeg, openjpeg, rle) and pyjpegls as plug-ins. A file is parsed once, up to
the Pixel Data element; each frame is then read from the file on demand, using a per-frame
offset table for encapsulated (compressed) data, so a cine is never held in memory as a whole
unless the caller asks for it.
"""

from __future__ import annotations

import dataclasses
import os
import struct
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pydicom
import pydicom.errors
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.pixels.decoders.base import get_decoder
from pydicom.pixels.utils import as_pixel_options, get_expected_length, pixel_array
from pydicom.uid import (
    UID,
    DeflatedExplicitVRLittleEndian,
    ExplicitVRBigEndian,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEGLSLossless,
    JPEGLSNearLossless,
    RLELossless,
)

from ._dicom_tags import float_tag, frame_times, geometry_hints
from ._radiographs import LazyFrames, RadiographReadError, Radiographs

_PIXEL_DATA = 0x7FE00010
_FLOAT_PIXEL_DATA = (0x7FE00008, 0x7FE00009)
_NO_PIXELS = "DICOM file has no Pixel Data (it holds no image)"
_ITEM = 0xFFFEE000
_SEQ_DELIM = 0xFFFEE0DD
_UNDEFINED = 0xFFFFFFFF
# pydicom tries plug-ins in a fixed order; these are several times faster for these syntaxes
# (measured in benchmarks/bench_io.py). Any other installed plug-in is tried if one fails.
_FAST_PLUGIN = {
    JPEGLSLossless: "pyjpegls",
    JPEGLSNearLossless: "pyjpegls",
    RLELossless: "pylibjpeg",
}
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601, as JPEG's Y


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Where a file's pixel data is and how to decode one frame of it."""

    path: str
    ds: Dataset  # everything before Pixel Data
    n_frames: int
    rows: int
    cols: int
    value_offset: int  # first byte of the Pixel Data value in the file
    opts: dict[str, Any]  # pydicom decoding options
    in_memory: Dataset | None  # whole dataset, for syntaxes that cannot be read in place


def _error(path: str, problem: str) -> RadiographReadError:
    return RadiographReadError(path, problem)


def _install_hint(decoder: Any) -> str:
    missing = getattr(decoder, "missing_dependencies", None) or []
    return "; ".join(str(m) for m in missing) or "no decoding plug-in is available"


def _int_attr(path: str, ds: Dataset, keyword: str, default: int | None = None) -> int:
    value = ds.get(keyword, None)
    if value is None or value == "":
        if default is not None:
            return default
        raise _error(path, f"DICOM image attribute {keyword} is missing; cannot decode pixels")
    try:
        return int(value)
    except (TypeError, ValueError):
        raise _error(path, f"DICOM attribute {keyword} has an unusable value {value!r}") from None


def _walk_fragments(path: str, f: Any, file_size: int) -> tuple[list[int], list[int], list[int]]:
    """Parse encapsulated Pixel Data at the file position: (basic offsets, fragment offsets
    relative to the first item after the Basic Offset Table, fragment lengths)."""
    head = f.read(8)
    if len(head) < 8:
        raise _error(path, "file is truncated inside the encapsulated Pixel Data")
    tag_g, tag_e, length = struct.unpack("<HHL", head)
    if (tag_g << 16 | tag_e) != _ITEM:
        raise _error(path, "encapsulated Pixel Data does not start with a Basic Offset Table item")
    bot = f.read(length)
    if len(bot) < length or length % 4:
        raise _error(path, "the Basic Offset Table of the Pixel Data is truncated or malformed")
    basic = list(struct.unpack(f"<{length // 4}L", bot))
    start = f.tell()
    offsets: list[int] = []
    lengths: list[int] = []
    pos = start
    while True:
        f.seek(pos)
        head = f.read(8)
        if len(head) < 8:
            raise _error(
                path,
                f"file is truncated: the encapsulated Pixel Data ends after {len(offsets)} "
                "fragments without a sequence delimiter",
            )
        tag_g, tag_e, length = struct.unpack("<HHL", head)
        tag = tag_g << 16 | tag_e
        if tag == _SEQ_DELIM:
            break
        if tag != _ITEM or length == _UNDEFINED:
            raise _error(path, f"malformed encapsulated Pixel Data at byte {pos}")
        if pos + 8 + length > file_size:
            raise _error(
                path,
                f"file is truncated: Pixel Data fragment {len(offsets)} needs {length} bytes "
                f"but the file ends {file_size - pos - 8} bytes after its start",
            )
        offsets.append(pos - start)
        lengths.append(length)
        pos += 8 + length
    return basic, offsets, lengths


def _bare_dataset(f: Any) -> Dataset | None:
    """A dataset without preamble and file meta, if `f` holds an image header; else None."""
    f.seek(0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pydicom warns while probing non-DICOM bytes
            ds = pydicom.dcmread(f, stop_before_pixels=True, force=True)
    except Exception:
        return None
    if "Rows" not in ds or "Columns" not in ds or ds.original_encoding[0] is None:
        return None
    return ds


def _layout(path: str) -> _Layout:
    """Parse a DICOM file up to its Pixel Data and work out how to read single frames."""
    file_size = os.path.getsize(path)
    with open(path, "rb") as f:
        inferred = False
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True)
        except pydicom.errors.InvalidDicomError:
            # No preamble/'DICM': an old-style bare dataset is still readable if pydicom can
            # parse an image header from it (it detects the VR and byte order itself).
            ds = _bare_dataset(f)
            if ds is None:
                problem = "not a DICOM file (no 'DICM' marker and no DICOM header)"
                raise _error(path, problem) from None
            inferred = True
        except Exception as exc:  # pydicom raises many types on corrupt headers
            raise _error(path, f"corrupt or truncated DICOM header ({exc})") from None
        meta = getattr(ds, "file_meta", None)
        tsyntax = None if meta is None else meta.get("TransferSyntaxUID", None)
        if not tsyntax and inferred:
            implicit, little = ds.original_encoding
            tsyntax = (
                ImplicitVRLittleEndian
                if implicit
                else (ExplicitVRLittleEndian if little else ExplicitVRBigEndian)
            )
            ds.file_meta = FileMetaDataset()
            ds.file_meta.TransferSyntaxUID = tsyntax
        if not tsyntax:
            raise _error(path, "DICOM file meta has no TransferSyntaxUID; cannot decode pixels")
        tsyntax = UID(tsyntax)
        in_memory = None
        vr = None
        length = 0
        if tsyntax == DeflatedExplicitVRLittleEndian:
            # The whole dataset is one zlib stream: there is no frame to seek to.
            try:
                in_memory = pydicom.dcmread(path)
            except Exception as exc:
                raise _error(path, f"corrupt deflated DICOM file ({exc})") from None
            if "PixelData" not in in_memory:
                raise _error(path, _NO_PIXELS)
            ds = in_memory
        else:
            head = f.read(8)
            if len(head) < 8:
                raise _error(path, _NO_PIXELS)
            endian = "<" if tsyntax.is_little_endian else ">"
            group, elem = struct.unpack(f"{endian}HH", head[:4])
            tag = group << 16 | elem
            if tag in _FLOAT_PIXEL_DATA:
                raise _error(path, "Float/Double Float Pixel Data is not supported for radiographs")
            if tag != _PIXEL_DATA:
                raise _error(path, _NO_PIXELS)
            if tsyntax.is_implicit_VR:
                (length,) = struct.unpack(f"{endian}L", head[4:])
            else:
                vr = head[4:6].decode("ascii", "replace")
                length = struct.unpack(f"{endian}L", f.read(4))[0]
        value_offset = f.tell()

        try:
            decoder = get_decoder(tsyntax)
        except NotImplementedError:
            raise _error(
                path, f"transfer syntax {tsyntax.name} ({tsyntax}) is not supported by pydicom"
            ) from None
        if not decoder.is_available:
            raise _error(
                path,
                f"cannot decode transfer syntax {tsyntax.name}: install a decoder "
                f"({_install_hint(decoder)})",
            )

        rows = _int_attr(path, ds, "Rows")
        cols = _int_attr(path, ds, "Columns")
        samples = _int_attr(path, ds, "SamplesPerPixel", 1)
        bits = _int_attr(path, ds, "BitsAllocated")
        _int_attr(path, ds, "BitsStored", bits)
        if "PhotometricInterpretation" not in ds:
            raise _error(path, "DICOM attribute PhotometricInterpretation is missing")
        n_frames = _int_attr(path, ds, "NumberOfFrames", 1)
        if n_frames < 1 or rows < 1 or cols < 1:
            raise _error(path, f"DICOM image has {n_frames} frames of {rows} x {cols} pixels")
        if samples not in (1, 3):
            raise _error(path, f"SamplesPerPixel = {samples} is not supported (1 or 3)")

        opts = as_pixel_options(ds)
        opts.update(
            transfer_syntax_uid=tsyntax, pixel_keyword="PixelData", number_of_frames=n_frames
        )
        if vr is not None:
            opts["pixel_vr"] = vr

        if in_memory is not None:
            pass
        elif tsyntax.is_encapsulated:
            if length != _UNDEFINED:
                raise _error(path, "compressed Pixel Data is not encapsulated (defined length)")
            basic, offsets, lengths = _walk_fragments(path, f, file_size)
            if len(offsets) == n_frames:
                # One fragment per frame (what nearly every scanner writes): an explicit
                # offset table makes each frame one seek, whatever the Basic Offset Table holds.
                opts["extended_offsets"] = (offsets, lengths)
            elif len(offsets) < n_frames:
                raise _error(
                    path,
                    f"Pixel Data holds {len(offsets)} fragments for {n_frames} frames "
                    "(truncated or wrong NumberOfFrames)",
                )
            elif basic and len(basic) != n_frames:
                raise _error(
                    path, f"Basic Offset Table has {len(basic)} entries for {n_frames} frames"
                )
        else:
            if length == _UNDEFINED:
                raise _error(path, "uncompressed Pixel Data has an undefined length")
            # pydicom's count: it knows 1-bit packing and YBR_FULL_422's 2 samples a pixel.
            expected = int(get_expected_length(ds, unit="bytes"))
            if length < expected:
                raise _error(
                    path,
                    f"Pixel Data holds {length} bytes but {n_frames} frames of {rows} x {cols} "
                    f"x {samples} at {bits} bits need {expected}",
                )
            if value_offset + expected > file_size:
                raise _error(
                    path,
                    f"file is truncated: Pixel Data needs {expected} bytes, the file holds "
                    f"{file_size - value_offset} after the Pixel Data header",
                )
    return _Layout(path, ds, n_frames, rows, cols, value_offset, opts, in_memory)


@dataclasses.dataclass(frozen=True)
class _Pixels:
    """How stored values become returned values (same for every frame of a file)."""

    dtype: np.dtype[Any]
    colour: bool
    mask: int | None  # AND mask for unsigned data with BitsStored < BitsAllocated
    sign_shift: int  # signed data: BitsAllocated - BitsStored, for sign extension
    invert: bool
    max_stored: int  # for inverting unsigned data
    signed: bool
    slope: float
    intercept: float


def _pixel_plan(
    layout: _Layout, *, invert: bool | None, rescale: bool, notes: list[str]
) -> _Pixels:
    ds, path = layout.ds, layout.path
    bits = _int_attr(path, ds, "BitsAllocated")
    stored = _int_attr(path, ds, "BitsStored", bits)
    signed = _int_attr(path, ds, "PixelRepresentation", 0) == 1
    samples = _int_attr(path, ds, "SamplesPerPixel", 1)
    photometric = str(ds.PhotometricInterpretation).strip().upper()
    if bits not in (1, 8, 16, 32) or not 1 <= stored <= bits:
        raise _error(path, f"BitsAllocated = {bits}, BitsStored = {stored} is not supported")
    base = np.dtype(f"{'i' if signed else 'u'}{max(bits, 8) // 8}")
    colour = samples == 3
    if colour:
        notes.append(f"{photometric} colour frames converted to grey (ITU-R BT.601 luma)")
    elif photometric not in ("MONOCHROME1", "MONOCHROME2"):
        raise _error(path, f"PhotometricInterpretation {photometric} is not supported")
    do_invert = (photometric == "MONOCHROME1") if invert is None else bool(invert)
    if do_invert and photometric == "MONOCHROME1":
        notes.append("MONOCHROME1 data inverted to MONOCHROME2 polarity (larger = brighter)")
    elif do_invert:
        notes.append(f"{photometric} data inverted on request")
    elif photometric == "MONOCHROME1":
        notes.append("MONOCHROME1 kept as stored (larger = darker on display)")
    slope = float_tag(ds, "RescaleSlope", notes)
    intercept = float_tag(ds, "RescaleIntercept", notes)
    slope = 1.0 if slope is None else slope
    intercept = 0.0 if intercept is None else intercept
    if not rescale or (slope == 1.0 and intercept == 0.0):
        slope, intercept = 1.0, 0.0
    else:
        notes.append(f"RescaleSlope {slope:g} and RescaleIntercept {intercept:g} applied (float32)")
    dtype = np.dtype(np.float32) if (slope, intercept) != (1.0, 0.0) else base
    mask = (1 << stored) - 1 if (not signed and stored < max(bits, 8) and bits > 1) else None
    shift = max(bits, 8) - stored if signed else 0
    return _Pixels(
        dtype, colour, mask, shift, do_invert, (1 << stored) - 1, signed, slope, intercept
    )


def _postprocess(
    arr: np.ndarray, plan: _Pixels, base: np.dtype[Any], owned: bool = False
) -> np.ndarray:
    """Stored values → returned values; `owned` = `arr` is a fresh array we may modify."""
    if plan.colour:
        grey = np.rint(arr[..., :3].astype(np.float32) @ _LUMA)
        info = np.iinfo(base)
        arr = np.clip(grey, info.min, info.max).astype(base)
    elif not (owned and arr.dtype == base and arr.flags.writeable):
        arr = np.array(arr, dtype=base, copy=True)
    if plan.mask is not None:
        np.bitwise_and(arr, plan.mask, out=arr)
    if plan.sign_shift:
        # Two's complement in BitsStored bits, whatever the unused high bits hold: shift the
        # sign bit to the top and back (arithmetic shift). Idempotent if already extended.
        np.left_shift(arr, plan.sign_shift, out=arr)
        np.right_shift(arr, plan.sign_shift, out=arr)
    if plan.invert:
        arr = np.invert(arr) if plan.signed else (plan.max_stored - arr).astype(base)
    if plan.dtype != base:
        arr = arr.astype(np.float32) * np.float32(plan.slope) + np.float32(plan.intercept)
    return arr


def _frame_reader(layout: _Layout, plan: _Pixels) -> Callable[[int], np.ndarray]:
    bits = _int_attr(layout.path, layout.ds, "BitsAllocated")
    signed = _int_attr(layout.path, layout.ds, "PixelRepresentation", 0) == 1
    base = np.dtype(f"{'i' if signed else 'u'}{max(bits, 8) // 8}")
    expected = (layout.rows, layout.cols, 3) if plan.colour else (layout.rows, layout.cols)
    tsyntax = layout.opts["transfer_syntax_uid"]
    decoder = get_decoder(tsyntax)
    preferred = _FAST_PLUGIN.get(tsyntax, "")
    plugin = preferred if preferred in decoder.available_plugins else ""

    def decode(i: int, plugin: str) -> np.ndarray:
        if layout.in_memory is not None:
            return pixel_array(layout.in_memory, index=i, decoding_plugin=plugin)
        with open(layout.path, "rb") as f:
            f.seek(layout.value_offset)
            return decoder.as_array(f, index=i, decoding_plugin=plugin, **layout.opts)[0]

    # Plain little-endian grey data: read the frame's bytes straight into its array (no
    # pydicom decode runner per frame; several times faster for small frames).
    bits_ok = bits in (8, 16, 32)
    simple = layout.in_memory is None and not tsyntax.is_encapsulated and bits_ok
    simple = simple and tsyntax.is_little_endian and not plan.colour
    frame_bytes = layout.rows * layout.cols * max(bits, 8) // 8
    little = base.newbyteorder("<")

    def read_native(i: int) -> np.ndarray:
        out = np.empty((layout.rows, layout.cols), dtype=little)
        try:
            with open(layout.path, "rb") as f:
                f.seek(layout.value_offset + i * frame_bytes)
                got = f.readinto(out.data.cast("B"))
        except OSError as exc:
            raise _error(layout.path, f"cannot read frame {i} ({exc})") from None
        if got != frame_bytes:
            raise _error(layout.path, f"file is truncated inside frame {i}")
        return _postprocess(out.astype(base, copy=False), plan, base, owned=True)

    if simple:
        return read_native

    def read(i: int) -> np.ndarray:
        try:
            try:
                arr = decode(i, plugin)
            except OSError:
                raise
            except Exception:
                if not plugin:
                    raise
                arr = decode(i, "")  # let every installed plug-in try
        except OSError as exc:
            raise _error(layout.path, f"cannot read frame {i} ({exc})") from None
        except Exception as exc:  # decoder plug-ins raise assorted types on corrupt data
            raise _error(
                layout.path, f"frame {i} could not be decoded ({type(exc).__name__}: {exc})"
            ) from None
        if arr.shape != expected:
            raise _error(
                layout.path, f"frame {i} decoded to shape {arr.shape}, expected {expected}"
            )
        # pydicom returns a fresh array per call (nothing else holds it): no defensive copy.
        return _postprocess(arr, plan, base, owned=True)

    return read


def read_dicom_file(path: str, *, invert: bool | None, rescale: bool) -> Radiographs:
    """Read one (single- or multi-frame) DICOM file as lazily decoded `Radiographs`."""
    layout = _layout(path)
    notes: list[str] = []
    plan = _pixel_plan(layout, invert=invert, rescale=rescale, notes=notes)
    return _assemble([layout], [plan], notes, series=False)


def _assemble(
    layouts: list[_Layout], plans: list[_Pixels], notes: list[str], *, series: bool
) -> Radiographs:
    first = layouts[0]
    hints = geometry_hints(first.ds, notes)
    readers = [_frame_reader(lay, plan) for lay, plan in zip(layouts, plans)]
    starts = np.cumsum([0] + [lay.n_frames for lay in layouts])
    n_total = int(starts[-1])
    if len(layouts) == 1:
        read = readers[0]
    else:

        def read_series(i: int) -> np.ndarray:
            j = int(np.searchsorted(starts, i, side="right") - 1)
            return readers[j](i - int(starts[j]))

        read = read_series

    frames = LazyFrames(
        n_total,
        (first.rows, first.cols),
        plans[0].dtype,
        read,
        description=f"{len(layouts)} DICOM file(s), {hints.transfer_syntax}",
    )
    if hints.imager_pixel_spacing_mm is not None:
        spacing, source = hints.imager_pixel_spacing_mm, "ImagerPixelSpacing"
    elif hints.pixel_spacing_mm is not None:
        spacing, source = hints.pixel_spacing_mm, "PixelSpacing"
        notes.append(
            "no ImagerPixelSpacing; pixel_spacing_mm is PixelSpacing (may be at the patient)"
        )
    else:
        spacing, source = None, None
    if series:
        times, time_source = None, None
    else:
        times, time_source = frame_times(first.ds, first.n_frames, notes)
    return Radiographs(
        frames=frames,
        pixel_spacing_mm=spacing,
        pixel_spacing_source=source,
        times_s=times,
        times_source=time_source,
        geometry_hints=hints,
        paths=tuple(lay.path for lay in layouts),
        inverted=plans[0].invert,
        rescaled=plans[0].dtype.kind == "f",
        notes=tuple(dict.fromkeys(notes)),
    )


def _series_key(layout: _Layout, natural: Any) -> tuple[Any, ...]:
    number = layout.ds.get("InstanceNumber", None)
    try:
        number = int(number) if number not in (None, "") else None
    except (TypeError, ValueError):
        number = None
    time = str(layout.ds.get("AcquisitionTime", "") or "")
    return (number is None, number or 0, time == "", time, natural(os.path.basename(layout.path)))


def read_dicom_series(
    paths: list[str], *, invert: bool | None, rescale: bool, natural: Any
) -> Radiographs:
    """A folder's DICOM files as one sequence: sorted by InstanceNumber, then
    AcquisitionTime, then file name (natural order); every file must match the first.

    DICOM objects without Pixel Data (structured reports, presentation states, ...) are
    skipped with a note; any other problem with a file raises, naming it."""
    found: list[_Layout] = []
    skipped: list[str] = []
    for p in paths:
        try:
            found.append(_layout(p))
        except RadiographReadError as exc:
            if not exc.problem.startswith(_NO_PIXELS):
                raise
            skipped.append(os.path.basename(p))
    if not found:
        raise _error(
            os.path.dirname(paths[0]) or ".", f"none of the {len(paths)} DICOM files holds pixels"
        )
    layouts = sorted(found, key=lambda lay: _series_key(lay, natural))
    notes: list[str] = []
    if skipped:
        shown = ", ".join(skipped[:5]) + (", ..." if len(skipped) > 5 else "")
        notes.append(f"skipped {len(skipped)} DICOM file(s) without Pixel Data: {shown}")
    series_uids = {str(lay.ds.get("SeriesInstanceUID", "")) for lay in layouts}
    if len(series_uids) > 1:
        notes.append(f"the files belong to {len(series_uids)} different SeriesInstanceUIDs")
    plans = [_pixel_plan(lay, invert=invert, rescale=rescale, notes=notes) for lay in layouts]
    first, plan0 = layouts[0], plans[0]
    for lay, plan in zip(layouts[1:], plans[1:]):
        if (lay.rows, lay.cols) != (first.rows, first.cols) or plan.dtype != plan0.dtype:
            raise _error(
                lay.path,
                f"frames of {lay.rows} x {lay.cols} {plan.dtype} do not match the series' first "
                f"file {os.path.basename(first.path)} ({first.rows} x {first.cols} {plan0.dtype})",
            )
    spacings = {
        tuple(float(x) for x in lay.ds.ImagerPixelSpacing)
        if "ImagerPixelSpacing" in lay.ds
        else None
        for lay in layouts
    }
    if len(spacings) > 1:
        notes.append("ImagerPixelSpacing differs between files; the first file's value is used")
    return _assemble(layouts, plans, notes, series=True)
