"""Tests of diffpose.io: DICOM writing/reading round trips, lazy frames, stacks and bad files.

Every file is made in tmp_path at test time (or is one of the test files that ship inside the
installed pydicom package, compared with pydicom's own decoding).
"""

from __future__ import annotations

import io
import os
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pydicom
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image
from pydicom.data import get_testdata_file
from pydicom.encaps import encapsulate

from diffpose.io import (
    TRANSFER_SYNTAXES,
    GeometryHints,
    LazyFrames,
    RadiographReadError,
    _dicom_write,
    blank_frames,
    read_image_stack,
    read_radiographs,
    write_dicom,
    write_png_stack,
)
from diffpose.io._stack import natural_key

LOSSLESS = ["explicit", "implicit", "rle", "jpeg-ls-lossless", "jpeg2000-lossless"]


def _noise(shape, dtype=np.uint16, top=4095, seed=0):
    return np.random.default_rng(seed).integers(0, top + 1, shape).astype(dtype)


def _smooth(shape, dtype=np.uint16, top=4000):
    t, h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    out = [
        (0.5 + 0.4 * np.sin(u / 9.0 + k) * np.cos(v / 13.0 - 0.3 * k)) * top for k in range(t)
    ]
    return np.rint(out).astype(dtype)


def _testfile(name):
    path = get_testdata_file(name, download=False)
    if path is None:
        pytest.skip(f"{name} does not ship with the installed pydicom")
    return path


# ---------------------------------------------------------------- write → read round trips


@pytest.mark.parametrize("syntax", LOSSLESS)
def test_lossless_round_trip_with_metadata(tmp_path, syntax):
    frames = _noise((4, 48, 70))
    path = write_dicom(
        tmp_path / "cine.dcm",
        frames,
        pixel_spacing_mm=(0.2, 0.3),
        frame_time_s=0.04,
        sid_mm=1100.0,
        sod_mm=780.5,
        primary_angle_deg=12.5,
        secondary_angle_deg=-7.0,
        transfer_syntax=syntax,
    )
    r = read_radiographs(path)
    assert isinstance(r.frames, LazyFrames)
    assert r.frames.shape == (4, 48, 70) and r.frames.dtype == np.uint16
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    assert r.pixel_spacing_mm == pytest.approx((0.2, 0.3))
    assert r.pixel_spacing_source == "ImagerPixelSpacing"
    np.testing.assert_allclose(r.times_s, [0.0, 0.04, 0.08, 0.12])
    assert r.times_source == "FrameTime"
    with pytest.warns(DeprecationWarning, match="renamed times_s"):
        np.testing.assert_array_equal(r.frame_time_s, r.times_s)
    with pytest.warns(DeprecationWarning, match="renamed times_source"):
        assert r.frame_time_source == r.times_source
    h = r.geometry_hints
    assert (h.sid_mm, h.sod_mm) == (1100.0, 780.5)
    assert (h.primary_angle_deg, h.secondary_angle_deg) == (12.5, -7.0)
    assert h.primary_angle_rad == pytest.approx(np.deg2rad(12.5))
    assert h.modality == "XA" and h.photometric_interpretation == "MONOCHROME2"
    assert h.transfer_syntax == TRANSFER_SYNTAXES[syntax].name
    assert r.shape == (48, 70) and len(r) == 4 and not r.inverted and not r.rescaled


def test_written_file_is_valid_multiframe_xa(tmp_path):
    path = write_dicom(
        tmp_path / "a.dcm", _noise((3, 8, 10)), pixel_spacing_mm=(0.2, 0.3), frame_time_s=0.1
    )
    ds = pydicom.dcmread(path)
    assert ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.12.1"
    assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
    assert ds.StudyInstanceUID != ds.SeriesInstanceUID
    assert ds.NumberOfFrames == 3 and ds.Modality == "XA"
    # DICOM order is [row spacing, column spacing] = [dv, du]
    assert [float(x) for x in ds.ImagerPixelSpacing] == [0.3, 0.2]
    assert float(ds.FrameTime) == 100.0
    assert ds.FrameIncrementPointer == 0x00181063
    np.testing.assert_array_equal(ds.pixel_array, _noise((3, 8, 10)))


def test_uint8_round_trip_and_single_frame(tmp_path):
    frames = _noise((1, 20, 30), np.uint8, 255)
    r = read_radiographs(write_dicom(tmp_path / "one.dcm", frames, transfer_syntax="rle"))
    assert r.frames.dtype == np.uint8 and r.frames.shape == (1, 20, 30)
    np.testing.assert_array_equal(r.frames[0], frames[0])


def test_uneven_frame_times_use_frame_time_vector(tmp_path):
    times = np.array([0.0, 0.033, 0.070, 0.101, 0.140]) + 5.0
    path = write_dicom(tmp_path / "t.dcm", _noise((5, 4, 4)), frame_time_s=times)
    assert pydicom.dcmread(path).FrameIncrementPointer == 0x00181065
    r = read_radiographs(path)
    assert r.times_source == "FrameTimeVector"
    np.testing.assert_allclose(r.times_s, times - times[0], atol=1e-9)


def test_missing_tags_are_none(tmp_path):
    r = read_radiographs(write_dicom(tmp_path / "bare.dcm", _noise((2, 5, 6))))
    assert r.pixel_spacing_mm is None and r.pixel_spacing_source is None
    assert r.times_s is None and r.times_source is None
    h = r.geometry_hints
    for field in ("sid_mm", "sod_mm", "primary_angle_deg", "secondary_angle_deg",
                  "imager_pixel_spacing_mm", "pixel_spacing_mm", "magnification_factor",
                  "intensifier_size_mm", "model"):
        assert getattr(h, field) is None, field
    assert h.primary_angle_rad is None and h.secondary_angle_rad is None
    assert GeometryHints().sid_mm is None


