"""`diffpose calibrate`: cage and pixel CSVs in, JSON / MayaCam / DLT out."""

import json

import numpy as np
import pytest

import diffpose as dp
from diffpose import cli
from diffpose.calibrate import (
    Calibration,
    CalibrationCage,
    dlt_project,
    geometry_to_dlt,
    load_calibration,
    read_mayacam,
)

SHAPE = (768, 1024)


def truth():
    rot = np.asarray(dp.Pose.from_rotvec(np.array([0.07, -0.05, 0.03]), np.zeros(3))
                     .rotation_matrix())
    u, v, n = rot[:, 0], rot[:, 1], rot[:, 2]
    source = np.array([20.0, -5.0, -650.0])
    origin = source + 1020.0 * n - 480.0 * 0.2 * u - 400.0 * 0.2 * v
    return dp.XrayGeometry(source, origin, u, v, np.array([0.2, 0.2]), SHAPE)


def sample_points(k=40):
    return np.random.default_rng(3).uniform([-40, -40, -120], [40, 40, 30], (k, 3))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A cage CSV with fiducial and control rows interleaved, and its noise-free pixels."""
    d = tmp_path_factory.mktemp("cal")
    cage = CalibrationCage.two_plane_grid((6, 6), 12.0, (4, 4), 15.0)
    g = truth()
    fid, ctl = np.asarray(cage.fiducial_mm), np.asarray(cage.control_mm)
    rows = [("fiducial", p) for p in fid] + [("control", p) for p in ctl]
    order = np.random.default_rng(0).permutation(len(rows))
    rows = [rows[i] for i in order]
    pix = np.asarray(dp.project(g, np.array([p for _, p in rows])))
    cage_lines = ["name, Plane ,x_mm,y_mm,z_mm"] + [
        f"bead{i},{plane}," + ",".join(repr(float(c)) for c in p)
        for i, (plane, p) in enumerate(rows)]
    pix_lines = ["u_px,v_px"]
    unseen = {3, 17}
    for i, uv in enumerate(pix):
        if i in unseen:
            pix_lines.append(",")
        elif i == 20:
            pix_lines.append("NaN,nan")
        else:
            pix_lines.append(f"{float(uv[0])!r},{float(uv[1])!r}")
    cage_csv, pix_csv = d / "cage.csv", d / "pixels.csv"
    cage_csv.write_text("\n".join(cage_lines) + "\n")
    pix_csv.write_text("# measured centroids\n" + "\n".join(pix_lines) + "\n")
    return {"dir": d, "cage": cage_csv, "pixels": pix_csv, "rows": rows,
            "unseen": unseen | {20}}


def test_calibrate_writes_json_mayacam_dlt(files, capsys):
    d = files["dir"]
    out, cam, dlt = d / "cal.json", d / "cam.txt", d / "dlt.csv"
    rc = cli.main(["calibrate", "--cage", str(files["cage"]), "--pixels", str(files["pixels"]),
                   "--out", str(out), "--pixel-spacing", "0.2", "--shape", "768", "1024",
                   "--mayacam", str(cam), "--dlt", str(dlt), "--dlt-origin", "xmalab"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "diffpose cage calibration" in captured.out and "SID" in captured.out
    assert "converged" in captured.out and f"wrote {out}" in captured.out
    cal = load_calibration(out)
    assert isinstance(cal, Calibration)
    g, x = truth(), sample_points()
    assert cal.geometry.shape == SHAPE
    np.testing.assert_allclose(dp.project(cal.geometry, x), dp.project(g, x), atol=1e-6)
    np.testing.assert_allclose(cal.geometry.sid_mm, 1020.0, atol=1e-6)
    # unseen beads: 3 of 52, placed by the cage file's order within each plane
    assert int(np.sum(~np.asarray(cal.visible))) == 3
    assert json.loads(out.read_text())["kind"] == "calibration"
    back = read_mayacam(cam, pixel_spacing_mm=0.2)
    np.testing.assert_allclose(dp.project(back, x), dp.project(cal.geometry, x), atol=1e-9)
    coeffs = np.array([float(s) for s in dlt.read_text().split()])
    assert coeffs.shape == (11,)
    np.testing.assert_allclose(coeffs, geometry_to_dlt(cal.geometry, origin="xmalab"),
                               rtol=0, atol=0)
    uv = np.asarray(dp.project(g, x))
    np.testing.assert_allclose(dlt_project(coeffs, x), np.column_stack(
        [uv[:, 0] + 1, SHAPE[0] - uv[:, 1]]), atol=1e-6)


def test_calibrate_without_spacing_or_shape(files, capsys):
    out = files["dir"] / "cal_virtual.json"
    rc = cli.main(["calibrate", "--cage", str(files["cage"]), "--pixels", str(files["pixels"]),
                   "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "virtual detector with 1 mm pixels" in captured.out
    assert "size inferred" in captured.out
    geometry = load_calibration(out).geometry
    x = sample_points()
    np.testing.assert_allclose(dp.project(geometry, x), dp.project(truth(), x), atol=1e-6)


def _write(path, text):
    path.write_text(text)
    return str(path)


def _bad(files, capsys, cage=None, pixels=None, extra=()):
    rc = cli.main(["calibrate", "--cage", cage or str(files["cage"]),
                   "--pixels", pixels or str(files["pixels"]),
                   "--out", str(files["dir"] / "never.json"), *extra])
    err = capsys.readouterr().err
    assert rc == 1
    assert err.startswith("diffpose calibrate: error: ")
    assert not (files["dir"] / "never.json").exists()
    return err


def test_bad_cage_files(files, capsys, tmp_path):
    text = files["cage"].read_text().splitlines()
    p = _write(tmp_path / "c1.csv", "plane,x_mm,y_mm\nfiducial,0,0\n")
    assert "missing column(s) z_mm" in _bad(files, capsys, cage=p) and p in \
        _bad(files, capsys, cage=p)
    p = _write(tmp_path / "c2.csv", "\n".join(text[:5] + ["bead,fiducial,1,two,3"]) + "\n")
    assert "line 6: y_mm = 'two' is not a number" in _bad(files, capsys, cage=p)
    p = _write(tmp_path / "c3.csv", "\n".join(text[:3] + ["bead,top,1,2,3"]) + "\n")
    assert "line 4: plane = 'top'" in _bad(files, capsys, cage=p)
    p = _write(tmp_path / "c4.csv", "")
    assert "the file is empty" in _bad(files, capsys, cage=p)
    p = _write(tmp_path / "c5.csv", "\n".join(
        [text[0]] + [r for r in text[1:] if ",control," not in r]) + "\n")
    assert "no 'control' beads" in _bad(files, capsys, cage=p)
    assert "missing.csv: no such file" in _bad(files, capsys, cage=str(tmp_path / "missing.csv"))


def test_bad_pixel_files(files, capsys, tmp_path):
    text = files["pixels"].read_text().splitlines()
    p = _write(tmp_path / "p1.csv", "\n".join(text[:-1]) + "\n")
    err = _bad(files, capsys, pixels=p)
    assert "51 data rows, but the cage has 52 beads" in err and p in err
    p = _write(tmp_path / "p2.csv", "\n".join(["u,v"] + text[2:]) + "\n")
    assert "missing column(s) u_px, v_px" in _bad(files, capsys, pixels=p)
    p = _write(tmp_path / "p3.csv", "\n".join(text[:3] + ["12.5,"] + text[4:]) + "\n")
    assert "line 4: only one of u_px, v_px" in _bad(files, capsys, pixels=p)
    p = _write(tmp_path / "p4.csv", "\n".join(text[:3] + ["12.5,x"] + text[4:]) + "\n")
    assert "line 4: v_px = 'x' is not a number" in _bad(files, capsys, pixels=p)
    nothing = "\n".join([text[1]] + ["nan,nan"] * 52) + "\n"
    p = _write(tmp_path / "p5.csv", nothing)
    assert "at least 4 fiducial beads must be seen" in _bad(files, capsys, pixels=p)
    err = _bad(files, capsys, extra=["--pixel-spacing", "0.2", "0.2", "0.3"])
    assert "--pixel-spacing takes du or du dv" in err


def test_usage_errors(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["calibrate", "--cage", "c.csv", "--pixels", "p.csv", "--out", "o.json",
                  "--shape", "768"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        cli.main(["calibrate", "--cage", "c.csv", "--out", "o.json"])
    assert info.value.code == 2
    capsys.readouterr()
