"""TIFF (multi-page) and PNG image stacks, read lazily with pillow; PNG stacks written.

An image stack carries no acquisition geometry and no timing: `read_radiographs` returns None for
all of it rather than inventing values (TIFF resolution tags are print DPI, not detector pitch).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, cast

import numpy as np

from ._radiographs import GeometryHints, LazyFrames, RadiographReadError, Radiographs

IMAGE_SUFFIXES = (".png", ".tif", ".tiff")
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
# pillow mode → dtype of the grey frames we return
_MODE_DTYPE = {
    "1": np.uint8,
    "L": np.uint8,
    "LA": np.uint8,
    "P": np.uint8,
    "RGB": np.uint8,
    "RGBA": np.uint8,
    "I;16": np.uint16,
    "I;16L": np.uint16,
    "I;16B": np.uint16,
    "I;16N": np.uint16,
    "I": np.int32,
    "F": np.float32,
}


def natural_key(name: str) -> tuple[Any, ...]:
    """Sort key that orders embedded numbers numerically: frame2 < frame10."""
    return tuple(int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name))


def _open(path: str) -> Any:
    from PIL import Image, UnidentifiedImageError

    try:
        return Image.open(path)
    except UnidentifiedImageError:
        raise RadiographReadError(path, "not a readable image (PNG/TIFF) file") from None
    except OSError as exc:
        raise RadiographReadError(path, f"cannot open image ({exc})") from None


def _to_grey(im: Any, path: str, page: int) -> np.ndarray:
    mode = im.mode
    if mode == "1":
        return np.array(im.convert("L"), dtype=np.uint8, copy=True)
    if mode == "P":
        im = im.convert("RGB")
        mode = "RGB"
    arr = np.asarray(im)
    if mode in ("RGB", "RGBA"):
        grey = np.rint(arr[..., :3].astype(np.float32) @ _LUMA)
        return np.clip(grey, 0, 255).astype(np.uint8)
    if mode == "LA":
        return np.ascontiguousarray(arr[..., 0])
    target = np.dtype(_MODE_DTYPE[mode])
    return np.array(arr, dtype=target, copy=True)


def _page_reader(pages: list[tuple[str, int]], shape: tuple[int, int], dtype: np.dtype[Any]):
    def read(i: int) -> np.ndarray:
        path, page = pages[i]
        try:
            with _open(path) as im:
                im.seek(page)
                arr = _to_grey(im, path, page)
        except RadiographReadError:
            raise
        except (OSError, ValueError, EOFError, SyntaxError) as exc:
            where = f"page {page}" if page else "image"
            raise RadiographReadError(path, f"{where} could not be decoded ({exc})") from None
        if arr.shape != shape or arr.dtype != dtype:
            raise RadiographReadError(
                path, f"page {page} is {arr.shape} {arr.dtype}, the stack is {shape} {dtype}"
            )
        return arr

    return read


def _page_iterator(pages: list[tuple[str, int]], shape: tuple[int, int], dtype: np.dtype[Any]):
    """Read pages in order, opening each file once (pillow seeks a TIFF page by walking the
    directory chain, so per-page random access would cost O(T^2) for a long stack)."""

    def iterate():
        i = 0
        while i < len(pages):
            path = pages[i][0]
            try:
                with _open(path) as im:
                    while i < len(pages) and pages[i][0] == path:
                        page = pages[i][1]
                        im.seek(page)
                        arr = _to_grey(im, path, page)
                        if arr.shape != shape or arr.dtype != dtype:
                            raise RadiographReadError(
                                path,
                                f"page {page} is {arr.shape} {arr.dtype}, the stack is "
                                f"{shape} {dtype}",
                            )
                        yield arr
                        i += 1
            except RadiographReadError:
                raise
            except (OSError, ValueError, EOFError, SyntaxError) as exc:
                page = pages[i][1]
                where = f"page {page}" if page else "image"
                raise RadiographReadError(path, f"{where} could not be decoded ({exc})") from None

    return iterate


def read_image_stack(paths: list[str], *, invert: bool | None = None) -> Radiographs:
    """Read PNG/TIFF files (each possibly multi-page) as one lazily decoded `(T, H, W)` stack.

    Frames are in the order of `paths` (pages within a file in file order). Colour images are
    converted to grey (ITU-R BT.601 luma); 8-bit, 16-bit, 32-bit integer and float32 grey
    images are returned with their own dtype. Every page must have the size and pixel type
    of the first one; otherwise a `RadiographReadError` names the offending file.

    `invert=True` flips integer frames to `iinfo(dtype).max - value` (image files have no
    photometric tag, so nothing is inverted by default). Geometry, spacing and timing are None.
    """
    if not paths:
        raise ValueError("read_image_stack needs at least one file")
    pages: list[tuple[str, int]] = []
    shape: tuple[int, int] | None = None
    mode0 = None
    for path in paths:
        with _open(path) as im:
            n_pages = int(getattr(im, "n_frames", 1))
            for k in range(n_pages):
                # Headers only (pillow decodes pixels on access): every page is checked now,
                # so a mismatch is reported when the stack is opened, naming file and page.
                try:
                    im.seek(k)
                except (OSError, ValueError, EOFError) as exc:
                    raise RadiographReadError(path, f"page {k} cannot be read ({exc})") from None
                mode = im.mode
                if mode not in _MODE_DTYPE:
                    raise RadiographReadError(path, f"pillow image mode {mode!r} is not supported")
                size = (int(im.size[1]), int(im.size[0]))  # pillow size is (width, height)
                if shape is None:
                    shape, mode0 = size, mode
                elif size != shape or np.dtype(_MODE_DTYPE[mode]) != np.dtype(
                        _MODE_DTYPE[cast(str, mode0)]):  # mode0 is set with shape
                    where = f"page {k} is" if n_pages > 1 else "image is"
                    raise RadiographReadError(
                        path,
                        f"{where} {size[0]} x {size[1]} ({mode}) but the stack's first image "
                        f"{os.path.basename(paths[0])} is {shape[0]} x {shape[1]} ({mode0})",
                    )
        pages.extend((path, k) for k in range(n_pages))
    assert shape is not None and mode0 is not None
    dtype = np.dtype(_MODE_DTYPE[mode0])
    read = _page_reader(pages, shape, dtype)
    iterate = _page_iterator(pages, shape, dtype)
    notes: list[str] = []
    if mode0 in ("RGB", "RGBA", "P"):
        notes.append(f"{mode0} colour images converted to grey (ITU-R BT.601 luma)")
    inverted = bool(invert)
    if inverted:
        if dtype.kind == "f":
            raise ValueError("invert=True needs integer frames; float images have no fixed range")
        top = np.iinfo(dtype).max
        plain = read

        def read(i: int) -> np.ndarray:
            return (top - plain(i)).astype(dtype)

        plain_iterate = iterate

        def iterate():
            for frame in plain_iterate():
                yield (top - frame).astype(dtype)

        notes.append(f"values inverted on request ({top} - value)")
    frames = LazyFrames(
        len(pages), shape, dtype, read, description=f"{len(paths)} image file(s)", iterate=iterate
    )
    return Radiographs(
        frames=frames,
        pixel_spacing_mm=None,
        pixel_spacing_source=None,
        times_s=None,
        times_source=None,
        geometry_hints=GeometryHints(),
        paths=tuple(paths),
        inverted=inverted,
        rescaled=False,
        notes=tuple(notes),
    )


def write_png_stack(
    folder: str | os.PathLike[str], frames: Any, *, prefix: str = "frame_"
) -> list[Path]:
    """Write `(T, H, W)` uint8/uint16 frames as `prefix00000.png`, … (8/16-bit grey PNG).

    The folder is created if needed; the zero-padded names sort correctly in any order, and
    `read_radiographs(folder)` reads them back in frame order. Returns the paths written.
    """
    from PIL import Image

    shape = getattr(frames, "shape", None)
    dtype = getattr(frames, "dtype", None)
    if shape is None or dtype is None:
        frames = np.asarray(frames)
        shape, dtype = frames.shape, frames.dtype
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"frames must have a non-empty shape (T, H, W), got {tuple(shape)}")
    if np.dtype(dtype) not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        raise TypeError(f"frames must be uint8 or uint16, got {dtype}")
    out_dir = Path(folder)
    out_dir.mkdir(parents=True, exist_ok=True)
    width = max(5, len(str(shape[0] - 1)))
    written = []
    for i in range(shape[0]):
        frame = np.ascontiguousarray(frames[i])
        path = out_dir / f"{prefix}{i:0{width}d}.png"
        Image.fromarray(frame).save(path, format="PNG")
        written.append(path)
    return written
