"""MayaCam 2.0 camera files and OpenCV K, R, t <-> XrayGeometry."""

import numpy as np
import pytest

import diffpose as dp
from diffpose.calibrate import (
    geometry_from_camera_matrix,
    geometry_to_camera_matrix,
    geometry_to_dlt,
    read_mayacam,
    read_mayacam_parts,
    write_mayacam,
)

SHAPE = (768, 1024)


def tilted(seed=0, spacing=(0.2, 0.2), mirror=False):
    rng = np.random.default_rng(seed)
    rot = np.asarray(dp.Pose.from_rotvec(rng.normal(0, 0.4, 3), np.zeros(3)).rotation_matrix())
    u, v, n = rot[:, 0], rot[:, 1], rot[:, 2]
    if mirror:
        v = -v
    source = rng.uniform(-50, 50, 3) - 700.0 * n
    pp = rng.uniform([300, 250], [700, 500])
    origin = source + rng.uniform(900, 1200) * n - pp[0] * spacing[0] * u - pp[1] * spacing[1] * v
    return dp.XrayGeometry(source, origin, u, v, np.asarray(spacing, float), SHAPE)


def points(k=200, seed=1):
    return np.random.default_rng(seed).uniform([-60, -60, -150], [60, 60, 60], (k, 3))


def opencv_project(k, r, t, x):
    """OpenCV's pinhole, written out: pixel = K (R X + t) / z."""
    c = x @ r.T + t
    p = c @ k.T
    return p[:, :2] / p[:, 2:3]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_round_trip_tilted(tmp_path, seed):
    g = tilted(seed)
    path = tmp_path / "cam.txt"
    write_mayacam(path, g)
    back = read_mayacam(path, pixel_spacing_mm=0.2)
    x = points()
    np.testing.assert_allclose(dp.project(back, x), dp.project(g, x), rtol=0, atol=1e-9)
    assert back.shape == SHAPE
    for name in ("source_mm", "detector_origin_mm", "detector_u", "detector_v",
                 "pixel_spacing_mm"):
        np.testing.assert_allclose(getattr(back, name), getattr(g, name), rtol=0, atol=1e-9)


