"""The small CSV formats of the tracking pipeline (`io/_tables.py`): bodies, first-frame
clicks and per-frame track results written and read back; bad files rejected with the file,
line and column named."""

import csv

import numpy as np
import pytest
from conftest import random_frames

import diffpose as dp
from diffpose.images import Track, TrackStatus
from diffpose.io import _tables, read_csv_rows


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_body_round_trip_per_bead_radii(tmp_path, body):
    radii = np.linspace(0.4, 0.8, body.num_markers)
    src = dp.RigidBody(body.markers_mm, radii, name="cloud")
    path = tmp_path / "femur.csv"
    assert _tables.write_body_csv(path, src) == str(path)
    back = _tables.read_body_csv(path)
    assert back.name == "femur"  # the file's stem unless a name is given
    np.testing.assert_allclose(back.markers_mm, src.markers_mm, atol=5e-7)  # 6 decimals
    np.testing.assert_allclose(back.radius_mm, radii, atol=5e-7)
    assert _tables.read_body_csv(path, name="tibia").name == "tibia"
    np.testing.assert_allclose(_tables.read_body_csv(path, radius_mm=1.0).radius_mm, 1.0)
    assert not list(tmp_path.glob("*.tmp*"))  # no staging file left behind


def test_body_variants_header_case_comments_bom_no_header(tmp_path, body):
    m = np.asarray(body.markers_mm)
    text = "\ufeff# beads of the phantom\n\n  X , y,Z  ,label\n" + "".join(
        f"{a:.6f}, {b:.6f} ,{c:.6f},bead{i}\n" for i, (a, b, c) in enumerate(m))
    back = _tables.read_body_csv(_write(tmp_path / "a.csv", text))
    np.testing.assert_allclose(back.markers_mm, m, atol=5e-7)
    np.testing.assert_allclose(back.radius_mm, 0.5)  # the default: 1 mm beads
    plain = "".join(f"{a},{b},{c},0.25\n" for a, b, c in m)
    back = _tables.read_body_csv(_write(tmp_path / "b.csv", plain))
    np.testing.assert_allclose(back.markers_mm, m)
    np.testing.assert_allclose(back.radius_mm, 0.25)
    pts, radii = _tables.read_markers_csv(tmp_path / "b.csv")
    assert pts.shape == (body.num_markers, 3) and pts.dtype == np.float64
    np.testing.assert_allclose(radii, 0.25)


@pytest.mark.parametrize("text, message", [
    ("x_mm,y_mm,z_mm\n1,2,3\n4,5,6\n7,8,9\n1,2,x\n", r"line 5: z_mm = 'x' is not a number"),
    ("x_mm,y_mm,z_mm\n1,2,3\n# a comment\n\n4,5,nan\n7,8,9\n1,0,0\n",
     r"line 5: z_mm = 'nan' must be finite"),
    ("x_mm,y_mm,z_mm\n1,2,3\n4,1e999,6\n7,8,9\n1,0,0\n", r"line 3: y_mm = '1e999' must be"),
    ("x_mm,y_mm\n1,2\n", r"line 1: no column z_mm"),
    ("x_mm,y_mm,z_mm\n1,2,3\n4,5\n", r"line 3: expected at least 3 columns"),
    ("x_mm,y_mm,z_mm,radius_mm\n1,2,3,0.5\n4,5,6,-1\n7,8,9,1\n1,0,0,1\n",
     r"line 3: radius_mm must be positive"),
    ("x_mm,y_mm,z_mm,radius_mm\n1,2,3,0.5\n4,5,6,\n7,8,9,1\n1,0,0,1\n",
     r"radius_mm is given for some beads but not all"),
    ("x_mm,y_mm,z_mm\n1,2,3\n4,5,6\n7,8,9\n", r"at least 4 beads; the file has 3"),
    ("x_mm,y_mm,z_mm\n", r"no bead rows"),
    ("# only a comment\n\n", r"the file is empty"),
    ("x_mm,y_mm,z_mm\n0,0,0\n1,0,0\n2,0,0\n3,0,0\n", r"RigidBody .*: the markers are collinear"),
])
def test_bad_body_files_name_file_line_column(tmp_path, text, message):
    path = _write(tmp_path / "bad_body.csv", text)
    with pytest.raises(ValueError, match=message) as err:
        _tables.read_body_csv(path)
    assert str(err.value).startswith(str(path))


