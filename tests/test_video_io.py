"""Video (AVI/MP4 through OpenCV) and Phantom CINE input, dispatched by read_radiographs."""

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from diffpose import io
from diffpose.io._cine import unpack_10bit, unpack_12bit

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "xromm_pig_trial01"
AVI = DATA / "20061229susD_Trial01_cam1_reduced.avi"


def opencv_frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        out.append(f)
    cap.release()
    return out


def grey(bgr):
    """What diffpose makes of an OpenCV frame: channel 0 if grey, else BT.601 luma."""
    if np.array_equal(bgr[..., 0], bgr[..., 1]) and np.array_equal(bgr[..., 0], bgr[..., 2]):
        return bgr[..., 0]
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)


def write_avi(path, frames, fps=50.0, colour=False):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h), colour)
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


@pytest.mark.skipif(not AVI.is_file(), reason="example data (../shared/data) not present")
def test_example_avi_equals_opencv():
    rad = io.read_radiographs(AVI)
    ref = opencv_frames(AVI)
    assert rad.frames.shape == (len(ref), 1024, 1024) == (25, 1024, 1024)
    for k in (0, 7, 24, 3):  # random access, backwards too
        assert np.array_equal(rad.frames[k], ref[k][..., 0])
    for k, f in enumerate(rad.frames):  # sequential
        assert np.array_equal(f, ref[k][..., 0])
    np.testing.assert_allclose(rad.times_s[1], 1 / 30.0)
    assert rad.times_source == "container frame rate"
    assert any("playback rate" in n for n in rad.notes)


def test_small_written_avi_grey_and_colour(tmp_path):
    rng = np.random.default_rng(0)
    grey = [rng.integers(0, 255, (48, 64), dtype=np.uint8) for _ in range(7)]
    p = write_avi(tmp_path / "g.avi", grey, fps=125.0)
    rad = io.read_radiographs(p)
    ref = opencv_frames(p)
    assert rad.frames.shape == (7, 48, 64) and rad.frames.dtype == np.uint8
    np.testing.assert_array_equal(np.asarray(rad.frames), np.stack([f[..., 0] for f in ref]))
    np.testing.assert_allclose(np.diff(rad.times_s), 1 / 125.0)
    col = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(4)]
    p = write_avi(tmp_path / "c.avi", col, colour=True)
    ref = opencv_frames(p)
    rad = io.read_radiographs(p)
    np.testing.assert_array_equal(rad.frames[2], cv2.cvtColor(ref[2], cv2.COLOR_BGR2GRAY))
    inv = io.read_radiographs(p, invert=True)
    np.testing.assert_array_equal(inv.frames[1], 255 - rad.frames[1])


def test_mp4_dispatch(tmp_path):
    p = str(tmp_path / "v.mp4")
    vw = cv2.VideoWriter(p, cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (64, 48), True)
    for k in range(5):
        vw.write(np.full((48, 64, 3), 40 * k, np.uint8))
    vw.release()
    rad = io.read_radiographs(p)
    ref = opencv_frames(p)
    assert len(rad) == 5
    for k in range(5):
        np.testing.assert_array_equal(rad.frames[k], grey(ref[k]))


def test_truncated_avi(tmp_path):
    rng = np.random.default_rng(1)
    p = write_avi(tmp_path / "g.avi", [rng.integers(0, 255, (120, 160), dtype=np.uint8)
                                       for _ in range(20)])
    data = Path(p).read_bytes()
    bad = tmp_path / "cut.avi"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(io.RadiographReadError, match=r"cut\.avi: .*truncated or corrupt"):
        io.read_radiographs(bad)
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"RIFF\x00\x00\x00\x00AVI " + b"\x00" * 100)
    with pytest.raises(io.RadiographReadError, match="junk.avi"):
        io.read_radiographs(junk)