def test_pixel_spacing_fallback_and_cine_rate(tmp_path):
    path = write_dicom(
        tmp_path / "ps.dcm",
        _noise((3, 5, 6)),
        extra_tags={"PixelSpacing": [0.5, 0.25], "CineRate": 25},
    )
    r = read_radiographs(path)
    assert r.pixel_spacing_mm == (0.25, 0.5)  # (du, dv) from [row, column]
    assert r.pixel_spacing_source == "PixelSpacing"
    assert r.geometry_hints.imager_pixel_spacing_mm is None
    assert any("PixelSpacing" in n for n in r.notes)
    assert r.times_source == "CineRate"
    np.testing.assert_allclose(r.times_s, [0.0, 0.04, 0.08])


def test_enhanced_functional_group_tags(tmp_path):
    from pydicom.dataset import Dataset

    path = write_dicom(tmp_path / "e.dcm", _noise((2, 5, 6)))
    ds = pydicom.dcmread(path)
    geometry, pixel_props, measures, positioner = Dataset(), Dataset(), Dataset(), Dataset()
    geometry.DistanceSourceToDetector = "1200"
    pixel_props.ImagerPixelSpacing = [0.3, 0.2]
    measures.PixelSpacing = [0.25, 0.15]
    positioner.PositionerPrimaryAngle = "-30"
    shared = Dataset()
    shared.XRayGeometrySequence = [geometry]
    shared.FramePixelDataPropertiesSequence = [pixel_props]
    shared.PixelMeasuresSequence = [measures]
    per_frame = Dataset()
    per_frame.PositionerPositionSequence = [positioner]
    ds.SharedFunctionalGroupsSequence = [shared]
    ds.PerFrameFunctionalGroupsSequence = [per_frame, per_frame]
    ds.save_as(path)
    r = read_radiographs(path)
    h = r.geometry_hints
    assert h.sid_mm == 1200 and h.primary_angle_deg == -30 and h.secondary_angle_deg is None
    assert r.pixel_spacing_mm == (0.2, 0.3) and r.pixel_spacing_source == "ImagerPixelSpacing"
    assert h.pixel_spacing_mm == (0.15, 0.25)
    assert any("first frame's functional group PositionerPositionSequence" in n for n in r.notes)


def test_bad_frame_time_vector_is_ignored_with_a_note(tmp_path):
    tags = {"FrameTimeVector": [0, 40]}
    path = write_dicom(tmp_path / "v.dcm", _noise((3, 4, 4)), extra_tags=tags)
    r = read_radiographs(path)
    assert r.times_s is None
    assert any("FrameTimeVector" in n for n in r.notes)


def test_jpeg_ls_near_lossless_error_bound(tmp_path):
    frames = _noise((3, 40, 50))
    path = write_dicom(tmp_path / "n.dcm", frames, transfer_syntax="jpeg-ls", near_lossless_error=3)
    out = np.asarray(read_radiographs(path).frames).astype(int)
    err = np.abs(out - frames.astype(int))
    assert err.max() <= 3 and err.max() > 0
    assert pydicom.dcmread(path, stop_before_pixels=True).LossyImageCompression == "01"


def test_jpeg2000_lossy_and_jpeg_baseline_are_close(tmp_path):
    frames16 = _smooth((3, 64, 80))
    path = write_dicom(tmp_path / "j.dcm", frames16, transfer_syntax="jpeg2000")
    out = np.asarray(read_radiographs(path).frames)
    rel = np.sqrt(np.mean((out.astype(float) - frames16) ** 2)) / frames16.std()
    assert rel < 0.05
    frames8 = _smooth((3, 64, 80), np.uint8, 250)
    path = write_dicom(
        tmp_path / "b.dcm", frames8, transfer_syntax="jpeg-baseline", jpeg_quality=95
    )
    r = read_radiographs(path)
    assert r.geometry_hints.transfer_syntax == "JPEG Baseline (Process 1)"
    out8 = np.asarray(r.frames).astype(float)
    assert out8.dtype == float and np.mean(np.abs(out8 - frames8)) < 2.0


# ---------------------------------------------------------------- lazy frame access


def test_lazy_indexing_matches_numpy(tmp_path):
    frames = _noise((6, 9, 11))
    lazy = read_radiographs(write_dicom(tmp_path / "l.dcm", frames, transfer_syntax="rle")).frames
    assert len(lazy) == 6 and lazy.ndim == 3 and lazy.nbytes == frames.nbytes
    np.testing.assert_array_equal(lazy[2], frames[2])
    np.testing.assert_array_equal(lazy[-1], frames[-1])
    np.testing.assert_array_equal(lazy[np.int64(3)], frames[3])
    np.testing.assert_array_equal(lazy[1:5:2], frames[1:5:2])
    np.testing.assert_array_equal(lazy[::-1], frames[::-1])
    np.testing.assert_array_equal(lazy[[0, 5, 2]], frames[[0, 5, 2]])
    mask = np.array([True, False, False, True, False, True])
    np.testing.assert_array_equal(lazy[mask], frames[mask])
    np.testing.assert_array_equal(lazy[2, 3:7, 1], frames[2, 3:7, 1])
    np.testing.assert_array_equal(lazy[1:3, 0], frames[1:3, 0])
    np.testing.assert_array_equal(lazy[...], frames)
    assert lazy[4:2].shape == (0, 9, 11)
    np.testing.assert_array_equal(np.stack(list(lazy)), frames)
    as_float = np.asarray(lazy, dtype=np.float32)
    assert as_float.dtype == np.float32
    np.testing.assert_array_equal(as_float, frames.astype(np.float32))
    assert lazy.__array__(np.dtype(np.float64)).dtype == np.float64
    first = lazy[0]
    first[...] = 0  # returned arrays are independent copies
    np.testing.assert_array_equal(lazy[0], frames[0])
    with pytest.raises(IndexError, match="out of range"):
        lazy[6]
    with pytest.raises(IndexError, match="boolean frame mask"):
        lazy[np.ones(3, bool)]
    with pytest.raises(IndexError, match="can be indexed by an int"):
        lazy[1.5]
    with pytest.raises(IndexError, match="can be indexed by an int"):
        lazy[True]


