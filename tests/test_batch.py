"""`diffpose batch`: a study's trials on a Dask LocalCluster of 2 workers; failures reported,
the rest completed, finished trials skipped on a rerun."""

import csv
import json

import numpy as np
import pytest
from _batch_helpers import dying_runner  # noqa: E402  (tests/ is on sys.path)
from test_cli_solve import JAW, SKULL, _mayacam, _scene  # noqa: E402

from diffpose import cli
from diffpose._batch import load_study, run_batch
from diffpose.io import write_xmalab_points, write_xmalab_reference

STUDY = """
[study]
out = "results"

[defaults]
calibration = "cam1_MayaCam.txt"
units = "cm"
plots = false

[defaults.bodies]
jaw = "jaw_ref.csv"
skull = "skull_ref.csv"

[[trial]]
name = "good1"
points = "points1.csv"
fps = 250
moving = "jaw"
reference = "skull"

[[trial]]
name = "good2"
points = "points2.csv"
fps = 125
bodies = {jaw = "jaw_ref.csv", skull = ["SkullAnt", "SkullPost", "SkullLeft", "SkullRight", "SkullTop"]}
markers3d = "pts3d.csv"

[[trial]]
name = "broken"
points = "broken.csv"

[[trial]]
name = "missing"
points = "no_such_points.csv"
"""


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    import jax

    from diffpose.io import write_xmalab_points3d

    d = tmp_path_factory.mktemp("batch")
    geometry, bodies, poses, pixels = _scene()
    px = np.concatenate([pixels["jaw"], pixels["skull"]], axis=1)
    write_xmalab_points(d / "points1.csv", px, JAW + SKULL)
    write_xmalab_points(d / "points2.csv", px[::-1].copy(), JAW + SKULL)
    (d / "broken.csv").write_text("lowerIncisor_cam1_X,lowerIncisor_cam1_Y\n1.0,abc\n")
    _mayacam(d / "cam1_MayaCam.txt", 10.0)
    write_xmalab_reference(d / "jaw_ref.csv", bodies["jaw"], JAW, units="cm")
    write_xmalab_reference(d / "skull_ref.csv", bodies["skull"], SKULL, units="cm")
    world = np.asarray(jax.vmap(lambda p: p.apply(bodies["skull"].markers_mm))(poses["skull"]))
    write_xmalab_points3d(d / "pts3d.csv", world[:5], SKULL, units="cm")
    (d / "study.toml").write_text(STUDY)
    return d


