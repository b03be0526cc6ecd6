"""`diffpose track` from files, and the body / first-frame CSV formats."""

import csv

import numpy as np
import pytest

import diffpose as dp
from diffpose import cli
from diffpose.io import read_body_csv, read_initial_csv, write_body_csv, write_initial_csv
from diffpose.simulate import ImagingParams, simulate_knee_cine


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
    with pytest.raises(ValueError, match=r"missing\.csv: no such file"):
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
    assert rad.times_s is None and rad.pixel_spacing_mm is None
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


# --- issue 15 item 6: arguments checked before work, outputs all new or all absent ----------

def _track_args(d, out, *extra):
    return ["track", str(d / "cine.dcm"), "--body", str(d / "femur.csv"), "--body",
            str(d / "tibia.csv"), "--calibration", str(d / "cal.json"), "--initial",
            str(d / "initial.csv"), "--out", str(out), "--polarity", "dark", *extra]


def _snapshot(folder):
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tracked(files):
    from diffpose.pipeline import run_track

    d, seq, cine = files
    out = d / "tracked"
    s = run_track(d / "cine.dcm", [d / "femur.csv", d / "tibia.csv"], d / "cal.json",
                  d / "initial.csv", out, polarity="dark", overlays=3)
    return out, s


def test_run_json_written_last_with_inputs_versions_options_statuses(files, tracked):
    import json

    from diffpose._outputs import file_digest

    d, seq, cine = files
    out, s = tracked
    run = json.loads((out / "run.json").read_text())
    assert run["kind"] == "track" and run["complete"] is True
    assert run["inputs"]["frames"]["sha256"] == file_digest(d / "cine.dcm")
    assert [b["sha256"] for b in run["inputs"]["bodies"]] == [
        file_digest(d / "femur.csv"), file_digest(d / "tibia.csv")]
    assert run["versions"]["diffpose"] == dp.__version__ and "jax" in run["versions"]
    assert run["options"]["polarity"] == "dark" and run["options"]["overlays"] == 3
    assert run["options"]["moving"] == "femur" and run["options"]["reference"] == "tibia"
    for name in ("femur", "tibia"):
        counts = run["bodies"][name]["status_counts"]
        assert sum(counts["track"].values()) == cine.num_frames
        assert sum(counts["fit"].values()) == cine.num_frames
    listed = set(run["outputs"])
    on_disk = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert on_disk == listed | {"run.json"}
    assert {"poses.csv", "kinematics.csv", "kinematics.png"} <= listed
    assert len([n for n in listed if n.startswith("overlays/")]) == 3
    # nothing of the staging is left next to or inside the folder
    assert not [p for p in out.parent.iterdir() if "staging" in p.name]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_interrupted_writer_leaves_no_half_file(tmp_path, monkeypatch):
    """An exception (or SIGINT) inside a CSV writer: no file at the target name, no temporary
    file left, and an existing file keeps its old content."""
    from diffpose.io import _tables

    body = dp.RigidBody(np.random.default_rng(0).normal(0, 20, (6, 3)), 0.5, name="b")

    class Boom:
        def __init__(self, f):
            self.rows = 0
            self.f = f

        def writerow(self, row):
            self.rows += 1
            if self.rows > 2:
                raise KeyboardInterrupt  # what SIGINT raises in Python
            self.f.write(",".join(map(str, row)) + "\n")

    monkeypatch.setattr(_tables.csv, "writer", Boom)
    with pytest.raises(KeyboardInterrupt):
        write_body_csv(tmp_path / "new.csv", body)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "old.csv").write_text("old content\n")
    with pytest.raises(KeyboardInterrupt):
        write_initial_csv(tmp_path / "old.csv", {"b": np.zeros((6, 2))})
    assert (tmp_path / "old.csv").read_text() == "old content\n"
    assert [p.name for p in tmp_path.iterdir()] == ["old.csv"]
    monkeypatch.undo()
    write_body_csv(tmp_path / "new.csv", body)
    assert read_body_csv(tmp_path / "new.csv").markers_mm.shape == (6, 3)