def test_lazy_reads_touch_only_the_requested_frame(tmp_path, monkeypatch):
    frames = _noise((5, 6, 7))
    r = read_radiographs(
        write_dicom(tmp_path / "c.dcm", frames, transfer_syntax="jpeg-ls-lossless")
    )
    # Corrupt frame 3 on disk: frames before it still decode, frame 3 names the file.
    data = bytearray(Path(r.paths[0]).read_bytes())
    ds = pydicom.dcmread(r.paths[0])
    frag3 = pydicom.encaps.get_frame(ds.PixelData, 3, number_of_frames=5)
    start = data.find(frag3)
    data[start + 2 : start + 40] = b"\x00" * 38
    Path(r.paths[0]).write_bytes(bytes(data))
    np.testing.assert_array_equal(r.frames[4], frames[4])
    np.testing.assert_array_equal(r.frames[:3], frames[:3])
    with pytest.raises(RadiographReadError, match="frame 3 could not be decoded") as info:
        r.frames[3]
    assert info.value.path == os.fspath(r.paths[0])


@pytest.mark.parametrize("syntax", ["explicit", "rle", "jpeg-ls-lossless"])
def test_lazy_memory_cine_allocated_at_most_once(tmp_path, syntax):
    frames = _smooth((40, 128, 160))
    path = write_dicom(tmp_path / "m.dcm", frames, transfer_syntax=syntax)
    del frames
    r = read_radiographs(path)
    cine = r.frames.nbytes
    tracemalloc.start()
    try:
        for frame in r.frames:
            assert frame.shape == (128, 160)
        _, peak_iter = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        arr = np.asarray(r.frames)
        _, peak_array = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert arr.shape == (40, 128, 160)
    assert peak_iter < 0.25 * cine  # a few frames' worth, never the cine
    assert peak_array < 1.4 * cine  # the result once, plus a few frames of scratch


_ARRAY = np.arange(7 * 3 * 4, dtype=np.int32).reshape(7, 3, 4)
_LAZY = LazyFrames(7, (3, 4), np.int32, lambda i: _ARRAY[i].copy())
_IDX = st.integers(-7, 6)
_SLICE = st.builds(slice, st.none() | st.integers(-9, 9), st.none() | st.integers(-9, 9),
                   st.none() | st.integers(-3, 3).filter(lambda k: k != 0))
_KEY = st.one_of(
    _IDX,
    _SLICE,
    st.lists(_IDX, max_size=5).map(lambda k: np.array(k, dtype=np.int64)),
    st.lists(st.booleans(), min_size=7, max_size=7).map(np.array),
    st.tuples(_IDX | _SLICE, st.integers(-3, 2) | _SLICE),
    st.tuples(_IDX | _SLICE, _SLICE, st.integers(-4, 3)),
)


@settings(max_examples=150, deadline=None)
@given(_KEY)
def test_lazy_indexing_property(key):
    expected = _ARRAY[key]
    got = _LAZY[key]
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)


def test_blank_frames(tmp_path):
    frames = _noise((5, 8, 9), top=4000)
    frames[1] = 0
    frames[3] = 65535
    frames[4] = 17
    frames[4, 2, 2] = 18
    lazy = read_radiographs(write_dicom(tmp_path / "z.dcm", frames, transfer_syntax="rle")).frames
    np.testing.assert_array_equal(blank_frames(lazy), [False, True, False, True, False])
    np.testing.assert_array_equal(blank_frames(frames, min_range=2), [0, 1, 0, 1, 1])
    nan = np.ones((2, 3, 3))
    nan[0, 0, 0] = np.nan
    np.testing.assert_array_equal(blank_frames(nan + np.arange(9).reshape(3, 3)), [True, False])
    with pytest.raises(ValueError, match=r"\(T, H, W\)"):
        blank_frames(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="min_range"):
        blank_frames(frames, min_range=0)


def test_extended_offset_table_past_the_basic_table_limit(tmp_path, monkeypatch):
    monkeypatch.setattr(_dicom_write, "_MAX_BOT_BYTES", 100)  # as if the frames were > 4 GiB
    frames = _noise((3, 10, 12))
    path = write_dicom(tmp_path / "eot.dcm", frames, transfer_syntax="rle")
    ds = pydicom.dcmread(path)
    assert "ExtendedOffsetTable" in ds
    np.testing.assert_array_equal(ds.pixel_array, frames)
    np.testing.assert_array_equal(read_radiographs(path).frames[::-1], frames[::-1])


def test_write_dicom_accepts_jax_arrays(tmp_path):
    import jax.numpy as jnp

    frames = _noise((2, 5, 6))
    for syntax in ("explicit", "rle"):
        path = write_dicom(
            tmp_path / f"j_{syntax}.dcm", jnp.asarray(frames), transfer_syntax=syntax
        )
        np.testing.assert_array_equal(np.asarray(read_radiographs(path).frames), frames)


# ---------------------------------------------------------------- pixel conventions


def _rewrite(path, **changes):
    ds = pydicom.dcmread(path)
    for key, value in changes.items():
        setattr(ds, key, value)
    ds.save_as(path)
    return path


def test_monochrome1_is_inverted_by_default(tmp_path):
    frames = _noise((2, 5, 6), top=1023)
    path = write_dicom(tmp_path / "m1.dcm", frames, photometric="MONOCHROME1", bits_stored=10)
    r = read_radiographs(path)
    assert r.inverted and any("MONOCHROME1" in n for n in r.notes)
    np.testing.assert_array_equal(np.asarray(r.frames), 1023 - frames)
    kept = read_radiographs(path, invert=False)
    assert not kept.inverted
    np.testing.assert_array_equal(np.asarray(kept.frames), frames)
    m2 = read_radiographs(write_dicom(tmp_path / "m2.dcm", frames, bits_stored=10), invert=True)
    np.testing.assert_array_equal(np.asarray(m2.frames), 1023 - frames)


