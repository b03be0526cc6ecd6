"""Phantom (Vision Research) CINE files as `Radiographs`, read lazily with NumPy.

The high-speed cameras of XROMM labs write CINE files. The layout (Vision Research's "Cine File
Format" document; all little-endian, structures packed):

| where | what |
| --- | --- |
| 0 | CINEFILEHEADER, 44 bytes: `Type` "CI", `Headersize`, `Compression` (0 = uncompressed grey or colour, 1 = JPEG, 2 = raw CFA), `Version`, `FirstMovieImage`, `TotalImageCount`, `FirstImageNo`, `ImageCount`, `OffImageHeader`, `OffSetup`, `OffImageOffsets` (uint32), `TriggerTime` (TIME64) |
| OffImageHeader | BITMAPINFOHEADER, 40 bytes: `biWidth`, `biHeight`, `biBitCount` (8, 16; 24/48 colour), `biCompression`, `biSizeImage`, … |
| OffSetup | SETUP: `FrameRate16` (uint16) at 0, `Length` (uint16, the setup's size) at 142, `FrameRate` (uint32) at 768 and `RealBPP` (uint32) at 896 when the setup is that long |
| OffSetup + Length | tagged blocks up to OffImageOffsets: `BlockSize` (uint32), `Type` (uint16), reserved (uint16), data; type 1002 ("time only") and 1001 hold one TIME64 per image (uint64: seconds in the high 32 bits, fractions of 2⁻³² s in the low 32) |
| OffImageOffsets | `ImageCount` × int64 file positions of the images |
| each position | `AnnotationSize` (uint32), annotation, `ImageSize` (uint32, the last 4 bytes of the annotation), then `ImageSize` bytes of pixels |

Pixels: 8-bit (`uint8`) and 16-bit (`uint16`, values up to `RealBPP` bits) rows are stored
bottom-up when `biHeight > 0` (a Windows DIB; top-down when negative) and are flipped to
diffpose's top-down rows here. Packed 12-bit (2 pixels in 3 bytes) and 10-bit (4 pixels in 5
bytes, big-endian bit order) images are unpacked to `uint16` and read top-down, as other
readers (PIMS) handle them; **packed 10-bit values are returned as stored**: Phantom cameras
store them companded (a look-up table maps them to 12-bit linear values) and that table is not
applied here (a note says so). 24/48-bit colour becomes BT.601 luma. JPEG-compressed and raw
CFA files are refused.

Frame times come from the time block (relative to the first frame); without it from the
setup's frame rate; `times_source` says which.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from ._radiographs import GeometryHints, LazyFrames, RadiographReadError, Radiographs

CINE_MAGIC = b"CI"
_HEADER = struct.Struct("<2sHHHiIiIIIIQ")
_BITMAP = struct.Struct("<IiiHHIIiiII")
SETUP_LENGTH_AT = 142
SETUP_FRAME_RATE_AT = 768
SETUP_REAL_BPP_AT = 896
TIME_BLOCKS = (1002, 1001)


def _time64_s(values: np.ndarray) -> np.ndarray:
    """TIME64 values → seconds relative to the first, exact to 2⁻³² s (the epoch seconds are
    subtracted as integers before any float conversion)."""
    v = values.astype(np.uint64)
    sec = (v >> np.uint64(32)).astype(np.int64)
    frac = (v & np.uint64(0xFFFFFFFF)).astype(np.float64) / 2.0 ** 32
    return (sec - sec[0]).astype(np.float64) + (frac - frac[0])


def unpack_12bit(data: np.ndarray) -> np.ndarray:
    """2 pixels per 3 bytes, big-endian bit order, → uint16."""
    b = data.reshape(-1, 3).astype(np.uint16)
    out = np.empty((b.shape[0], 2), np.uint16)
    out[:, 0] = (b[:, 0] << 4) | (b[:, 1] >> 4)
    out[:, 1] = ((b[:, 1] & 0x0F) << 8) | b[:, 2]
    return out.ravel()


def unpack_10bit(data: np.ndarray) -> np.ndarray:
    """4 pixels per 5 bytes, big-endian bit order, → uint16 (codes as stored)."""
    b = data.reshape(-1, 5).astype(np.uint16)
    out = np.empty((b.shape[0], 4), np.uint16)
    out[:, 0] = (b[:, 0] << 2) | (b[:, 1] >> 6)
    out[:, 1] = ((b[:, 1] & 0x3F) << 4) | (b[:, 2] >> 4)
    out[:, 2] = ((b[:, 2] & 0x0F) << 6) | (b[:, 3] >> 2)
    out[:, 3] = ((b[:, 3] & 0x03) << 8) | b[:, 4]
    return out.ravel()


def _read_at(f, offset: int, size: int, path: str, what: str) -> bytes:
    f.seek(offset)
    data = f.read(size)
    if len(data) != size:
        raise RadiographReadError(path, f"truncated CINE file: {what} at byte {offset} needs "
                                  f"{size} bytes, {len(data)} are left")
    return data


def read_cine(path: str | os.PathLike[str]) -> Radiographs:
    """Read a Phantom CINE file (module docstring) as `Radiographs` with lazily read frames.

    Raises:
        RadiographReadError: (a ValueError) not a CINE file, a truncated file (checked for
            every image's position and the last image's extent when opened), an unsupported
            pixel format (JPEG, raw CFA, other bit depths); the message names the file.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    size = os.path.getsize(path)
    notes = []
    with open(path, "rb") as f:
        head = _HEADER.unpack(_read_at(f, 0, _HEADER.size, path, "the file header"))
        (kind, header_size, compression, _version, _first_movie, _total, first_no, count,
         off_bitmap, off_setup, off_offsets, _trigger) = head
        if kind != CINE_MAGIC:
            raise RadiographReadError(path, "not a CINE file (no 'CI' at the start)")
        if compression == 1:
            raise RadiographReadError(path, "JPEG-compressed CINE files are not supported; "
                                      "save the cine uncompressed in Phantom PCC")
        if compression not in (0, 2):
            raise RadiographReadError(path, f"unknown CINE compression {compression}")
        if compression == 2:
            raise RadiographReadError(path, "raw (uninterpolated colour-filter) CINE files are "
                                      "not supported; save the cine as grey or interpolated")
        if count == 0:
            raise RadiographReadError(path, "the CINE file holds no images")
        (_bi_size, width, height, _planes, bits, bi_compression, _bi_image, _xppm, _yppm, _u,
         _i) = _BITMAP.unpack(_read_at(f, off_bitmap, _BITMAP.size, path, "the image header"))
        rows, cols = abs(height), width
        if rows <= 0 or cols <= 0:
            raise RadiographReadError(path, f"image size {width} x {height} is not positive")
        setup_length = struct.unpack("<H", _read_at(f, off_setup + SETUP_LENGTH_AT, 2, path,
                                                    "the setup"))[0]
        fps = float(struct.unpack("<H", _read_at(f, off_setup, 2, path, "the setup"))[0])
        real_bpp = None
        if setup_length >= SETUP_FRAME_RATE_AT + 4:
            fps32 = struct.unpack("<I", _read_at(f, off_setup + SETUP_FRAME_RATE_AT, 4, path,
                                                 "the setup"))[0]
            fps = float(fps32) if fps32 else fps
        if setup_length >= SETUP_REAL_BPP_AT + 4:
            real_bpp = struct.unpack("<I", _read_at(f, off_setup + SETUP_REAL_BPP_AT, 4, path,
                                                    "the setup"))[0] or None
        times = None
        pos = off_setup + setup_length
        while setup_length and pos + 8 <= off_offsets:
            block_size, block_type, _ = struct.unpack("<IHH", _read_at(f, pos, 8, path,
                                                                       "a tagged block"))
            if block_size < 8 or pos + block_size > off_offsets:
                break
            if block_type in TIME_BLOCKS and times is None and (block_size - 8) == 8 * count:
                raw = np.frombuffer(_read_at(f, pos + 8, 8 * count, path, "the time block"),
                                    "<u8")
                times = _time64_s(raw)
            pos += block_size
        offsets = np.frombuffer(_read_at(f, off_offsets, 8 * count, path, "the image offsets"),
                                "<i8").astype(np.int64)
        if np.any(offsets < 0) or np.any(offsets + 8 > size):
            k = int(np.flatnonzero((offsets < 0) | (offsets + 8 > size))[0])
            raise RadiographReadError(path, f"truncated CINE file: image {k} of {count} starts "
                                      f"at byte {int(offsets[k])}, past the end ({size} bytes)")
        ann = struct.unpack("<I", _read_at(f, int(offsets[0]), 4, path, "image 0"))[0]
        if ann < 8:
            raise RadiographReadError(path, f"image 0: annotation size {ann} < 8")
        image_size = struct.unpack("<I", _read_at(f, int(offsets[0]) + ann - 4, 4, path,
                                                  "image 0"))[0]
        last_ann = struct.unpack("<I", _read_at(f, int(offsets[-1]), 4, path,
                                                f"image {count - 1}"))[0]
        if int(offsets[-1]) + last_ann + image_size > size:
            raise RadiographReadError(path, f"truncated CINE file: image {count - 1} needs bytes "
                                      f"up to {int(offsets[-1]) + last_ann + image_size}, the "
                                      f"file has {size}")
    pixels = rows * cols
    stored_bits = image_size * 8 // pixels if pixels else 0
    colour = bits in (24, 48)
    if bits == 8 and stored_bits == 8:
        dtype, unpack, flip = np.dtype(np.uint8), None, height > 0
    elif bits == 16 and stored_bits == 16:
        dtype, unpack, flip = np.dtype(np.uint16), None, height > 0
    elif stored_bits == 12 and pixels % 2 == 0:
        dtype, unpack, flip = np.dtype(np.uint16), unpack_12bit, False
    elif stored_bits == 10 and pixels % 4 == 0:
        dtype, unpack, flip = np.dtype(np.uint16), unpack_10bit, False
        notes.append("packed 10-bit codes as stored (Phantom's companding look-up table is not "
                     "applied)")
    elif colour and stored_bits == bits:
        dtype, unpack, flip = np.dtype(np.uint8 if bits == 24 else np.uint16), None, height > 0
        notes.append("colour CINE: frames are BT.601 luma of the BGR pixels")
    else:
        raise RadiographReadError(path, f"unsupported CINE pixel format: biBitCount {bits}, "
                                  f"biCompression {bi_compression}, {stored_bits} stored bits "
                                  "per pixel")
    needed = (pixels * stored_bits + 7) // 8
    if image_size < needed:
        raise RadiographReadError(path, f"image size {image_size} bytes is less than the "
                                  f"{needed} a {cols} x {rows} {stored_bits}-bit image needs")

    def decode(raw: bytes, k: int) -> np.ndarray:
        if colour:
            px = np.frombuffer(raw[: pixels * bits // 8], "<u1" if bits == 24 else "<u2")
            bgr = px.reshape(rows, cols, 3).astype(np.float64)
            grey = 0.299 * bgr[..., 2] + 0.587 * bgr[..., 1] + 0.114 * bgr[..., 0]
            out = np.round(grey).astype(dtype)
        elif unpack is None:
            out = np.frombuffer(raw[: pixels * dtype.itemsize], dtype.newbyteorder("<")).astype(
                dtype).reshape(rows, cols)
        else:
            out = unpack(np.frombuffer(raw[:needed], np.uint8)).reshape(rows, cols)
        return np.ascontiguousarray(out[::-1] if flip else out)

    def read_one(f, k: int) -> np.ndarray:
        p = int(offsets[k])
        ann_k = struct.unpack("<I", _read_at(f, p, 4, path, f"image {k}"))[0]
        if ann_k < 8:
            raise RadiographReadError(path, f"image {k}: annotation size {ann_k} < 8")
        size_k = struct.unpack("<I", _read_at(f, p + ann_k - 4, 4, path, f"image {k}"))[0]
        if size_k < needed:
            raise RadiographReadError(path, f"image {k}: {size_k} bytes, {needed} needed")
        return decode(_read_at(f, p + ann_k, needed if unpack is not None else size_k, path,
                               f"image {k}"), k)

    def read_frame(k: int) -> np.ndarray:
        with open(path, "rb") as f:
            return read_one(f, k)

    def iterate():
        with open(path, "rb") as f:
            for k in range(count):
                yield read_one(f, k)

    frames = LazyFrames(count, (rows, cols), dtype, read_frame,
                        f"CINE {os.path.basename(path)}", iterate=iterate)
    notes.insert(0, f"Phantom CINE: {count} images from image number {first_no}, "
                    f"{stored_bits} stored bits per pixel"
                    + (f", RealBPP {real_bpp}" if real_bpp else ""))
    source = None
    if times is not None:
        source = "CINE time block"
    elif fps > 0:
        times = np.arange(count, dtype=np.float64) / fps
        source = "CINE frame rate"
    return Radiographs(frames=frames, pixel_spacing_mm=None, pixel_spacing_source=None,
                       times_s=times, times_source=source,
                       geometry_hints=GeometryHints(), paths=(path,), notes=tuple(notes))
