"""`diffpose track` from files, and the body / first-frame CSV formats."""

import csv

import numpy as np
import pytest

import diffpose as dp
from diffpose import cli
from diffpose.io._tables import (read_body_csv, read_initial_csv, write_body_csv,
                                 write_initial_csv)
from diffpose.simulate._cine import simulate_knee_cine
from diffpose.simulate._radiograph import ImagingParams


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("track")
    seq = dp.simulate.knee_flexion_sequence(cycles=0.35, seed=2)
    cine = simulate_knee_cine(seq, ImagingParams.flat_panel(polarity="dark", response="linear"),
                              seed=3)
    dp.io.write_dicom(d / "cine.dcm", cine.frames, pixel_spacing_mm=cine.pixel_spacing_mm,
                      frame_time_s=cine.frame_time_s, sid_mm=cine.sid_mm,
                      transfer_syntax="jpeg-ls-lossless")
    dp.save_calibration(d / "cal.json", seq.geometry)
    write_body_csv(d / "femur.csv", seq.femur)
    write_body_csv(d / "tibia.csv", seq.tibia)
    clicks = {n: np.round(cine.truth[n].centres_px[0]) for n in ("femur", "tibia")}
    clicks["tibia"][2] = np.nan  # one bead not clicked
    write_initial_csv(d / "initial.csv", clicks)
    return d, seq, cine


def test_cli_track_end_to_end(files, capsys):
    d, seq, cine = files
    out = d / "out"
    args = ["track", str(d / "cine.dcm"), "--body", str(d / "femur.csv"), "--body",
            str(d / "tibia.csv"), "--calibration", str(d / "cal.json"), "--initial",
            str(d / "initial.csv"), "--out", str(out), "--polarity", "dark", "--overlays", "3"]
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert "femur relative to tibia" in text and "100.00% tracked" in text
    with open(out / "kinematics.csv", newline="") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    assert len(rows) == cine.num_frames
    est = np.array([[float(r[c]) for c in ("rot1_deg", "tx_mm")] for r in rows])
    flex_true = np.degrees(seq.true_dofs[:, 0])  # radians in KneeSequence
    assert np.max(np.abs(est[:, 0] - flex_true)) < 0.5
    assert len(list((out / "overlays").glob("*.png"))) == 3
    # the same run with the wrong polarity cannot register the first frame: exit code 1
    bad = args[:-4] + ["--polarity", "bright", "--overlays", "0"]
    assert cli.main(bad) == 1
    assert "could not be registered" in capsys.readouterr().err


def test_cli_track_input_errors(files, tmp_path, capsys):
    d, seq, cine = files
    base = ["track", str(d / "cine.dcm"), "--body", str(d / "femur.csv"), "--body",
            str(d / "tibia.csv"), "--calibration", str(d / "cal.json"), "--initial",
            str(d / "initial.csv"), "--out", str(tmp_path / "o")]
    other = dp.XrayGeometry.from_sid(1100.0, (0.2, 0.2), (500, 500))
    dp.save_calibration(tmp_path / "small.json", other)
    args = list(base)
    args[args.index(str(d / "cal.json"))] = str(tmp_path / "small.json")
    assert cli.main(args) == 1
    assert "calibration" in capsys.readouterr().err
    (tmp_path / "junk.dcm").write_bytes(b"not a dicom file at all")
    args = list(base)
    args[1] = str(tmp_path / "junk.dcm")
    assert cli.main(args) == 1
    assert "junk.dcm" in capsys.readouterr().err
    args = base + ["--moving", "femur"]
    assert cli.main(args) == 1
    assert "--reference" in capsys.readouterr().err