# --- CINE ---------------------------------------------------------------------------------------
def write_cine(path, frames, *, bits, times_s=None, frame_rate=1000, real_bpp=None,
               packed=None, top_down=False, compression=0, setup_length=1024):
    """A CINE file laid out as Vision Research's format document says (test-only writer):
    header, BITMAPINFOHEADER, setup (Length at 142, FrameRate at 768, RealBPP at 896), tagged
    time block (type 1002, TIME64), image offsets, then per image annotation + pixels with the
    rows bottom-up (biHeight > 0)."""
    frames = np.asarray(frames)
    n, h, w = frames.shape
    header_size, bitmap_size = 44, 40
    off_bitmap = header_size
    off_setup = off_bitmap + bitmap_size
    setup = bytearray(setup_length)
    struct.pack_into("<H", setup, 0, min(frame_rate, 65535))
    setup[140:142] = b"ST"
    struct.pack_into("<H", setup, 142, setup_length)
    if setup_length >= 772:
        struct.pack_into("<I", setup, 768, frame_rate)
    if setup_length >= 900:
        struct.pack_into("<I", setup, 896, real_bpp or bits)
    blocks = b""
    if times_s is not None:
        t = np.asarray(times_s, np.float64)
        sec = (1_700_000_000 + np.floor(t)).astype(np.uint64)  # epoch seconds
        frac = np.round((t - np.floor(t)) * 2**32).astype(np.uint64)
        t64 = (sec << np.uint64(32)) | frac
        blocks = struct.pack("<IHH", 8 + 8 * n, 1002, 0) + t64.astype("<u8").tobytes()
    off_offsets = off_setup + setup_length + len(blocks)
    images = []
    for f in frames:
        rows = f if top_down else f[::-1]
        if packed == 12:
            v = rows.astype(np.uint16).ravel().reshape(-1, 2)
            b = np.empty((v.shape[0], 3), np.uint8)
            b[:, 0] = v[:, 0] >> 4
            b[:, 1] = ((v[:, 0] & 0xF) << 4) | (v[:, 1] >> 8)
            b[:, 2] = v[:, 1] & 0xFF
            data = b.tobytes()
        elif bits == 8:
            data = rows.astype(np.uint8).tobytes()
        else:
            data = rows.astype("<u2").tobytes()
        annotation = struct.pack("<I", 8) + struct.pack("<I", len(data))
        images.append(annotation + data)
    pos = off_offsets + 8 * n
    offsets = []
    for im in images:
        offsets.append(pos)
        pos += len(im)
    bi_bits = 16 if packed else bits
    header = struct.pack("<2sHHHiIiIIIIQ", b"CI", header_size, compression, 1, 0, n, 0, n,
                         off_bitmap, off_setup, off_offsets, 0)
    bitmap = struct.pack("<IiiHHIIiiII", 40, w, -h if top_down else h, 1, bi_bits,
                         1024 if packed else 0, len(images[0]) - 8, 0, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(header + bitmap + bytes(setup) + blocks)
        f.write(np.asarray(offsets, "<i8").tobytes())
        for im in images:
            f.write(im)
    return path


@pytest.mark.parametrize("bits", [8, 16])
def test_cine_8_and_16_bit(tmp_path, bits):
    rng = np.random.default_rng(bits)
    top = 255 if bits == 8 else 4095
    frames = rng.integers(0, top + 1, (6, 30, 44)).astype(np.uint8 if bits == 8 else np.uint16)
    times = np.array([0.0, 0.001, 0.002, 0.0031, 0.004, 0.005])
    p = write_cine(tmp_path / "x.cine", frames, bits=bits, times_s=times, real_bpp=12)
    rad = io.read_radiographs(p)
    assert rad.frames.shape == (6, 30, 44)
    assert rad.frames.dtype == (np.uint8 if bits == 8 else np.uint16)
    np.testing.assert_array_equal(np.asarray(rad.frames), frames)  # rows top-down again
    np.testing.assert_array_equal(rad.frames[-1], frames[-1])
    np.testing.assert_allclose(rad.times_s, times, atol=1e-9)
    assert rad.times_source == "CINE time block"
    assert "RealBPP 12" in rad.notes[0]


def test_cine_frame_rate_fallback_top_down_and_packed12(tmp_path):
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 4096, (3, 8, 12)).astype(np.uint16)
    p = write_cine(tmp_path / "a.cine", frames, bits=16, frame_rate=2000, top_down=True)
    rad = io.read_radiographs(p)
    np.testing.assert_array_equal(np.asarray(rad.frames), frames)
    np.testing.assert_allclose(rad.times_s, [0, 0.0005, 0.001])
    assert rad.times_source == "CINE frame rate"
    p = write_cine(tmp_path / "p.cine", frames, bits=16, packed=12, top_down=True)
    np.testing.assert_array_equal(np.asarray(io.read_radiographs(p).frames), frames)
    # old, short setup: FrameRate16 only
    p = write_cine(tmp_path / "o.cine", frames, bits=16, frame_rate=500, setup_length=200)
    np.testing.assert_allclose(io.read_radiographs(p).times_s, [0, 0.002, 0.004])


def test_unpack_bit_order():
    # 12-bit: 0xABC, 0x123 -> bytes AB C1 23
    np.testing.assert_array_equal(unpack_12bit(np.array([0xAB, 0xC1, 0x23], np.uint8)),
                                  [0xABC, 0x123])
    # 10-bit: 4 values 0x3FF, 0x001, 0x2AA, 0x155 packed big-endian into 40 bits
    bits = "".join(f"{v:010b}" for v in (0x3FF, 0x001, 0x2AA, 0x155))
    data = np.array([int(bits[i:i + 8], 2) for i in range(0, 40, 8)], np.uint8)
    np.testing.assert_array_equal(unpack_10bit(data), [0x3FF, 0x001, 0x2AA, 0x155])


def test_cine_bad_input(tmp_path):
    frames = np.zeros((4, 10, 12), np.uint8)
    p = write_cine(tmp_path / "x.cine", frames, bits=8)
    data = Path(p).read_bytes()
    cut = tmp_path / "cut.cine"
    cut.write_bytes(data[:-30])
    with pytest.raises(io.RadiographReadError, match=r"cut\.cine: truncated CINE file: image 3"):
        io.read_radiographs(cut)
    cut.write_bytes(data[:60])
    with pytest.raises(io.RadiographReadError, match=r"cut\.cine: truncated CINE file"):
        io.read_radiographs(cut)
    jpeg = write_cine(tmp_path / "j.cine", frames, bits=8, compression=1)
    with pytest.raises(io.RadiographReadError, match="JPEG-compressed CINE"):
        io.read_radiographs(jpeg)