def test_unreadable_files(tmp_path):
    # a missing file is a FileNotFoundError and, like every bad input here, a ValueError
    for kind in (ValueError, FileNotFoundError):
        with pytest.raises(kind, match=r"missing\.csv: no such file"):
            _tables.read_body_csv(tmp_path / "missing.csv")
    binary = tmp_path / "image.csv"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x80")
    with pytest.raises(ValueError, match=r"image\.csv: not a text \(CSV\) file"):
        _tables.read_body_csv(binary)


@pytest.fixture
def two_bodies(body):
    rng = np.random.default_rng(3)
    other = dp.RigidBody(rng.uniform(-20, 20, (5, 3)), 0.5, name="tibia")
    return {"femur": dp.RigidBody(body.markers_mm, 0.5, name="femur"), "tibia": other}


def test_initial_round_trip(tmp_path, two_bodies):
    rng = np.random.default_rng(0)
    clicks = {"femur": rng.uniform(0, 1000, (8, 2)), "tibia": rng.uniform(0, 1000, (5, 2))}
    clicks["femur"][[2, 6]] = np.nan  # not clicked: left out of the file, NaN on reading
    path = tmp_path / "initial.csv"
    _tables.write_initial_csv(path, clicks)
    with open(path, newline="") as f:
        lines = list(csv.reader(f))
    assert lines[0] == ["body", "marker", "u_px", "v_px"] and len(lines) == 1 + 6 + 5
    back = _tables.read_initial_csv(path, two_bodies)
    assert set(back) == {"femur", "tibia"}
    for name in clicks:
        np.testing.assert_allclose(back[name], clicks[name], atol=5e-5)  # 4 decimals
    # bodies as a list of named bodies
    back = _tables.read_initial_csv(path, list(two_bodies.values()))
    np.testing.assert_allclose(back["tibia"], clicks["tibia"], atol=5e-5)


HEADER = "body,marker,u_px,v_px\n"
FEMUR = "".join(f"femur,{i},{100 + i},{200 + i}\n" for i in range(4))
TIBIA = "".join(f"tibia,{i},{300 + i},{400 + i}\n" for i in range(4))


@pytest.mark.parametrize("text, message", [
    (HEADER + FEMUR + TIBIA + "fibula,0,1,2\n", r"line 10: unknown body 'fibula'"),
    (HEADER + FEMUR + TIBIA + "femur,x,1,2\n", r"line 10: marker = 'x' is not an integer"),
    (HEADER + FEMUR + TIBIA + "femur,8,1,2\n", r"line 10: marker 8 out of range .* 0\.\.7"),
    (HEADER + FEMUR + TIBIA + "femur,-1,1,2\n", r"line 10: marker -1 out of range"),
    (HEADER + FEMUR + TIBIA + "femur,1,5,6\n", r"line 10: body 'femur' marker 1 is given twice"),
    (HEADER + FEMUR + "# comment\n" + TIBIA + "tibia,4,abc,2\n",
     r"line 11: u_px = 'abc' is not a number"),
    (HEADER + FEMUR + TIBIA + "tibia,4,1,inf\n", r"line 10: v_px = 'inf' must be finite"),
    (HEADER + FEMUR + TIBIA + "tibia,4\n", r"line 10: expected 4 columns; got 2"),
    ("body,bead,u,x\n" + FEMUR, r"line 1: missing column v_px"),
    (HEADER + FEMUR + "".join(f"tibia,{i},1,2\n" for i in range(3)),
     r"body 'tibia' has 3 initial bead position\(s\); at least 4"),
])
def test_bad_initial_files_name_file_line_column(tmp_path, two_bodies, text, message):
    path = _write(tmp_path / "clicks.csv", text)
    with pytest.raises(ValueError, match=message) as err:
        _tables.read_initial_csv(path, two_bodies)
    assert str(err.value).startswith(str(path))