def test_rescale_slope_intercept(tmp_path):
    frames = _noise((2, 4, 5))
    tags = {"RescaleSlope": "0.5", "RescaleIntercept": "-100"}
    path = write_dicom(tmp_path / "r.dcm", frames, extra_tags=tags)
    r = read_radiographs(path)
    assert r.rescaled and r.frames.dtype == np.float32
    np.testing.assert_allclose(np.asarray(r.frames), frames * 0.5 - 100.0, rtol=1e-6)
    raw = read_radiographs(path, rescale=False)
    assert raw.frames.dtype == np.uint16 and not raw.rescaled
    tags = {"RescaleSlope": 1, "RescaleIntercept": 0}
    identity = write_dicom(tmp_path / "i.dcm", frames, extra_tags=tags)
    assert read_radiographs(identity).frames.dtype == np.uint16


def test_bits_stored_below_allocated_masks_high_bits(tmp_path):
    frames = _noise((2, 4, 5), top=4095)
    dirty = frames | np.uint16(0xA000)  # overlay bits above BitsStored
    path = write_dicom(tmp_path / "b.dcm", dirty)
    _rewrite(path, BitsStored=12, HighBit=11)
    np.testing.assert_array_equal(np.asarray(read_radiographs(path).frames), frames)


def test_signed_pixels(tmp_path):
    signed = np.random.default_rng(3).integers(-2000, 2000, (2, 32, 40)).astype(np.int16)
    path = write_dicom(tmp_path / "s.dcm", np.zeros((2, 32, 40), np.uint16), allow_blank=True)
    ds = pydicom.dcmread(path)
    ds.PixelRepresentation = 1
    ds.BitsStored, ds.HighBit = 12, 11
    ds.PixelData = signed.tobytes()
    ds.save_as(path)
    r = read_radiographs(path)
    assert r.frames.dtype == np.int16
    np.testing.assert_array_equal(np.asarray(r.frames), signed)
    # 12-bit two's complement with the unused high bits zero (-1 stored as 0x0FFF)
    ds.PixelData = (signed.view(np.uint16) & np.uint16(0x0FFF)).tobytes()
    ds.save_as(path)
    np.testing.assert_array_equal(np.asarray(read_radiographs(path).frames), signed)
    for syntax in ("rle", "jpeg-ls-lossless"):
        ds.compress(TRANSFER_SYNTAXES[syntax], signed, encoding_plugin="")
        ds.save_as(tmp_path / f"s_{syntax}.dcm")
        out = read_radiographs(tmp_path / f"s_{syntax}.dcm").frames
        np.testing.assert_array_equal(np.asarray(out), signed)
        ds = pydicom.dcmread(path)


