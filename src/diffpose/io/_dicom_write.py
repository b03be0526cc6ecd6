"""Writing frames as one multi-frame X-Ray Angiographic (XA) DICOM file.

Native (uncompressed) data is written as Explicit VR Little Endian; compressed data is encoded
frame by frame with pydicom 3's encoders (RLE: pylibjpeg-rle or pydicom's own; JPEG-LS: pyjpegls;
JPEG 2000: pylibjpeg-openjpeg) or with pillow (JPEG baseline), and encapsulated one fragment per
frame with a Basic Offset Table (Extended Offset Table past 4 GiB).
"""

from __future__ import annotations

import datetime
import io
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pydicom.datadict import tag_for_keyword
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.encaps import encapsulate, encapsulate_extended
from pydicom.pixels.encoders.base import get_encoder
from pydicom.uid import (
    JPEG2000,
    PYDICOM_IMPLEMENTATION_UID,
    UID,
    ExplicitVRLittleEndian,
    ImplicitVRLittleEndian,
    JPEG2000Lossless,
    JPEGBaseline8Bit,
    JPEGLSLossless,
    JPEGLSNearLossless,
    RLELossless,
    generate_uid,
)
from pydicom.valuerep import format_number_as_ds

XA_IMAGE_STORAGE = UID("1.2.840.10008.5.1.4.1.1.12.1")

#: `transfer_syntax=` names accepted by `write_dicom`, with the DICOM transfer syntax each means.
TRANSFER_SYNTAXES: dict[str, UID] = {
    "explicit": ExplicitVRLittleEndian,
    "implicit": ImplicitVRLittleEndian,
    "rle": RLELossless,
    "jpeg-ls-lossless": JPEGLSLossless,
    "jpeg-ls": JPEGLSNearLossless,
    "jpeg2000-lossless": JPEG2000Lossless,
    "jpeg2000": JPEG2000,
    "jpeg-baseline": JPEGBaseline8Bit,
}
_LOSSY_METHOD = {
    JPEGLSNearLossless: "ISO_14495_1",
    JPEG2000: "ISO_15444_1",
    JPEGBaseline8Bit: "ISO_10918_1",
}
_MAX_BOT_BYTES = 2**32 - 1


def _ds(value: float) -> str:
    return format_number_as_ds(float(value))