def test_out_is_a_file_fails_before_reading_anything(files, tmp_path, capsys):
    d, _, _ = files
    (tmp_path / "taken").write_text("a file, not a folder")
    args = _track_args(d, tmp_path / "taken")
    args[1] = str(tmp_path / "no_such_cine.dcm")  # would fail later, if it were read first
    assert cli.main(args) == 1
    err = capsys.readouterr().err
    assert "--out" in err and "is a file" in err and "no_such_cine" not in err
    assert (tmp_path / "taken").read_text() == "a file, not a folder"
    assert cli.main(_track_args(d, tmp_path / "taken" / "sub")) == 1
    assert "is a file" in capsys.readouterr().err


def test_read_only_out_folder_fails_before_tracking(files, tmp_path, capsys):
    import os

    d, _, _ = files
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: chmod does not make the folder read-only")
        args = _track_args(d, ro)
        args[1] = str(tmp_path / "no_such_cine.dcm")
        assert cli.main(args) == 1
        err = capsys.readouterr().err
        assert "--out" in err and "not writable" in err and "no_such_cine" not in err
        assert cli.main(_track_args(d, ro / "new")) == 1
        assert "not writable" in capsys.readouterr().err
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)


def test_bad_moving_name_fails_before_any_output(files, tmp_path, capsys):
    d, _, _ = files
    out = tmp_path / "o"
    args = _track_args(d, out, "--moving", "femurr", "--reference", "tibia")
    args[1] = str(tmp_path / "no_such_cine.dcm")
    assert cli.main(args) == 1
    err = capsys.readouterr().err
    assert "--moving" in err and "femurr" in err and "femur, tibia" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []
    assert cli.main(_track_args(d, out, "--moving", "tibia", "--reference", "tibia")) == 1
    assert "same body" in capsys.readouterr().err
    # the Python entry point checks the same before reading the frames
    from diffpose.pipeline import run_track

    with pytest.raises(ValueError, match="reference: no body named 'knee'"):
        run_track(tmp_path / "no_such_cine.dcm", [d / "femur.csv", d / "tibia.csv"],
                  d / "cal.json", d / "initial.csv", out, moving="femur", reference="knee")
    with pytest.raises(ValueError, match="sequence"):
        run_track(tmp_path / "no_such_cine.dcm", [d / "femur.csv", d / "tibia.csv"],
                  d / "cal.json", d / "initial.csv", out, sequence="xxy")
    assert not out.exists()


def test_failed_run_into_old_folder_changes_nothing(files, tracked, capsys):
    """The wrong polarity cannot register the first frame: the old folder (poses, kinematics,
    plot, overlays, run.json) is left exactly as it was."""
    import shutil

    d, _, _ = files
    out, _ = tracked
    old = d / "old_run"
    shutil.copytree(out, old)
    before = _snapshot(old)
    args = _track_args(d, old, "--overlays", "1")
    args[args.index("dark")] = "bright"
    assert cli.main(args) == 1
    assert "could not be registered" in capsys.readouterr().err
    assert _snapshot(old) == before
    assert not [p for p in old.iterdir() if p.name.startswith(".")]