def test_rgb_and_ybr_jpeg_frames_become_grey(tmp_path):
    rgb = np.stack([_smooth((2, 32, 40), np.uint8, 250)[k] for k in range(2)])
    colour = np.stack([rgb, np.roll(rgb, 5, axis=2), rgb // 2], axis=-1)  # (T, H, W, 3)
    fragments = []
    for frame in colour:
        buf = io.BytesIO()
        Image.fromarray(frame, "RGB").save(buf, format="JPEG", quality=95)
        fragments.append(buf.getvalue())
    path = write_dicom(tmp_path / "c.dcm", np.zeros((2, 32, 40), np.uint8), allow_blank=True)
    ds = pydicom.dcmread(path)
    ds.file_meta.TransferSyntaxUID = pydicom.uid.JPEGBaseline8Bit
    ds.SamplesPerPixel, ds.PlanarConfiguration = 3, 0
    ds.PhotometricInterpretation = "YBR_FULL_422"
    ds.PixelData = encapsulate(fragments)
    ds["PixelData"].VR = "OB"
    ds["PixelData"].is_undefined_length = True
    ds.save_as(path)
    r = read_radiographs(path)
    assert r.frames.dtype == np.uint8 and r.frames.shape == (2, 32, 40)
    assert any("grey" in n for n in r.notes)
    expected = colour.astype(float) @ np.array([0.299, 0.587, 0.114])
    assert np.mean(np.abs(np.asarray(r.frames) - expected)) < 2.5


# ---------------------------------------------------------------- files from pydicom's own test set


@pytest.mark.parametrize(
    "name",
    [
        "examples_ybr_color.dcm",  # 30-frame JPEG baseline YBR_FULL_422 (a real compressed cine)
        "SC_rgb_rle_2frame.dcm",
        "MR_small_RLE.dcm",
        "MR_small_jpeg_ls_lossless.dcm",
        "JPEG2000.dcm",
        "JPGExtended.dcm",
        "ExplVR_BigEnd.dcm",
        "image_dfl.dcm",
        "rtdose.dcm",
        "SC_ybr_full_422_uncompressed.dcm",
        "liver_1frame.dcm",
    ],
)
def test_pydicom_test_files_match_pydicom(name):
    path = _testfile(name)
    ds = pydicom.dcmread(path)
    expected = ds.pixel_array
    n = int(ds.get("NumberOfFrames", 1) or 1)
    if ds.SamplesPerPixel == 3:
        luma = np.float32([0.299, 0.587, 0.114])
        expected = np.clip(np.rint(expected.astype(np.float32) @ luma), 0, 255)
    if n == 1:
        expected = expected[None]
    r = read_radiographs(path)
    assert r.frames.shape == expected.shape
    np.testing.assert_allclose(np.asarray(r.frames, dtype=float), expected.astype(float), atol=1.0)


def test_real_compressed_cine_without_geometry_tags():
    # A real scanner's 30-frame JPEG baseline YBR_FULL_422 cine (shipped with pydicom): no
    # geometry tags at all, timing from FrameTime, colour converted to grey with a note.
    r = read_radiographs(_testfile("examples_ybr_color.dcm"))
    assert r.frames.shape == (30, 240, 320) and r.frames.dtype == np.uint8
    assert r.pixel_spacing_mm is None and r.geometry_hints.sid_mm is None
    assert r.geometry_hints.primary_angle_deg is None and r.geometry_hints.sod_mm is None
    assert r.times_source == "FrameTime" and r.times_s.shape == (30,)
    assert np.all(np.diff(r.times_s) > 0)
    assert any("YBR_FULL_422" in n for n in r.notes)
    with pytest.raises(ValueError, match="DistanceSourceToDetector"):
        r.nominal_geometry()


def test_image_intensifier_style_frames(tmp_path):
    # 8-bit frames, circular field, IntensifierSize but no pixel spacing (it depends on the
    # selected field): the hints report what is there and nothing else.
    v, u = np.mgrid[0:64, 0:64]
    field = (u - 31.5) ** 2 + (v - 31.5) ** 2 < 30**2
    frames = np.where(field, _noise((3, 64, 64), np.uint8, 200) + 40, 0).astype(np.uint8)
    path = write_dicom(tmp_path / "ii.dcm", frames, sid_mm=1000, transfer_syntax="jpeg-ls-lossless",
                       extra_tags={"IntensifierSize": "230"})
    r = read_radiographs(path)
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    assert r.geometry_hints.intensifier_size_mm == 230.0
    assert r.pixel_spacing_mm is None and r.geometry_hints.sid_mm == 1000
    assert not blank_frames(r.frames).any()


def test_jpeg_lossless_process14_if_shipped():
    path = None
    for name in ("JPEGLosslessP14SV1_1s_1f_8b.dcm", "SC_rgb_jpeg_lossless_gdcm.dcm", "JPEG-LL.dcm"):
        path = get_testdata_file(name, download=False)
        if path is not None:
            break
    if path is None:
        pytest.skip("the installed pydicom ships no JPEG Lossless (process 14) test file")
    ds = pydicom.dcmread(path)
    r = read_radiographs(path)
    assert r.frames.shape[-2:] == (ds.Rows, ds.Columns)


def _jpeg_lossless_sv1(image, precision):
    """Encode a 2-D unsigned image as JPEG lossless, process 14, first-order prediction
    (selection value 1), one Huffman table in which every category 0..16 has a 5-bit code
    (ITU-T T.81 Annex H)."""
    img = np.asarray(image, dtype=np.int64)
    rows, cols = img.shape
    pred = np.empty_like(img)
    pred[0, 0] = 1 << (precision - 1)
    pred[0, 1:] = img[0, :-1]
    pred[1:, 0] = img[:-1, 0]
    pred[1:, 1:] = img[1:, :-1]
    diff = (img - pred) % 65536
    diff = np.where(diff > 32768, diff - 65536, diff)
    bits = []
    for d in diff.ravel().tolist():
        ssss = 0 if d == 0 else int(abs(d)).bit_length()
        bits.append(format(ssss, "05b"))
        if 0 < ssss < 16:
            extra = d if d > 0 else d - 1
            bits.append(format(extra & ((1 << ssss) - 1), f"0{ssss}b"))
    stream = "".join(bits)
    stream += "1" * (-len(stream) % 8)
    data = bytearray()
    for k in range(0, len(stream), 8):
        byte = int(stream[k : k + 8], 2)
        data.append(byte)
        if byte == 0xFF:
            data.append(0x00)
    sof = struct.pack(">HBHHBBBB", 11, precision, rows, cols, 1, 1, 0x11, 0)
    dht = struct.pack(">HB", 2 + 1 + 16 + 17, 0x00) + bytes([0, 0, 0, 0, 17] + [0] * 11)
    dht += bytes(range(17))
    sos = struct.pack(">HBBBBBB", 8, 1, 1, 0x00, 1, 0, 0)
    head = b"\xff\xd8" + b"\xff\xc3" + sof + b"\xff\xc4" + dht + b"\xff\xda" + sos
    return head + bytes(data) + b"\xff\xd9"


@pytest.mark.parametrize("fragments,bot", [(1, False), (2, True), (2, False)])
def test_jpeg_lossless_process14_multiframe(tmp_path, fragments, bot):
    # No JPEG lossless encoder is installed, so the test writes the codestreams itself
    # (T.81 Annex H, above) and checks that pylibjpeg decodes them through the reader: one
    # fragment per frame, frames split over two fragments with and without a Basic Offset Table.
    frames = _noise((3, 24, 30), top=4095)
    frames[1, 4, :] = 4095
    path = write_dicom(tmp_path / "ll.dcm", np.zeros_like(frames), bits_stored=12, allow_blank=True)
    ds = pydicom.dcmread(path)
    ds.file_meta.TransferSyntaxUID = pydicom.uid.JPEGLosslessSV1
    codestreams = [_jpeg_lossless_sv1(f, 12) for f in frames]
    ds.PixelData = encapsulate(codestreams, fragments_per_frame=fragments, has_bot=bot)
    ds["PixelData"].VR = "OB"
    ds["PixelData"].is_undefined_length = True
    ds.save_as(path)
    r = read_radiographs(path)
    assert r.geometry_hints.transfer_syntax == pydicom.uid.JPEGLosslessSV1.name
    np.testing.assert_array_equal(r.frames[2], frames[2])
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    np.testing.assert_array_equal(pydicom.dcmread(path).pixel_array, frames)


def test_truncated_pydicom_file():
    with pytest.raises(RadiographReadError, match="MR_truncated.dcm: .*truncated"):
        read_radiographs(_testfile("MR_truncated.dcm"))


# ---------------------------------------------------------------- bad files


def test_truncated_native_and_compressed(tmp_path):
    for syntax in ("explicit", "rle"):
        path = write_dicom(tmp_path / f"{syntax}.dcm", _noise((3, 20, 20)), transfer_syntax=syntax)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) - 300])
        with pytest.raises(RadiographReadError, match=f"{syntax}.dcm: .*truncated"):
            read_radiographs(path)


def test_file_truncated_after_opening(tmp_path):
    frames = _noise((3, 20, 20))
    path = write_dicom(tmp_path / "late.dcm", frames)
    r = read_radiographs(path)
    path.write_bytes(path.read_bytes()[:-500])
    np.testing.assert_array_equal(r.frames[0], frames[0])
    with pytest.raises(RadiographReadError, match="late.dcm: file is truncated inside frame 2"):
        r.frames[2]