def _positive(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(out) or out <= 0:
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return out


def _finite(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(out):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return out


def _check_frames(frames: Any) -> tuple[int, int, int, np.dtype[Any]]:
    shape = getattr(frames, "shape", None)
    dtype = getattr(frames, "dtype", None)
    if shape is None or dtype is None:
        frames = np.asarray(frames)
        shape, dtype = frames.shape, frames.dtype
    if len(shape) != 3:
        raise ValueError(
            f"frames must have shape (T, H, W), got {tuple(shape)}; for one image pass "
            "image[None]"
        )
    t, h, w = (int(s) for s in shape)
    if t < 1 or h < 1 or w < 1:
        raise ValueError(f"frames must be non-empty, got shape {tuple(shape)}")
    if h > 65535 or w > 65535:
        raise ValueError(f"DICOM rows and columns are at most 65535, got {h} x {w}")
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        raise TypeError(
            f"frames must be uint8 or uint16, got {dtype}; scale and cast first, e.g. "
            "np.clip(x, 0, 65535).astype(np.uint16)"
        )
    return t, h, w, dtype


def _frame_times_tags(ds: Dataset, frame_time_s: Any, n_frames: int) -> None:
    if frame_time_s is None:
        return
    times = np.asarray(frame_time_s, dtype=np.float64)
    if times.ndim == 0:
        step_ms = _positive("frame_time_s", times) * 1000.0
        ds.FrameTime = _ds(step_ms)
        ds.FrameIncrementPointer = 0x00181063  # FrameTime
        return
    if times.shape != (n_frames,):
        raise ValueError(
            f"frame_time_s must be a scalar (seconds per frame) or have shape ({n_frames},), "
            f"got {times.shape}"
        )
    if not np.all(np.isfinite(times)):
        raise ValueError("frame_time_s must be finite")
    if n_frames == 1:
        return
    steps = np.diff(times)
    if not np.all(steps > 0):
        raise ValueError("frame_time_s must be strictly increasing")
    if np.allclose(steps, steps[0], rtol=1e-9, atol=1e-12):
        ds.FrameTime = _ds(steps[0] * 1000.0)
        ds.FrameIncrementPointer = 0x00181063
    else:
        ds.FrameTimeVector = [_ds(0.0)] + [_ds(s * 1000.0) for s in steps]
        ds.FrameIncrementPointer = 0x00181065  # FrameTimeVector


def _iter_frames(frames: Any, n: int) -> Iterator[np.ndarray]:
    for i in range(n):
        yield np.ascontiguousarray(frames[i])


def _encode_frames(
    frames: Any, n: int, tsyntax: UID, opts: dict[str, Any], jpeg_quality: int
) -> Iterable[bytes]:
    if tsyntax == JPEGBaseline8Bit:
        from PIL import Image

        for frame in _iter_frames(frames, n):
            buf = io.BytesIO()
            Image.fromarray(frame).save(buf, format="JPEG", quality=jpeg_quality)
            yield buf.getvalue()
        return
    encoder = get_encoder(tsyntax)
    if not encoder.is_available:
        missing = "; ".join(encoder.missing_dependencies) or "no encoding plug-in available"
        raise RuntimeError(f"cannot encode {tsyntax.name}: {missing}")
    # pylibjpeg-rle is much faster than pydicom's pure-Python RLE encoder.
    fast = tsyntax == RLELossless and "pylibjpeg" in encoder.available_plugins
    plugin = "pylibjpeg" if fast else ""
    for i, frame in enumerate(_iter_frames(frames, n)):
        try:
            yield encoder.encode(frame, encoding_plugin=plugin, **opts)
        except Exception as exc:  # encoder plug-ins raise RuntimeError/ValueError variously
            detail = " ".join(str(exc).split())
            raise RuntimeError(
                f"{tsyntax.name} encoding of frame {i} failed ({detail}); very small or "
                "incompressible frames can overflow an encoder's output buffer: use "
                "transfer_syntax='rle' or 'explicit' for those"
            ) from None


def write_dicom(
    path: str | os.PathLike[str],
    frames: Any,
    *,
    pixel_spacing_mm: tuple[float, float] | None = None,
    frame_time_s: float | np.ndarray | None = None,
    sid_mm: float | None = None,
    sod_mm: float | None = None,
    primary_angle_deg: float | None = None,
    secondary_angle_deg: float | None = None,
    photometric: str = "MONOCHROME2",
    transfer_syntax: str = "explicit",
    bits_stored: int | None = None,
    jpeg_quality: int = 90,
    near_lossless_error: int = 2,
    j2k_compression_ratio: float = 10.0,
    manufacturer: str = "diffpose",
    extra_tags: Mapping[str, Any] | None = None,
    allow_blank: bool = False,
) -> Path:
    """Write `(T, H, W)` frames as one multi-frame X-Ray Angiographic Image DICOM file.

    The file has fresh Study/Series/SOP Instance UIDs, Modality XA and the tags that
    `read_radiographs` reads back, so a pipeline can be run from files end to end.

    Args:
        path: output file (parent folders must exist); overwritten if present.
        frames: `(T, H, W)` uint8 or uint16 frames, a NumPy array or any array-like with
            `.shape`, `.dtype` and per-frame indexing (e.g. `Radiographs.frames`; compressed
            syntaxes then read and encode one frame at a time). Row `v`, column `u`.
        pixel_spacing_mm: `(du, dv)` detector pixel spacing in mm, in our (column, row) order;
            written as ImagerPixelSpacing `[dv, du]` (DICOM's row-spacing-first order).
        frame_time_s: a scalar (seconds between frames, written as FrameTime in ms) or `(T,)`
            strictly increasing acquisition times in seconds (FrameTime if evenly spaced, else
            FrameTimeVector); times are stored relative to the first frame.
        sid_mm, sod_mm: DistanceSourceToDetector and DistanceSourceToPatient, mm.
        primary_angle_deg, secondary_angle_deg: PositionerPrimary/SecondaryAngle **in
            degrees**, as DICOM stores them (primary in [-180, 180], LAO positive; secondary
            in [-90, 90], cranial positive).
        photometric: "MONOCHROME2" (larger = brighter) or "MONOCHROME1" (larger = darker);
            the values are written as given either way.
        transfer_syntax: one of `TRANSFER_SYNTAXES`: "explicit" (default, uncompressed),
            "implicit", "rle", "jpeg-ls-lossless", "jpeg2000-lossless" (lossless) or the lossy
            "jpeg-ls" (near-lossless, |error| <= `near_lossless_error`), "jpeg2000"
            (compression ratio `j2k_compression_ratio`) and "jpeg-baseline" (uint8 only,
            pillow at `jpeg_quality`).
        bits_stored: BitsStored (default 8 or 16 from the dtype); every value must fit.
        manufacturer: Manufacturer tag.
        extra_tags: more attributes by DICOM keyword (e.g. `{"PatientID": "K01"}`), set last.
        allow_blank: write a stack in which every frame is constant (all black, saturated or
            one grey level). By default that is refused as a likely scaling mistake; single
            blank frames among real ones are always written (see `blank_frames`).

    Returns:
        The path written.

    Raises:
        TypeError/ValueError: frames that are not a non-empty `(T, H, W)` uint8/uint16 stack,
            values above `bits_stored`, every frame constant (unless `allow_blank`), bad
            geometry or timing values, an unknown `transfer_syntax` or a 16-bit stack for
            "jpeg-baseline".
        RuntimeError: the encoder for the requested syntax is not installed, or it failed on
            a frame (the message names the frame).

    Memory: "explicit"/"implicit" build the whole Pixel Data value in memory (one copy of the
    frames as bytes); compressed syntaxes hold the encoded frames only.
    """
    n, rows, cols, dtype = _check_frames(frames)
    key = str(transfer_syntax).lower()
    if key not in TRANSFER_SYNTAXES:
        raise ValueError(
            f"unknown transfer_syntax {transfer_syntax!r}; use one of {sorted(TRANSFER_SYNTAXES)}"
        )
    tsyntax = TRANSFER_SYNTAXES[key]
    photometric = str(photometric).upper()
    if photometric not in ("MONOCHROME1", "MONOCHROME2"):
        raise ValueError(f"photometric must be 'MONOCHROME1' or 'MONOCHROME2', got {photometric!r}")
    bits_allocated = dtype.itemsize * 8
    if tsyntax == JPEGBaseline8Bit and bits_allocated != 8:
        raise TypeError(
            "jpeg-baseline holds 8-bit data only; use 'jpeg-ls-lossless' or 'jpeg2000-lossless' "
            "for uint16 frames"
        )
    stored = bits_allocated if bits_stored is None else int(bits_stored)
    if not 1 <= stored <= bits_allocated:
        raise ValueError(f"bits_stored must be in [1, {bits_allocated}] for {dtype}, got {stored}")
    # One pass over the frames (a lazy input is decoded once more here, frame by frame).
    ranges = [(int(f.min()), int(f.max())) for f in (np.asarray(frames[i]) for i in range(n))]
    peak = max(hi for _, hi in ranges)
    if peak >= 1 << stored:
        raise ValueError(f"frames hold the value {peak}, which needs more than {stored} bits")
    if not allow_blank and all(hi == lo for lo, hi in ranges):
        raise ValueError(
            f"every frame is constant (frame 0: every pixel is {ranges[0][0]}): "
            "nothing to image. A float image in [0, 1] cast straight to an integer type does "
            "this; scale it first (e.g. np.round(x * 4095).astype(np.uint16)), or pass "
            "allow_blank=True to write blank frames on purpose"
        )
    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must be in [1, 100], got {jpeg_quality}")
    if int(near_lossless_error) < 1:
        raise ValueError(f"near_lossless_error must be >= 1, got {near_lossless_error}")
    ratio = _positive("j2k_compression_ratio", j2k_compression_ratio)

    now = datetime.datetime.now()
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = XA_IMAGE_STORAGE
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = tsyntax
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = XA_IMAGE_STORAGE
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID = generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.FrameOfReferenceUID = generate_uid()
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = ds.AcquisitionDate = now.strftime("%Y%m%d")
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = ds.AcquisitionTime = now.strftime("%H%M%S")
    ds.Modality = "XA"
    ds.ImageType = ["DERIVED", "PRIMARY", "SINGLE PLANE"]
    ds.Manufacturer = manufacturer
    ds.PatientName = ""
    ds.PatientID = ""
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.ReferringPhysicianName = ""
    ds.StudyID = ""
    ds.AccessionNumber = ""
    ds.SeriesNumber = 1
    ds.InstanceNumber = 1
    ds.PatientOrientation = ""
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = photometric
    ds.Rows, ds.Columns = rows, cols
    ds.NumberOfFrames = n
    ds.BitsAllocated = bits_allocated
    ds.BitsStored = stored
    ds.HighBit = stored - 1
    ds.PixelRepresentation = 0
    ds.PixelIntensityRelationship = "LIN"
    if pixel_spacing_mm is not None:
        spacing = np.asarray(pixel_spacing_mm, dtype=np.float64)
        if spacing.shape != (2,):
            raise ValueError(f"pixel_spacing_mm must be (du, dv), got {pixel_spacing_mm!r}")
        du = _positive("pixel_spacing_mm[0]", spacing[0])
        dv = _positive("pixel_spacing_mm[1]", spacing[1])
        ds.ImagerPixelSpacing = [_ds(dv), _ds(du)]  # DICOM: [row spacing, column spacing]
    if sid_mm is not None:
        ds.DistanceSourceToDetector = _ds(_positive("sid_mm", sid_mm))
    if sod_mm is not None:
        ds.DistanceSourceToPatient = _ds(_positive("sod_mm", sod_mm))
    if sid_mm is not None and sod_mm is not None and float(sod_mm) > float(sid_mm):
        raise ValueError(f"sod_mm ({sod_mm}) must not exceed sid_mm ({sid_mm})")
    # DICOM's ranges: primary (LAO+/RAO-) in [-180, 180], secondary (CRA+/CAU-) in [-90, 90].
    if primary_angle_deg is not None:
        primary = _finite("primary_angle_deg", primary_angle_deg)
        if not -180.0 <= primary <= 180.0:
            raise ValueError(f"primary_angle_deg must be in [-180, 180] degrees, got {primary}")
        ds.PositionerPrimaryAngle = _ds(primary)
    if secondary_angle_deg is not None:
        secondary = _finite("secondary_angle_deg", secondary_angle_deg)
        if not -90.0 <= secondary <= 90.0:
            raise ValueError(f"secondary_angle_deg must be in [-90, 90] degrees, got {secondary}")
        ds.PositionerSecondaryAngle = _ds(secondary)
    _frame_times_tags(ds, frame_time_s, n)

    if tsyntax in (ExplicitVRLittleEndian, ImplicitVRLittleEndian):
        little = dtype.newbyteorder("<")
        if isinstance(frames, np.ndarray):
            ds.PixelData = np.ascontiguousarray(frames, dtype=little).tobytes()
        else:
            ds.PixelData = b"".join(
                f.astype(little, copy=False).tobytes() for f in _iter_frames(frames, n)
            )
        ds["PixelData"].VR = "OB" if bits_allocated == 8 else "OW"
        ds.LossyImageCompression = "00"
    else:
        opts: dict[str, Any] = dict(
            rows=rows,
            columns=cols,
            samples_per_pixel=1,
            bits_allocated=bits_allocated,
            bits_stored=stored,
            pixel_representation=0,
            photometric_interpretation=photometric,
            number_of_frames=1,
        )
        if tsyntax == JPEGLSNearLossless:
            opts["jls_error"] = int(near_lossless_error)
        if tsyntax == JPEG2000:
            opts["j2k_cr"] = [ratio]
        encoded = list(_encode_frames(frames, n, tsyntax, opts, int(jpeg_quality)))
        total = sum(len(b) for b in encoded)
        if total + 8 * n < _MAX_BOT_BYTES:
            ds.PixelData = encapsulate(encoded, has_bot=True)
        else:
            pixel_data, offsets, lengths = encapsulate_extended(encoded)
            ds.PixelData = pixel_data
            ds.ExtendedOffsetTable = offsets
            ds.ExtendedOffsetTableLengths = lengths
        ds["PixelData"].VR = "OB"
        ds["PixelData"].is_undefined_length = True
        if tsyntax in _LOSSY_METHOD:
            ds.LossyImageCompression = "01"
            ds.LossyImageCompressionMethod = _LOSSY_METHOD[tsyntax]
            ds.LossyImageCompressionRatio = _ds(n * rows * cols * dtype.itemsize / max(total, 1))
        else:
            ds.LossyImageCompression = "00"
    for keyword, value in (extra_tags or {}).items():
        if not tag_for_keyword(keyword):
            raise ValueError(f"extra_tags: {keyword!r} is not a DICOM keyword")
        setattr(ds, keyword, value)
    out = Path(path)
    ds.save_as(out, enforce_file_format=True)
    return out