def test_round_trip_default_virtual_pixels(tmp_path):
    g = tilted(4)
    path = tmp_path / "cam.txt"
    write_mayacam(path, g)
    back = read_mayacam(path)
    x = points()
    np.testing.assert_allclose(dp.project(back, x), dp.project(g, x), rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.pixel_spacing_mm, [1.0, 1.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(back.sid_mm, g.sid_mm / 0.2, rtol=1e-12)  # fx in pixels
    np.testing.assert_allclose(back.source_mm, g.source_mm, rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.detector_normal, g.detector_normal, rtol=0, atol=1e-12)


def test_rectangular_pixels(tmp_path):
    g = tilted(5, spacing=(0.2, 0.25))
    k, _, _ = geometry_to_camera_matrix(g)
    assert k[0, 0] / k[1, 1] == pytest.approx(1.25)
    path = tmp_path / "cam.txt"
    write_mayacam(path, g)
    x = points()
    for spacing in (0.2, (0.2, 0.25)):
        back = read_mayacam(path, pixel_spacing_mm=spacing)
        np.testing.assert_allclose(back.pixel_spacing_mm, [0.2, 0.25], rtol=1e-12)
        np.testing.assert_allclose(back.sid_mm, g.sid_mm, rtol=1e-12)
        np.testing.assert_allclose(dp.project(back, x), dp.project(g, x), rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match=r"implies dv = du fx/fy = 0\.25"):
        read_mayacam(path, pixel_spacing_mm=(0.2, 0.2))


def test_mirrored_readout(tmp_path):
    g = tilted(6, mirror=True)
    k, r, t = geometry_to_camera_matrix(g)
    assert k[1, 1] < 0 and np.linalg.det(r) == pytest.approx(1.0)
    path = tmp_path / "cam.txt"
    write_mayacam(path, g)
    back = read_mayacam(path, pixel_spacing_mm=0.2)
    x = points()
    np.testing.assert_allclose(dp.project(back, x), dp.project(g, x), rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.detector_v, g.detector_v, rtol=0, atol=1e-12)


def test_camera_matrix_matches_opencv_model_and_dlt():
    g = tilted(7, spacing=(0.15, 0.16))
    k, r, t = geometry_to_camera_matrix(g)
    x = points()
    np.testing.assert_allclose(opencv_project(k, r, t, x), dp.project(g, x), rtol=0, atol=1e-9)
    p = k @ np.column_stack([r, t])
    np.testing.assert_allclose((p / p[2, 3]).ravel()[:11], geometry_to_dlt(g), rtol=1e-10,
                               atol=1e-14)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(-r.T @ t, g.source_mm, atol=1e-9)


SAMPLE = """image size\r
1024,768\r
\r
camera matrix\r
5000.000000000000,0.000000000000,520.250000000000\r
0.000000000000,5010.000000000000,370.750000000000\r
0.000000000000,0.000000000000,1.000000000000\r
\r
rotation\r
1.000000000000,0.000000000000,0.000000000000\r
0.000000000000,0.000000000000,-1.000000000000\r
0.000000000000,1.000000000000,0.000000000000\r
\r
translation\r
10.000000000000\r
-20.000000000000\r
800.000000000000\r
\r
undistortion\r
0,0,0,0,0,0,0,0\r
"""


def test_hand_written_sample(tmp_path):
    path = tmp_path / "Cam1_MayaCam.txt"
    path.write_bytes(SAMPLE.encode())
    parts = read_mayacam_parts(path)
    assert parts["image_size"] == (1024, 768)
    assert parts["distortion"].shape == (8,)
    g = read_mayacam(path, pixel_spacing_mm=0.2)
    assert g.shape == (768, 1024)  # (rows, cols) from "width,height"
    # R maps world x -> cam x, world z -> cam y, world -y -> cam z: the camera looks along +y.
    np.testing.assert_allclose(g.detector_u, [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(g.detector_v, [0, 0, -1], atol=1e-15)
    np.testing.assert_allclose(g.detector_normal, [0, 1, 0], atol=1e-15)
    # source = -R^T t, R^T t = (10, 800, 20)
    np.testing.assert_allclose(g.source_mm, [-10.0, -800.0, -20.0], atol=1e-12)
    np.testing.assert_allclose(g.principal_point_px, [520.25, 370.75], atol=1e-9)
    np.testing.assert_allclose(g.sid_mm, 1000.0, rtol=1e-12)  # fx * du
    np.testing.assert_allclose(g.pixel_spacing_mm, [0.2, 0.2 * 5000 / 5010], rtol=1e-12)
    # By hand: X = (30, 200, -40) -> R X + t = (40, 20, 1000) -> (520.25 + 200, 370.75 + 100.2).
    np.testing.assert_allclose(dp.project(g, np.array([30.0, 200.0, -40.0])),
                               [720.25, 470.95], atol=1e-9)


def test_from_camera_matrix_rejects_bad_input():
    k = np.array([[5000.0, 0, 500], [0, 5000, 400], [0, 0, 1]])
    r, t = np.eye(3), np.array([0, 0, 700.0])
    g = geometry_from_camera_matrix(k, r, t, SHAPE, 0.2)
    assert float(g.sid_mm) == pytest.approx(1000.0)
    with pytest.raises(ValueError, match="skew"):
        geometry_from_camera_matrix(k + np.array([[0, 1.0, 0], [0, 0, 0], [0, 0, 0]]), r, t,
                                    SHAPE)
    assert geometry_from_camera_matrix(k * 2.0, r, t, SHAPE).sid_mm == pytest.approx(5000.0)
    with pytest.raises(ValueError, match="last row"):
        geometry_from_camera_matrix(k + np.array([[0, 0, 0], [0, 0, 0], [1e-3, 0, 0]]), r, t,
                                    SHAPE)
    with pytest.raises(ValueError, match="pixel_spacing_mm"):
        geometry_from_camera_matrix(k, r, t, SHAPE, -1.0)


def _sample_with(old, new):
    assert old in SAMPLE
    return SAMPLE.replace(old, new)


@pytest.mark.parametrize("text, message", [
    (_sample_with("rotation\r\n", "rotatoin\r\n"), "unexpected text 'rotatoin'"),
    (SAMPLE.split("translation")[0], "missing section\\(s\\) 'translation'"),
    (_sample_with("\n10.000000000000", "\nten"), "unexpected text 'ten'"),
    (_sample_with("5000.000000000000,0.0", "5000.0x,0.0"), "line 5 .*'5000.0x' is not a number"),
    (_sample_with("0.000000000000,0.000000000000,-1.000000000000\r\n",
                  "0.000000000000,-1.000000000000\r\n"),
     "'rotation' must be 3 lines of 3"),
    (_sample_with("-20.000000000000\r\n", ""), "'translation' must hold 3 numbers; got 2"),
    (_sample_with("1024,768", "1024"), "'image size' must hold 2 numbers"),
    (_sample_with("1024,768", "1024.5,768"), "two positive integers"),
    (_sample_with("0.000000000000,1.000000000000,0.000000000000\r\n",
                  "0.000000000000,1.100000000000,0.000000000000\r\n"), "not a proper rotation"),
    (_sample_with("0.000000000000,1.000000000000,0.000000000000\r\n",
                  "0.000000000000,-1.000000000000,0.000000000000\r\n"), "det R = -1"),
    (_sample_with("5000.000000000000,0.000000000000", "5000.000000000000,2.000000000000"),
     "skew K\\[0,1\\] = 2"),
    (_sample_with("0,0,0,0,0,0,0,0", "-0.1,0,0,0,0,0,0,0"), "'undistortion' coefficients"),
    (_sample_with("0,0,0,0,0,0,0,0", "0,0,0"), "'undistortion' must hold 4 or 5 or 8"),
    (_sample_with("translation", "rotation"), "section 'rotation' appears twice"),
    (_sample_with("\n10.000000000000", "\nnan"), "unexpected text 'nan'"),
    ("1,2\r\n" + SAMPLE, "line 1: numbers before the first section"),
    ("", "missing section"),
])
def test_malformed_files(tmp_path, text, message):
    path = tmp_path / "bad_cam.txt"
    path.write_bytes(text.encode())
    with pytest.raises(ValueError, match=message) as info:
        read_mayacam(path)
    assert str(path) in str(info.value)


def test_distortion_can_be_ignored(tmp_path):
    path = tmp_path / "cam.txt"
    path.write_text(_sample_with("0,0,0,0,0,0,0,0", "-0.1,0.01,0,0,0,0,0,0"))
    g = read_mayacam(path, 0.2, ignore_distortion=True)
    np.testing.assert_allclose(g.principal_point_px, [520.25, 370.75], atol=1e-9)


def test_binary_file_and_missing_file(tmp_path):
    path = tmp_path / "cam.txt"
    path.write_bytes(b"\xff\xfe\x00\x81\x00")
    with pytest.raises(ValueError, match="not a text file"):
        read_mayacam(path)
    with pytest.raises(OSError):
        read_mayacam(tmp_path / "missing.txt")


def test_written_layout_is_line_based(tmp_path):
    """Autoscoper reads by line number: sizes on line 2, K on 5-7, R on 10-12, t on 15-17."""
    path = tmp_path / "cam.txt"
    write_mayacam(path, tilted(8))
    lines = path.read_text().splitlines()
    assert lines[0] == "image size" and lines[1] == "1024,768"
    assert lines[3] == "camera matrix" and lines[8] == "rotation" and lines[13] == "translation"
    assert [len(lines[i].split(",")) for i in (4, 5, 6, 9, 10, 11, 14, 15, 16)] == \
        [3] * 6 + [1] * 3
    assert lines[2] == lines[7] == lines[12] == "" and len(lines) == 17


# --- units, undistortion, MayaCam 1 ------------------------------------------------------------
@pytest.mark.parametrize("units, factor", [("cm", 10.0), ("m", 1000.0), ("MM", 1.0)])
def test_units_world_scale(tmp_path, units, factor):
    """A camera written in cm and read with units="cm" projects mm points as the original."""
    g = tilted(9)
    path = tmp_path / "cam.txt"
    write_mayacam(path, g, units=units)
    t_file = np.array([float(x) for x in path.read_text().splitlines()[14:17]])
    _, _, t = geometry_to_camera_matrix(g)
    np.testing.assert_allclose(t_file * factor, t, rtol=1e-14)
    back = read_mayacam(path, 0.2, units=units)
    x = points()
    np.testing.assert_allclose(dp.project(back, x), dp.project(g, x), rtol=0, atol=1e-9)
    np.testing.assert_allclose(back.source_mm, g.source_mm, atol=1e-9)
    # Read as mm instead, the same file is a camera `factor` times smaller.
    small = read_mayacam(path, 0.2)
    np.testing.assert_allclose(dp.project(small, x / factor), dp.project(g, x), atol=1e-9)


def test_unknown_units(tmp_path):
    path = tmp_path / "cam.txt"
    write_mayacam(path, tilted(1))
    with pytest.raises(ValueError, match="units must be one of 'mm', 'cm', 'm'"):
        read_mayacam(path, units="inch")
    with pytest.raises(ValueError, match="units must be one of"):
        write_mayacam(tmp_path / "b.txt", tilted(1), units="ft")
    assert not (tmp_path / "b.txt").exists()


def test_undistortion_section_to_brown_conrady(tmp_path):
    import cv2

    from diffpose.calibrate import BrownConradyPixels

    g = tilted(10)
    bc = dp.BrownConrady(k1=-0.2, k2=0.05, k3=-0.01, p1=1e-3, p2=-2e-3)
    path = tmp_path / "cam.txt"
    write_mayacam(path, g, distortion=bc)
    lines = path.read_text().splitlines()
    assert lines[18] == "undistortion" and len(lines) == 27  # 8 values, one per line
    back, dist = read_mayacam(path, 0.2, return_distortion=True)
    np.testing.assert_allclose(dist.to_opencv(), bc.to_opencv(), rtol=0, atol=1e-15)
    # Pixel model == OpenCV's projectPoints with the file's K and coefficients.
    k, r, t = geometry_to_camera_matrix(back)
    x = points(50)
    pix = BrownConradyPixels(dist, k)
    ideal = np.asarray(dp.project(back, x))
    cv, _ = cv2.projectPoints(x, cv2.Rodrigues(r)[0], t, k, np.asarray(
        [float(v) for v in lines[19:27]]))
    np.testing.assert_allclose(np.asarray(pix.distort(ideal)), cv[:, 0], atol=1e-7)
    np.testing.assert_allclose(np.asarray(pix.undistort(pix.distort(ideal))), ideal, atol=1e-7)
    with pytest.raises(ValueError, match="return_distortion=True"):
        read_mayacam(path, 0.2)
    # No section, or all zeros: None.
    write_mayacam(path, g)
    assert read_mayacam(path, return_distortion=True)[1] is None
    path.write_text(_sample_with("0,0,0,0,0,0,0,0", "-0.1,0.01,0,0,0,0.3,0,0"))
    with pytest.raises(ValueError, match=r"cam\.txt: 'undistortion': .*k4-k6"):
        read_mayacam(path, return_distortion=True)


@pytest.mark.parametrize("kind", ["numpy", "jax", "readonly"])
def test_brown_conrady_pixels_array_inputs(kind):
    import jax.numpy as jnp

    from diffpose.calibrate import BrownConradyPixels

    k = np.array([[1000.0, 0, 500], [0, 1010.0, 380], [0, 0, 1]])
    px = np.random.default_rng(0).uniform(100, 900, (20, 2))
    conv = {"numpy": np.array, "jax": jnp.asarray}.get(kind)
    if conv is None:
        def conv(a):
            a = np.array(a)
            a.setflags(write=False)
            return a
    model = BrownConradyPixels(dp.BrownConrady(k1=-0.1, p2=1e-3), conv(k))
    d = np.asarray(model.distort(conv(px)))
    np.testing.assert_allclose(np.asarray(model.undistort(d)), px, atol=1e-8)
    with pytest.raises(TypeError, match="model must be a BrownConrady"):
        BrownConradyPixels(k, k)


def _mayacam1_text(g: dp.XrayGeometry) -> str:
    """A MayaCam 1.0 file for `g`, written from Autoscoper's camera model (test-only writer):
    camera frame x right, y up, looking along -z, world-from-camera Rz Ry Rx (degrees)."""
    k, r, t = geometry_to_camera_matrix(g)
    assert np.isclose(k[0, 0], k[1, 1])  # MayaCam 1 has one focal length
    r_as = (np.diag([1.0, -1.0, -1.0]) @ r).T  # columns: camera x, y, z in world
    ry = np.degrees(np.arcsin(-r_as[2, 0]))
    rz = np.degrees(np.arctan2(r_as[1, 0], r_as[0, 0]))
    rx = np.degrees(np.arctan2(r_as[2, 1], r_as[2, 2]))
    pos = -r.T @ t
    h, w = g.shape
    rows = [pos, [rx, ry, rz], [0.0, 0.0, -1.0], [k[0, 2] + 1, h - k[1, 2], -k[0, 0]],
            [0.2, w, h]]
    return "".join(",".join(repr(float(v)) for v in row) + "\n" for row in rows)


def test_mayacam1_matches_autoscoper_model(tmp_path):
    g = tilted(11)
    path = tmp_path / "Cam1_MayaCam.csv"
    path.write_text(_mayacam1_text(g))
    back = read_mayacam(path, 0.2)
    x = points()
    np.testing.assert_allclose(dp.project(back, x), dp.project(g, x), rtol=0, atol=1e-8)
    assert back.shape == g.shape
    cm = read_mayacam(path, 0.2, units="cm")
    np.testing.assert_allclose(dp.project(cm, 10 * x), dp.project(g, x), atol=1e-8)


def test_mayacam1_hand_example(tmp_path):
    """Camera at (0, 0, 1000) with no rotation looks down -z at the origin; f = 2000 px."""
    path = tmp_path / "c_MayaCam.csv"
    path.write_text("0,0,1000\n0,0,0\n0,0,-1\n512.5,384.5,-2000\n0.2,1024,768\n")
    g = read_mayacam(path, 0.2)
    np.testing.assert_allclose(g.source_mm, [0, 0, 1000], atol=1e-12)
    # World +y is image-up (y-up camera): a point at y = +10 mm lands above the centre.
    px = np.asarray(dp.project(g, np.array([[0.0, 0.0, 0.0], [0.0, 10.0, 0.0],
                                            [10.0, 0.0, 0.0]])))
    np.testing.assert_allclose(px[0], [511.5, 768 - 384.5], atol=1e-9)
    np.testing.assert_allclose(px[1] - px[0], [0.0, -20.0], atol=1e-9)
    np.testing.assert_allclose(px[2] - px[0], [20.0, 0.0], atol=1e-9)
    path.write_text("0,0,1000\n0,0,0\n0,0,-1\n512.5,384.5,0\n0.2,1024,768\n")
    with pytest.raises(ValueError, match="line 4, column 3: the principal distance z is 0"):
        read_mayacam(path)
    path.write_text("0,0,1000\n0,0,0\n0,0,-1\n512.5,384.5,-2000\n")
    with pytest.raises(ValueError, match=r"5 lines of 3 comma-separated numbers; found 4"):
        read_mayacam(path)