def _summary(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_batch_threads_failures_and_rerun(study, capsys):
    d = study
    rep = run_batch(d / "study.toml", workers=2, processes=False)
    states = {t.name: t.state for t in rep.trials}
    assert states == {"good1": "done", "good2": "done", "broken": "failed", "missing": "failed"}
    assert not rep.ok
    assert "broken.csv" in rep["broken"].error and "line 2" in rep["broken"].error
    assert "no_such_points.csv" in rep["missing"].error
    for name in ("good1", "good2"):
        run = json.loads((d / "results" / name / "run.json").read_text())
        assert run["kind"] == "solve" and len(run["batch"]["inputs_hash"]) == 64
        assert (d / "results" / name / "summary.csv").is_file()
    assert (d / "results" / "good1" / "kinematics.csv").is_file()
    assert not (d / "results" / "broken").exists()
    assert rep["good1"].bodies["skull"]["TOO_FEW_MARKERS"] == 3
    rows = _summary(d / "results" / "batch_summary.csv")
    assert [(r["trial"], r["body"]) for r in rows] == [
        ("good1", "jaw"), ("good1", "skull"), ("good2", "jaw"), ("good2", "skull"),
        ("broken", ""), ("missing", "")]
    assert rows[1]["too_few_markers"] == "3" and rows[1]["frames"] == "120"
    assert rows[4]["state"] == "failed" and "abc" in rows[4]["error"]
    # a rerun skips the finished trials (no task runs for them) ...
    before = (d / "results" / "good1" / "run.json").read_bytes()
    rep2 = run_batch(d / "study.toml", workers=2, processes=False)
    assert {t.name: t.state for t in rep2.trials} == {
        "good1": "skipped", "good2": "skipped", "broken": "failed", "missing": "failed"}
    assert (d / "results" / "good1" / "run.json").read_bytes() == before
    assert rep2["good1"].bodies["skull"]["TOO_FEW_MARKERS"] == 3
    # ... until an input changes: then only that trial runs again
    geometry, bodies, poses, pixels = _scene(seed=4)
    px = np.concatenate([pixels["jaw"], pixels["skull"]], axis=1)
    write_xmalab_points(d / "points2.csv", px, JAW + SKULL)
    rep3 = run_batch(d / "study.toml", workers=2, processes=False, only=["good1", "good2"])
    assert {t.name: t.state for t in rep3.trials} == {"good1": "skipped", "good2": "done"}
    assert rep3.ok
    # the command: everything finished, so no cluster is even started; exit code 0
    assert cli.main(["batch", str(d / "study.toml"), "--only", "good1", "--only",
                     "good2"]) == 0
    out = capsys.readouterr().out
    assert "2 skipped" in out and "good1" in out
    assert cli.main(["batch", str(d / "study.toml"), "--only", "missing"]) == 1
    assert "no_such_points.csv" in capsys.readouterr().out


def test_batch_on_an_existing_scheduler(study, tmp_path):
    """--scheduler ADDRESS: the trials run on a cluster started elsewhere (here a 2-worker
    LocalCluster in threads of this process); run_batch does not close it."""
    from distributed import Client, LocalCluster

    text = STUDY.replace('out = "results"', f'out = "{tmp_path / "res"}"')
    (study / "study_sched.toml").write_text(text)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster:
        rep = run_batch(study / "study_sched.toml", scheduler=cluster.scheduler_address,
                        only=["good1", "broken"])
        assert {t.name: t.state for t in rep.trials} == {"good1": "done", "broken": "failed"}
        with Client(cluster.scheduler_address) as client:  # still running
            assert len(client.scheduler_info()["workers"]) == 2
    assert (tmp_path / "res" / "good1" / "run.json").is_file()


def test_batch_worker_dying_mid_trial(study, tmp_path):
    """A trial whose worker process dies is reported failed; the other trials (in worker
    processes of a 2-worker LocalCluster) complete."""
    d = study
    text = STUDY.replace('out = "results"', f'out = "{tmp_path / "res"}"')
    text += '\n[[trial]]\nname = "dies"\npoints = "points1.csv"\n'
    (d / "study_dies.toml").write_text(text)
    rep = run_batch(d / "study_dies.toml", workers=2, processes=True, runner=dying_runner,
                    only=["good1", "broken", "dies"])
    states = {t.name: t.state for t in rep.trials}
    assert states == {"good1": "done", "broken": "failed", "dies": "failed"}
    assert "worker" in rep["dies"].error and "died" in rep["dies"].error
    assert "abc" in rep["broken"].error
    assert (tmp_path / "res" / "good1" / "run.json").is_file()
    assert not (tmp_path / "res" / "dies" / "run.json").exists()
    rows = _summary(tmp_path / "res" / "batch_summary.csv")
    assert {r["trial"]: r["state"] for r in rows} == states


def test_study_file_errors(tmp_path):
    def bad(text, match):
        p = tmp_path / "s.toml"
        p.write_text(text)
        with pytest.raises(ValueError, match=match):
            load_study(p)

    trial = '[[trial]]\nname = "a"\npoints = "p.csv"\ncalibration = "c.txt"\n' \
            'bodies = {jaw = "j.csv"}\n'
    bad("[[trial]\n", "not a valid TOML")
    bad(trial + 'fsp = 3\n', "trial 'a': unknown key 'fsp'")
    bad(trial + trial, "two trials are named 'a'")
    bad('[[trial]]\nname = "a"\npoints = "p.csv"\n', "needs calibration and bodies")
    bad('[[trial]]\nname = "a/b"\npoints = "p.csv"\n', "file-name-safe")
    bad('[[trial]]\nname = "a"\n', "give points")
    bad(trial.replace('points = "p.csv"', 'points = "p.csv"\nframes = "f.dcm"'),
        "points or frames, not both")
    bad('[extra]\n' + trial, "unknown table")
    bad('[[trial]]\nname = "a"\nframes = "f.dcm"\ncalibration = "c.json"\n'
        'bodies = {femur = "f.csv"}\n', "list of body CSV files")
    with pytest.raises(ValueError, match="cannot read"):
        load_study(tmp_path / "nope.toml")
    (tmp_path / "s.toml").write_text(trial)
    s = load_study(tmp_path / "s.toml")
    t = s["trials"][0]
    assert t["points"] == str(tmp_path / "p.csv") and t["bodies"] == {"jaw": str(tmp_path /
                                                                             "j.csv")}
    assert s["out"] == str(tmp_path / "s_results") and t["out_dir"] == str(
        tmp_path / "s_results" / "a")
    with pytest.raises(ValueError, match="no trial"):
        run_batch(tmp_path / "s.toml", only=["zz"])