def test_rows_and_number(tmp_path):
    path = _write(tmp_path / "t.csv", "# c\na, b\n\n 1 ,\"2, 3\"\n")
    assert read_csv_rows(path, comments=True) == (str(path),
                                                  [(2, ["a", "b"]), (4, ["1", "2, 3"])])
    assert read_csv_rows(path)[1][0] == (1, ["# c"])  # comments kept unless asked
    ro = _write(tmp_path / "crlf.csv", "\ufeffa,b\r\n,\r\n1,2\r\n")  # BOM, CRLF, empty row
    assert read_csv_rows(ro) == (str(ro), [(1, ["a", "b"]), (2, ["", ""]), (3, ["1", "2"])])
    multi = _write(tmp_path / "multi.csv", 'a,b\n1,"two\nlines"\n')
    with pytest.raises(ValueError, match=r"multi\.csv: quoted cells spanning several lines"):
        read_csv_rows(multi)
    assert _tables.number(path, 4, "a", "1.5") == 1.5
    with pytest.raises(ValueError, match=r"t\.csv: line 4: speed = 'fast' is not a number"):
        _tables.number(path, 4, "speed", "fast")


def test_track_csv(tmp_path, body, geometry):
    num = 5
    truth, noisy, _ = random_frames(body, geometry, num, 0.3, seed=5)
    noisy[3, :5] = np.nan  # three beads left: not solved
    fit = dp.solve_sequence(body, noisy, geometry, sigma_px=0.3)
    poses = dp.Pose(np.array(fit.pose.quaternion_wxyz), np.array(fit.pose.translation_mm))
    status = np.array([TrackStatus.TRACKED, TrackStatus.WIDENED, TrackStatus.REDETECTED,
                       TrackStatus.TOO_FEW_MARKERS, TrackStatus.TRACKED])
    times = np.arange(num) / 125.0
    other = dp.RigidBody(body.markers_mm[:5], 0.5, name="other")
    other_poses = dp.Pose(np.tile([1.0, 0, 0, 0], (num, 1)), np.full((num, 3), np.nan))
    track = Track(poses={"cloud": poses, "other": other_poses},
                  fits={"cloud": fit, "other": None},
                  centroids_px={"cloud": noisy, "other": np.full((num, 5, 2), np.nan)},
                  detected_px={"cloud": noisy, "other": np.full((num, 5, 2), np.nan)},
                  status={"cloud": status,
                          "other": np.full(num, int(TrackStatus.BAD_FRAME))},
                  rms_px={"cloud": np.asarray(fit.rms_px), "other": np.full(num, np.nan)},
                  times_s=times, bodies={"cloud": body, "other": other})
    path = tmp_path / "poses.csv"
    assert _tables.write_track_csv(path, track, geometry) == str(path)
    with open(path, newline="") as f:
        table = list(csv.DictReader(f))
    assert len(table) == 2 * num
    assert [r["body"] for r in table[:4]] == ["cloud", "other", "cloud", "other"]
    cloud = [r for r in table if r["body"] == "cloud"]
    sd = fit.std_detector(geometry)
    fit_status = np.asarray(fit.status)
    for i, row in enumerate(cloud):
        assert int(row["frame"]) == i and float(row["time_s"]) == pytest.approx(times[i])
        assert row["track_status"] == TrackStatus(status[i]).name
        assert row["fit_status"] == dp.Status(int(fit_status[i])).name
        assert int(row["num_beads"]) == (3 if i == 3 else 8)
        if not np.all(np.isfinite(np.asarray(poses.translation_mm[i]))):
            assert row["tx_mm"] == "" and row["qw"] == ""
            continue
        got_t = [float(row[k]) for k in ("tx_mm", "ty_mm", "tz_mm")]
        got_r = [float(row[k]) for k in ("rx_rad", "ry_rad", "rz_rad")]
        got_q = [float(row[k]) for k in ("qw", "qx", "qy", "qz")]
        np.testing.assert_allclose(got_t, poses.translation_mm[i], atol=5e-7)
        np.testing.assert_allclose(got_r, poses.rotvec[i], atol=5e-7)
        np.testing.assert_allclose(got_q, poses.quaternion_wxyz[i], atol=5e-7)
        for key, col in (("t_u", "sd_t_u_mm"), ("t_v", "sd_t_v_mm"), ("t_out", "sd_t_out_mm")):
            assert float(row[col]) == pytest.approx(float(sd[key][i]), abs=5e-7)
        assert float(row["rms_px"]) == pytest.approx(float(fit.rms_px[i]), abs=5e-7)
    assert fit_status[3] != dp.Status.OK  # the three-bead frame is reported, not solved
    for row in (r for r in table if r["body"] == "other"):
        assert row["track_status"] == "BAD_FRAME" and row["fit_status"] == ""
        assert row["tx_mm"] == "" and row["sd_t_u_mm"] == "" and row["num_beads"] == "0"