def test_interrupted_outputs_leave_old_folder_and_new_folder_alone(files, tracked, tmp_path,
                                                                   monkeypatch):
    """SIGINT while the overlays are written: a new folder is not created, an old one is
    unchanged; a later successful run replaces the old run's outputs (stale overlays gone) and
    keeps foreign files."""
    import json
    import shutil

    from diffpose import pipeline

    d, _, _ = files
    out, s = tracked
    tr, frames = s["track"], s["radiographs"].frames
    geometry = dp.load_geometry(d / "cal.json")
    calls = []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    real = pipeline.write_overlay
    monkeypatch.setattr(pipeline, "write_overlay", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pipeline.track_to_outputs(tr, geometry, frames, tmp_path / "fresh", overlays=3)
    assert list(tmp_path.iterdir()) == []
    old = tmp_path / "old"
    shutil.copytree(out, old)
    (old / "notes.txt").write_text("mine")
    before = _snapshot(old)
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        pipeline.track_to_outputs(tr, geometry, frames, old, overlays=3)
    assert _snapshot(old) == before
    monkeypatch.undo()
    pipeline.track_to_outputs(tr, geometry, frames, old, overlays=1)
    assert len(list((old / "overlays").glob("*.png"))) == 1
    assert (old / "notes.txt").read_text() == "mine"
    run = json.loads((old / "run.json").read_text())
    assert run["options"]["overlays"] == 1 and "notes.txt" not in run["outputs"]


def test_batch_images_trial(files, tmp_path):
    """An images trial of `diffpose batch` (diffpose track from the DICOM cine) as a task on a
    2-worker LocalCluster (threads of this process, so the tracking code compiled above is
    reused): track outputs with summary.csv and run.json, skipped on a rerun, rerun when an
    option changes."""
    import json

    from diffpose._batch import run_batch

    d, seq, cine = files
    study = tmp_path / "knee.toml"
    study.write_text(
        f'[[trial]]\nname = "knee"\nframes = "{d / "cine.dcm"}"\ncalibration = '
        f'"{d / "cal.json"}"\nbodies = ["{d / "femur.csv"}", "{d / "tibia.csv"}"]\n'
        f'initial = "{d / "initial.csv"}"\npolarity = "dark"\noverlays = 1\n')
    rep = run_batch(study, workers=2, processes=False)
    assert rep.ok and rep["knee"].state == "done", rep.report()
    out = tmp_path / "knee_results" / "knee"
    run = json.loads((out / "run.json").read_text())
    assert run["kind"] == "track" and len(run["batch"]["inputs_hash"]) == 64
    assert {"poses.csv", "kinematics.csv", "summary.csv"} <= set(run["outputs"])
    with open(out / "summary.csv", newline="") as f:
        rows = {r["body"]: r for r in csv.DictReader(f)}
    assert rows["femur"]["frames"] == str(cine.num_frames)
    assert rep["knee"].bodies["femur"]["OK"] == cine.num_frames
    assert run_batch(study, workers=2, processes=False)["knee"].state == "skipped"
    study.write_text(study.read_text().replace("overlays = 1", "overlays = 2"))
    assert run_batch(study, workers=2, processes=False)["knee"].state == "done"
    assert len(list((out / "overlays").glob("*.png"))) == 2


def test_run_folder_relative_paths_and_replacement(tmp_path, monkeypatch):
    """RunFolder with a relative output folder: created on the first run, its outputs replaced
    on the second (stale ones removed, other files kept), unchanged by a failed third."""
    import json

    from diffpose._outputs import RunFolder

    monkeypatch.chdir(tmp_path)
    for names in (["a.txt", "sub/b.txt"], ["a.txt", "c.txt"]):
        with RunFolder("out", kind="test", owned=("a.txt",)) as run:
            for n in names:
                with open(run.path(n), "w") as f:
                    f.write(n)
            run.commit(options={"names": names})
        if names[-1] == "sub/b.txt":
            (tmp_path / "out" / "mine.txt").write_text("keep")
    assert sorted(p.relative_to(tmp_path / "out").as_posix()
                  for p in (tmp_path / "out").rglob("*") if p.is_file()) == [
        "a.txt", "c.txt", "mine.txt", "run.json"]
    before = _snapshot(tmp_path / "out")
    with pytest.raises(RuntimeError):
        with RunFolder("out", kind="test") as run:
            with open(run.path("a.txt"), "w") as f:
                f.write("new")
            raise RuntimeError("fails before commit")
    assert _snapshot(tmp_path / "out") == before
    assert json.loads((tmp_path / "out" / "run.json").read_text())["outputs"] == ["a.txt",
                                                                                 "c.txt"]


def test_unwritable_out_folder_reported_before_work_even_as_root(files, tmp_path, capsys,
                                                                  monkeypatch):
    """The permission check itself (root ignores chmod, so the test above may skip): when the
    OS says the folder is not writable, the command stops before reading the frames."""
    import os

    from diffpose import _outputs

    d, _, _ = files
    ro = tmp_path / "ro"
    ro.mkdir()
    real = os.access
    monkeypatch.setattr(_outputs.os, "access",
                        lambda p, mode: False if os.fspath(p) == str(ro) else real(p, mode))
    args = _track_args(d, ro)
    args[1] = str(tmp_path / "no_such_cine.dcm")
    assert cli.main(args) == 1
    err = capsys.readouterr().err
    assert "--out" in err and "not writable" in err and "no_such_cine" not in err
    assert cli.main(_track_args(d, ro / "new")) == 1
    assert "cannot create the folder" in capsys.readouterr().err
    assert list(ro.iterdir()) == []
