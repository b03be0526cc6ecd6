"""`read_radiographs`: one entry point for DICOM files, DICOM series, PNG/TIFF stacks, videos
(AVI/MP4/MOV through OpenCV) and Phantom CINE files."""

from __future__ import annotations

import glob
import os
from pathlib import Path

from ._cine import read_cine
from ._dicom import read_dicom_file, read_dicom_series
from ._radiographs import RadiographReadError, Radiographs
from ._stack import IMAGE_SUFFIXES, natural_key, read_image_stack
from ._video import invert_radiographs, read_video

_DICOM_SUFFIXES = (".dcm", ".dicom", ".dic")
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGIC = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")


def _kind(path: str) -> str:
    """'dicom', 'image', 'video', 'cine' or 'unknown' from the file's first bytes (then its
    suffix)."""
    try:
        with open(path, "rb") as f:
            head = f.read(132)
    except OSError as exc:
        raise RadiographReadError(path, f"cannot read file ({exc})") from None
    if len(head) == 132 and head[128:132] == b"DICM":
        return "dicom"
    if head.startswith(_PNG_MAGIC) or head[:4] in _TIFF_MAGIC:
        return "image"
    if head[:2] == b"CI" and head[2:4] == b"\x2c\x00":  # CINE: "CI", Headersize 44
        return "cine"
    if (head[:4] == b"RIFF" and head[8:12] == b"AVI ") or head[4:8] == b"ftyp" or \
            head[:4] == b"\x1a\x45\xdf\xa3":  # AVI, MP4/MOV (ISO BMFF), Matroska/WebM
        return "video"
    suffix = Path(path).suffix.lower()
    if suffix in _DICOM_SUFFIXES:
        return "dicom"
    if suffix in IMAGE_SUFFIXES:
        return "image"
    return "unknown"


def _read_files(
    paths: list[str], origin: str, *, invert: bool | None, rescale: bool
) -> Radiographs:
    kinds = {p: _kind(p) for p in paths}
    dicom = [p for p in paths if kinds[p] == "dicom"]
    images = [p for p in paths if kinds[p] == "image"]
    if dicom and images:
        raise RadiographReadError(
            origin, f"mixes DICOM ({len(dicom)}) and PNG/TIFF ({len(images)}) files; pick one kind"
        )
    if dicom:
        if len(dicom) == 1:
            return read_dicom_file(dicom[0], invert=invert, rescale=rescale)
        return read_dicom_series(dicom, invert=invert, rescale=rescale, natural=natural_key)
    if images:
        return read_image_stack(images, invert=invert)
    raise RadiographReadError(origin, "holds no DICOM, PNG or TIFF files")


def read_radiographs(
    path: str | os.PathLike[str], *, invert: bool | None = None, rescale: bool = True
) -> Radiographs:
    """Read a radiograph sequence from a DICOM file, a folder or a glob pattern.

    `path` may be:

    * one DICOM file, single- or multi-frame, uncompressed or compressed (JPEG baseline and
      extended, JPEG lossless, JPEG-LS, JPEG 2000, RLE, deflated), decoded by pydicom 3 with
      its pillow / pylibjpeg / pyjpegls plug-ins;
    * one PNG or (multi-page) TIFF file;
    * one video, AVI / MP4 / MOV / MKV (recognised by content), decoded lazily by OpenCV
      (`diffpose.io._video`; frame times from the container's playback rate, which may not be
      the capture rate);
    * one Phantom CINE file (recognised by content; 8/16-bit, packed 10/12-bit; frame times
      from its time block; `diffpose.io._cine`);
    * a folder: its DICOM files form a series sorted by InstanceNumber, then AcquisitionTime,
      then file name; otherwise its `.png`/`.tif`/`.tiff` files form a stack in natural
      file-name order (frame2 before frame10);
    * a glob pattern (`"run1/frame_*.png"`), natural order.

    Frames are decoded lazily: `Radiographs.frames` is a `LazyFrames` whose memory behaviour
    is documented there (one frame per access; `np.asarray` allocates the cine once).

    Conventions of the result (see `Radiographs` and `GeometryHints`): pixel `(u, v)` is
    `frames[t, v, u]`; `pixel_spacing_mm` is `(du, dv)`, converted from DICOM's
    `[row, column]` order, preferring ImagerPixelSpacing (detector plane) over PixelSpacing;
    `times_s` from FrameTimeVector, else FrameTime, else CineRate, else None; angles
    in `geometry_hints` are degrees as stored (with `_rad` properties). Missing tags are None,
    never guessed.

    Pixel values: DICOM colour (RGB/YBR) frames become grey (ITU-R BT.601 luma, same dtype);
    unused high bits (BitsStored < BitsAllocated) are masked off; signed data stay signed.

    Args:
        path: file, folder or glob pattern.
        invert: None (default) inverts MONOCHROME1 DICOM so that every result has MONOCHROME2
            polarity (larger = brighter on a display; for an attenuation image, larger = less
            attenuation only if the file was written that way); True always inverts (for
            image stacks: `iinfo.max - value`); False keeps stored values.
        rescale: apply RescaleSlope/RescaleIntercept when they are present and not the
            identity; the frames are then float32.

    Raises:
        FileNotFoundError: `path` does not exist (or a glob matches nothing).
        RadiographReadError: (a ValueError) a corrupt, truncated or non-image file, DICOM
            without Pixel Data, a stack whose images differ in size or type, or a transfer
            syntax that cannot be decoded (the message says which package to install). The
            message names the file. Errors in one frame's data surface when that frame is read.
    """
    raw = os.fspath(path)
    if os.path.isdir(raw):
        entries = sorted(os.listdir(raw), key=natural_key)
        # DICOMDIR is a media index (no pixels), never a frame of the series.
        files = [
            os.path.join(raw, e)
            for e in entries
            if not e.startswith(".") and e.upper() != "DICOMDIR"
        ]
        files = [f for f in files if os.path.isfile(f)]
        if not files:
            raise RadiographReadError(raw, "folder holds no files")
        kinds = {f: _kind(f) for f in files}
        wanted = [f for f in files if kinds[f] in ("dicom", "image")]
        if not wanted:
            raise RadiographReadError(raw, "folder holds no DICOM, PNG or TIFF files")
        return _read_files(wanted, raw, invert=invert, rescale=rescale)
    if os.path.isfile(raw):
        kind = _kind(raw)
        if kind == "image":
            return read_image_stack([raw], invert=invert)
        if kind == "dicom":
            return read_dicom_file(raw, invert=invert, rescale=rescale)
        if kind == "cine":
            return invert_radiographs(read_cine(raw), invert)
        if kind == "video":
            return invert_radiographs(read_video(raw), invert)
        # No magic and no known suffix: DICOM without a preamble is still possible.
        try:
            return read_dicom_file(raw, invert=invert, rescale=rescale)
        except RadiographReadError:
            raise RadiographReadError(
                raw, "not a DICOM, PNG or TIFF file (unrecognised content)"
            ) from None
    if glob.has_magic(raw):
        matches = sorted((p for p in glob.glob(raw) if os.path.isfile(p)), key=natural_key)
        if not matches:
            raise FileNotFoundError(f"{raw}: the pattern matches no files")
        return _read_files(matches, raw, invert=invert, rescale=rescale)
    raise FileNotFoundError(f"{raw}: no such file or folder")