def test_body_csv_round_trip_and_errors(tmp_path):
    body = dp.RigidBody(np.random.default_rng(0).normal(0, 20, (6, 3)), 0.8, name="x")
    p = write_body_csv(tmp_path / "tool.csv", body)
    b2 = read_body_csv(p)
    assert b2.name == "tool"
    np.testing.assert_allclose(b2.markers_mm, body.markers_mm, atol=1e-6)
    np.testing.assert_allclose(b2.radius_mm, 0.8)
    (tmp_path / "plain.csv").write_text("0,0,0\n10,0,0\n0,10,0\n0,0,10\n")
    assert read_body_csv(tmp_path / "plain.csv", name="p").markers_mm.shape == (4, 3)
    cases = {
        "few.csv": ("x_mm,y_mm,z_mm\n1,2,3\n4,5,6\n", "at least 4"),
        "nan.csv": ("x_mm,y_mm,z_mm\n1,2,3\n4,x,6\n7,8,9\n0,0,1\n", "not a number"),
        "hdr.csv": ("a,b,c\n1,2,3\n", "x_mm"),
        "empty.csv": ("", "empty"),
        "rad.csv": ("x_mm,y_mm,z_mm,radius_mm\n1,2,3,-1\n4,5,6,1\n7,8,9,1\n0,0,1,1\n",
                    "positive"),
        "line.csv": ("x,y,z\n0,0,0\n1,1,1\n2,2,2\n3,3,3\n", "collinear|degenerate|line"),
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=match):
            read_body_csv(tmp_path / name)
    with pytest.raises(ValueError, match="cannot read"):
        read_body_csv(tmp_path / "missing.csv")


def test_initial_csv_errors(tmp_path):
    bodies = {"a": dp.RigidBody(np.random.default_rng(1).normal(0, 20, (5, 3)), name="a")}
    good = "body,marker,u_px,v_px\n" + "".join(f"a,{i},{10 * i},{5 * i}\n" for i in range(4))
    (tmp_path / "ok.csv").write_text(good)
    px = read_initial_csv(tmp_path / "ok.csv", bodies)["a"]
    assert np.isnan(px[4]).all() and px[3].tolist() == [30.0, 15.0]
    cases = {
        "name.csv": (good + "b,0,1,1\n", "unknown body 'b'"),
        "range.csv": (good + "a,7,1,1\n", "out of range"),
        "twice.csv": (good + "a,1,1,1\n", "given twice"),
        "few.csv": ("body,marker,u_px,v_px\na,0,1,1\n", "at least 4"),
        "cols.csv": ("body,u_px,v_px\na,1,1\n", "marker"),
        "idx.csv": (good + "a,x,1,1\n", "integer"),
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=match):
            read_initial_csv(tmp_path / name, bodies)


def test_track_lossy_jpeg_dicom_without_tags(tmp_path):
    """8-bit JPEG-baseline multi-frame DICOM with no spacing, timing or geometry tags (what
    many real XA exports look like): the calibration supplies the geometry, frames are evenly
    spaced, and tracking still works from the file."""
    from diffpose.pipeline import run_track

    seq = dp.simulate.knee_flexion_sequence(cycles=0.5, seed=5)
    cine = simulate_knee_cine(seq, seed=5)
    f8 = np.clip(cine.frames / cine.frames.max() * 255.0, 0, 255).astype(np.uint8)
    dp.io.write_dicom(tmp_path / "cine.dcm", f8, transfer_syntax="jpeg-baseline",
                      jpeg_quality=85)
    rad = dp.io.read_radiographs(tmp_path / "cine.dcm")
    assert rad.frame_time_s is None and rad.pixel_spacing_mm is None
    assert rad.geometry_hints.sid_mm is None
    dp.save_calibration(tmp_path / "cal.json", seq.geometry)
    write_body_csv(tmp_path / "femur.csv", seq.femur)
    write_body_csv(tmp_path / "tibia.csv", seq.tibia)
    write_initial_csv(tmp_path / "init.csv",
                      {n: np.round(cine.truth[n].centres_px[0]) for n in ("femur", "tibia")})
    s = run_track(tmp_path / "cine.dcm", [tmp_path / "femur.csv", tmp_path / "tibia.csv"],
                  tmp_path / "cal.json", tmp_path / "init.csv", tmp_path / "out", overlays=0)
    tr = s["track"]
    assert tr.times_s is None
    for n in tr.names:
        assert np.all(tr.tracked(n))
        t = cine.truth[n]
        ok = t.visible & ~t.overlapped
        e = np.where(ok[..., None], tr.centroids_px[n] - t.centres_px, np.nan)
        assert np.sqrt(np.nanmean(e**2)) < 0.1