def test_not_dicom_and_not_image(tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("not an image at all\n" * 20)
    with pytest.raises(RadiographReadError, match="notes.txt: not a DICOM, PNG or TIFF"):
        read_radiographs(text)
    fake = tmp_path / "fake.dcm"
    fake.write_bytes(b"\x00" * 50)
    with pytest.raises(RadiographReadError, match="fake.dcm"):
        read_radiographs(fake)
    png = tmp_path / "broken.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 30)
    with pytest.raises(RadiographReadError, match="broken.png"):
        read_radiographs(png)
    with pytest.raises(FileNotFoundError, match="missing.dcm"):
        read_radiographs(tmp_path / "missing.dcm")


def test_dicom_without_pixel_data(tmp_path):
    path = write_dicom(tmp_path / "np.dcm", _noise((1, 4, 4)))
    ds = pydicom.dcmread(path)
    del ds.PixelData
    ds.save_as(path)
    with pytest.raises(RadiographReadError, match="np.dcm: DICOM file has no Pixel Data"):
        read_radiographs(path)
    assert issubclass(RadiographReadError, ValueError)


def test_unsupported_photometric_and_transfer_syntax(tmp_path):
    path = write_dicom(tmp_path / "p.dcm", _noise((1, 4, 4)))
    _rewrite(path, PhotometricInterpretation="PALETTE COLOR")
    with pytest.raises(RadiographReadError, match="p.dcm: PhotometricInterpretation PALETTE COLOR"):
        read_radiographs(path)
    path = write_dicom(tmp_path / "u.dcm", _noise((1, 4, 4)), transfer_syntax="rle")
    ds = pydicom.dcmread(path)
    ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.4.100"  # MPEG2: no decoder
    ds.save_as(path)
    with pytest.raises(RadiographReadError, match="u.dcm: .*(not supported|install)"):
        read_radiographs(path)


def test_missing_decoder_names_the_package(tmp_path, monkeypatch):
    from diffpose.io import _dicom

    class Unavailable:
        is_available = False
        missing_dependencies = ["pyjpegls - requires numpy and pyjpegls"]

    path = write_dicom(
        tmp_path / "ls.dcm", _smooth((1, 16, 16)), transfer_syntax="jpeg-ls-lossless"
    )
    monkeypatch.setattr(_dicom, "get_decoder", lambda uid: Unavailable())
    with pytest.raises(RadiographReadError, match="ls.dcm: cannot decode .*install.*pyjpegls"):
        read_radiographs(path)


def test_repr_summarises(tmp_path):
    path = write_dicom(tmp_path / "r.dcm", _noise((3, 4, 5)), pixel_spacing_mm=(0.2, 0.2),
                       frame_time_s=0.5, sid_mm=1000)
    text = repr(read_radiographs(path))
    assert "3 x 4 x 5 uint16" in text and "ImagerPixelSpacing" in text and "1 s" in text
    bare = read_radiographs(write_dicom(tmp_path / "b.dcm", _noise((1, 2, 2))))
    assert "no spacing" in repr(bare) and "no times" in repr(bare)
    text = read_radiographs(path).describe()
    assert "frames: 3 x 4 x 5 uint16" in text
    assert "du = 0.2 mm, dv = 0.2 mm (ImagerPixelSpacing)" in text
    assert "median step 500 ms (FrameTime)" in text
    assert "sid_mm: 1000.0" in text and "sod_mm: -" in text
    lines = bare.describe().splitlines()
    assert "pixel spacing: - (no ImagerPixelSpacing or PixelSpacing)" in lines
    assert "frame times: - (no FrameTimeVector, FrameTime or CineRate)" in lines


def test_write_dicom_rejects_bad_input(tmp_path):
    p = tmp_path / "x.dcm"
    with pytest.raises(TypeError, match="uint8 or uint16"):
        write_dicom(p, np.zeros((2, 4, 4), np.float32))
    with pytest.raises(TypeError, match="uint8 or uint16"):
        write_dicom(p, np.zeros((2, 4, 4), np.int16))
    with pytest.raises(ValueError, match=r"\(T, H, W\)"):
        write_dicom(p, np.zeros((4, 4), np.uint16))
    with pytest.raises(ValueError, match="non-empty"):
        write_dicom(p, np.zeros((0, 4, 4), np.uint16))
    with pytest.raises(ValueError, match="unknown transfer_syntax"):
        write_dicom(p, _noise((1, 4, 4)), transfer_syntax="mpeg")
    with pytest.raises(TypeError, match="8-bit"):
        write_dicom(p, _noise((1, 4, 4)), transfer_syntax="jpeg-baseline")
    with pytest.raises(ValueError, match="needs more than 10 bits"):
        write_dicom(p, np.full((1, 4, 4), 2000, np.uint16), bits_stored=10)
    with pytest.raises(ValueError, match="pixel_spacing_mm"):
        write_dicom(p, _noise((1, 4, 4)), pixel_spacing_mm=(0.2, -1))
    with pytest.raises(ValueError, match="strictly increasing"):
        write_dicom(p, _noise((3, 4, 4)), frame_time_s=[0, 0.1, 0.1])
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        write_dicom(p, _noise((3, 4, 4)), frame_time_s=[0, 0.1])
    with pytest.raises(ValueError, match="sid_mm"):
        write_dicom(p, _noise((1, 4, 4)), sid_mm=0)
    with pytest.raises(ValueError, match="must not exceed"):
        write_dicom(p, _noise((1, 4, 4)), sid_mm=900, sod_mm=1000)
    with pytest.raises(ValueError, match=r"primary_angle_deg must be in \[-180, 180\]"):
        write_dicom(p, _noise((1, 4, 4)), primary_angle_deg=200)
    with pytest.raises(ValueError, match="secondary_angle_deg must be in"):
        write_dicom(p, _noise((1, 4, 4)), secondary_angle_deg=-91)
    with pytest.raises(ValueError, match="must be finite"):
        write_dicom(p, _noise((1, 4, 4)), primary_angle_deg=float("nan"))
    with pytest.raises(ValueError, match="photometric"):
        write_dicom(p, _noise((1, 4, 4)), photometric="RGB")
    with pytest.raises(ValueError, match="not a DICOM keyword"):
        write_dicom(p, _noise((1, 4, 4)), extra_tags={"NoSuchTag": 1})
    with pytest.raises(ValueError, match="every frame is constant.*allow_blank=True"):
        write_dicom(p, np.ones((3, 4, 4), np.uint16))
    assert not p.exists()
    mixed = _noise((3, 4, 4))
    mixed[1] = 0  # one blank frame among real ones is data, not a mistake
    np.testing.assert_array_equal(np.asarray(read_radiographs(write_dicom(p, mixed)).frames), mixed)
    blank = write_dicom(tmp_path / "blank.dcm", np.zeros((2, 4, 4), np.uint8), allow_blank=True)
    assert blank_frames(read_radiographs(blank).frames).all()


def test_write_dicom_encoder_failure_is_explained(tmp_path):
    with pytest.raises(RuntimeError, match="encoding of frame 0 failed.*'rle'"):
        write_dicom(
            tmp_path / "x.dcm", _noise((2, 4, 4), top=65535), transfer_syntax="jpeg-ls-lossless"
        )
    assert not (tmp_path / "x.dcm").exists()


def test_write_dicom_from_lazy_frames(tmp_path):
    frames = _noise((4, 10, 12))
    src = read_radiographs(write_dicom(tmp_path / "a.dcm", frames, transfer_syntax="rle"))
    for syntax in ("explicit", "jpeg-ls-lossless"):
        out = write_dicom(tmp_path / f"b_{syntax}.dcm", src.frames, transfer_syntax=syntax)
        np.testing.assert_array_equal(np.asarray(read_radiographs(out).frames), frames)


def test_bare_dataset_without_preamble_or_file_meta(tmp_path):
    frames = _noise((2, 6, 7))
    full = write_dicom(tmp_path / "full.dcm", frames, sid_mm=900, transfer_syntax="implicit")
    data = full.read_bytes()
    group_length = int(pydicom.dcmread(full).file_meta.FileMetaInformationGroupLength)
    bare = tmp_path / "bare"  # no suffix, no preamble, no 'DICM', no file meta
    bare.write_bytes(data[132 + 12 + group_length :])
    r = read_radiographs(bare)
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    assert r.geometry_hints.sid_mm == 900
    assert r.geometry_hints.transfer_syntax == "Implicit VR Little Endian"


def test_nominal_geometry_from_tags(tmp_path):
    r = read_radiographs(
        write_dicom(
            tmp_path / "g.dcm", _noise((1, 30, 40)), pixel_spacing_mm=(0.2, 0.25), sid_mm=1000
        )
    )
    geom = r.nominal_geometry()
    assert geom.shape == (30, 40)
    np.testing.assert_allclose(geom.pixel_spacing_mm, [0.2, 0.25])
    assert float(geom.sid_mm) == pytest.approx(1000.0)
    np.testing.assert_allclose(geom.principal_point_px, [19.5, 14.5])
    bare = read_radiographs(write_dicom(tmp_path / "n.dcm", _noise((1, 3, 4)), sid_mm=1000))
    with pytest.raises(ValueError, match="n.dcm: no nominal geometry.*pixel_spacing_mm"):
        bare.nominal_geometry()


# ---------------------------------------------------------------- series and image stacks


def test_dicom_series_sorted_by_instance_number(tmp_path):
    frames = _noise((4, 6, 7))
    order = [2, 0, 3, 1]
    for name, k in zip("abcd", order):
        write_dicom(tmp_path / f"{name}.dcm", frames[k : k + 1], pixel_spacing_mm=(0.15, 0.15),
                    sid_mm=1000, extra_tags={"InstanceNumber": k + 1})
    (tmp_path / "readme.txt").write_text("ignored")
    ds = pydicom.dcmread(tmp_path / "a.dcm")
    del ds.PixelData
    ds.save_as(tmp_path / "DICOMDIR")  # a media index in the folder is not a frame
    ds.save_as(tmp_path / "report.dcm")  # a non-image object in the series folder
    r = read_radiographs(tmp_path)
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    assert [os.path.basename(p) for p in r.paths] == ["b.dcm", "d.dcm", "a.dcm", "c.dcm"]
    assert any("skipped 1 DICOM file(s) without Pixel Data: report.dcm" in n for n in r.notes)
    assert any("4 different SeriesInstanceUIDs" in n for n in r.notes)
    assert r.geometry_hints.sid_mm == 1000 and r.pixel_spacing_mm == (0.15, 0.15)
    assert r.times_s is None


def test_dicom_series_without_instance_numbers_sorted_by_time_then_name(tmp_path):
    frames = _noise((3, 4, 5))
    write_dicom(tmp_path / "z.dcm", frames[0:1], extra_tags={"AcquisitionTime": "101500.10"})
    write_dicom(tmp_path / "a.dcm", frames[1:2], extra_tags={"AcquisitionTime": "101500.20"})
    write_dicom(tmp_path / "m.dcm", frames[2:3], extra_tags={"AcquisitionTime": "101500.30"})
    for p in tmp_path.glob("*.dcm"):
        _rewrite(p, InstanceNumber=None)
    r = read_radiographs(tmp_path)
    np.testing.assert_array_equal(np.asarray(r.frames), frames)


def test_dicom_series_of_multiframe_files_and_no_pixels(tmp_path):
    frames = _noise((5, 4, 6))
    write_dicom(tmp_path / "run2.dcm", frames[3:], extra_tags={"InstanceNumber": 2})
    write_dicom(tmp_path / "run1.dcm", frames[:3], extra_tags={"InstanceNumber": 1})
    r = read_radiographs(tmp_path)
    assert r.frames.shape == (5, 4, 6)
    np.testing.assert_array_equal(r.frames[2:4], frames[2:4])
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    empty = tmp_path / "empty"
    empty.mkdir()
    for name in ("a.dcm", "b.dcm"):
        ds = pydicom.dcmread(tmp_path / "run1.dcm")
        del ds.PixelData
        ds.save_as(empty / name)
    with pytest.raises(RadiographReadError, match="none of the 2 DICOM files holds pixels"):
        read_radiographs(empty)


def test_dicom_series_with_mismatched_shape(tmp_path):
    write_dicom(tmp_path / "a.dcm", _noise((1, 6, 7)), extra_tags={"InstanceNumber": 1})
    write_dicom(tmp_path / "b.dcm", _noise((1, 6, 8)), extra_tags={"InstanceNumber": 2})
    with pytest.raises(RadiographReadError, match="b.dcm: frames of 6 x 8"):
        read_radiographs(tmp_path)


@pytest.mark.parametrize("dtype,top", [(np.uint8, 255), (np.uint16, 65535)])
def test_png_stack_round_trip_natural_order(tmp_path, dtype, top):
    frames = _noise((12, 9, 10), dtype, top)
    paths = write_png_stack(tmp_path / "png", frames)
    assert len(paths) == 12
    # Rename without zero padding: natural sort must still give frame order.
    for i, p in enumerate(paths):
        p.rename(p.with_name(f"img{i}.png"))
    r = read_radiographs(tmp_path / "png")
    assert r.frames.dtype == dtype
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    assert r.pixel_spacing_mm is None and r.times_s is None
    assert r.geometry_hints == GeometryHints()
    g = read_radiographs(os.path.join(tmp_path, "png", "img1*.png"))
    np.testing.assert_array_equal(np.asarray(g.frames), frames[[1, 10, 11]])
    inv = read_radiographs(tmp_path / "png", invert=True)
    np.testing.assert_array_equal(inv.frames[3], top - frames[3])


def test_multipage_tiff_and_colour_png(tmp_path):
    frames = _noise((5, 8, 9))
    images = [Image.fromarray(f) for f in frames]
    path = tmp_path / "cine.tif"
    images[0].save(path, save_all=True, append_images=images[1:])
    r = read_radiographs(path)
    assert r.frames.shape == (5, 8, 9) and r.frames.dtype == np.uint16
    np.testing.assert_array_equal(np.asarray(r.frames), frames)
    np.testing.assert_array_equal(r.frames[-2], frames[-2])
    np.testing.assert_array_equal(np.stack(list(r.frames)), frames)  # sequential reader
    np.testing.assert_array_equal(np.asarray(r.frames, dtype=np.float32), frames)
    inv = read_radiographs(path, invert=True)
    np.testing.assert_array_equal(np.stack(list(inv.frames)), 65535 - frames)
    np.testing.assert_array_equal(inv.frames[1:3], 65535 - frames[1:3])
    odd = [Image.fromarray(f) for f in frames[:2]] + [Image.fromarray(frames[2, :, :8])]
    odd[0].save(tmp_path / "odd.tif", save_all=True, append_images=odd[1:])
    with pytest.raises(RadiographReadError, match="odd.tif: page 2 is 8 x 8"):
        read_radiographs(tmp_path / "odd.tif")
    rgb = np.random.default_rng(1).integers(0, 256, (8, 9, 3)).astype(np.uint8)
    Image.fromarray(rgb, "RGB").save(tmp_path / "c.png")
    c = read_radiographs(tmp_path / "c.png")
    expected = np.rint(rgb.astype(np.float32) @ np.float32([0.299, 0.587, 0.114]))
    np.testing.assert_array_equal(c.frames[0], expected.astype(np.uint8))
    assert any("grey" in n for n in c.notes)


def test_stack_errors(tmp_path):
    d = tmp_path / "mixed"
    write_png_stack(d, _noise((2, 6, 7), np.uint8, 255))
    Image.fromarray(_noise((1, 6, 8), np.uint8, 255)[0]).save(d / "frame_00002.png")
    with pytest.raises(RadiographReadError, match="frame_00002.png: image is 6 x 8"):
        read_radiographs(d)
    Image.fromarray(_noise((1, 6, 7), np.uint16)[0]).save(d / "frame_00002.png")
    with pytest.raises(RadiographReadError, match="frame_00002.png"):
        read_radiographs(d)
    e = tmp_path / "both"
    write_png_stack(e, _noise((1, 6, 7), np.uint8, 255))
    write_dicom(e / "x.dcm", _noise((1, 6, 7)))
    with pytest.raises(RadiographReadError, match="mixes DICOM"):
        read_radiographs(e)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(RadiographReadError, match="empty: folder holds no files"):
        read_radiographs(empty)
    with pytest.raises(FileNotFoundError, match="matches no files"):
        read_radiographs(tmp_path / "nothing*.png")
    with pytest.raises(TypeError, match="uint8 or uint16"):
        write_png_stack(tmp_path / "f", np.zeros((1, 3, 3), np.float32))
    with pytest.raises(ValueError, match="needs at least one file"):
        read_image_stack([])


def test_truncated_png_in_a_stack(tmp_path):
    frames = _noise((3, 40, 50), np.uint16, 65535)
    paths = write_png_stack(tmp_path / "s", frames)
    paths[1].write_bytes(paths[1].read_bytes()[:200])
    r = read_radiographs(tmp_path / "s")  # headers are intact: the stack opens
    np.testing.assert_array_equal(r.frames[2], frames[2])
    with pytest.raises(RadiographReadError, match="frame_00001.png: image could not be decoded"):
        r.frames[1]
    with pytest.raises(RadiographReadError, match="frame_00001.png: image could not be decoded"):
        list(r.frames)


def test_bilevel_and_palette_images(tmp_path):
    bits = np.random.default_rng(2).integers(0, 2, (6, 7)).astype(bool)
    Image.fromarray(bits).save(tmp_path / "b.png")
    r = read_radiographs(tmp_path / "b.png")
    np.testing.assert_array_equal(r.frames[0], bits.astype(np.uint8) * 255)
    assert r.frames[0].flags.writeable
    grey = _noise((1, 6, 7), np.uint8, 255)[0]
    Image.fromarray(grey).convert("P").save(tmp_path / "p.png")
    p = read_radiographs(tmp_path / "p.png").frames[0]
    assert p.dtype == np.uint8 and np.abs(p.astype(int) - grey).max() <= 8


def test_natural_key():
    names = ["f10.png", "f2.png", "F1.png", "f2b.png"]
    assert sorted(names, key=natural_key) == ["F1.png", "f2.png", "f2b.png", "f10.png"]
