"""design_markers, verify_design, plot_design and the `diffpose design` command."""

import argparse
import csv

import numpy as np
import pytest

from diffpose._cli_design import add_parser, knee_view_poses
from diffpose.analysis import Design, design_markers, out_of_plane_sd, verify_design
from diffpose.plots import plot_design

BOX = (np.full(3, -20.0), np.full(3, 20.0))
ITER = 300  # one compiled optimiser for most tests (n = 8, mean objective)


@pytest.fixture(scope="module")
def knee():
    poses, geometry = knee_view_poses(6)
    return poses, geometry


def planar_start(seed=1, n=8):
    """A poor start: nearly planar (z within ±1 mm) in the ±20 mm box."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-20, 20, (n, 3))
    x[:, 2] = rng.uniform(-1, 1, n)
    return x


def check_constraints(d: Design, lo, hi, sep):
    x = d.markers_mm
    assert np.all(x >= lo) and np.all(x <= hi)
    dist = np.linalg.norm(x[:, None] - x[None], axis=-1)[np.triu_indices(x.shape[0], 1)]
    assert dist.min() >= sep
    assert d.min_distance_mm == pytest.approx(dist.min())
    np.testing.assert_array_equal(x[d.fixed], d.initial_markers_mm[d.fixed])


@pytest.fixture(scope="module")
def planar_design(knee):
    poses, g = knee
    return design_markers(planar_start(), g, poses, box_mm=BOX, min_separation_mm=5.0,
                          sigma_px=0.1, iterations=ITER)


def test_design_lowers_the_bound_by_30_percent_within_the_constraints(knee, planar_design):
    poses, g = knee
    d = planar_design
    check_constraints(d, *BOX, 5.0)
    assert d.objective == "mean" and not d.fixed.any()
    # The reported SDs are the bound at the returned layouts.
    np.testing.assert_allclose(d.sd_before_mm, out_of_plane_sd(d.initial_markers_mm, poses, g, 0.1))
    np.testing.assert_allclose(d.sd_after_mm, out_of_plane_sd(d.markers_mm, poses, g, 0.1))
    assert d.gain >= 0.30, d.summary()
    assert d.mean_sd_after_mm < 0.7 * d.mean_sd_before_mm
    h = d.history
    for name in ("objective", "mean_sd_mm", "worst_sd_mm", "separation_violation_mm",
                 "overlaps", "penalty_weight", "step_mm"):
        assert getattr(h, name).shape == (ITER,)
    assert h.mean_sd_mm[0] == pytest.approx(d.mean_sd_before_mm)
    assert h.mean_sd_mm[-1] < 0.75 * h.mean_sd_mm[0]
    assert np.all(np.diff(h.penalty_weight) > 0)
    assert list(h.as_columns())[0] == "iteration"
    assert "gain" in d.summary()


@pytest.mark.slow
def test_gain_is_confirmed_by_monte_carlo_with_the_solver(knee, planar_design):
    poses, g = knee
    check = verify_design(planar_design, g, poses, trials=100, seed=3)
    assert check.before.num_failed == 0 and check.after.num_failed == 0
    # The solver's errors follow the bound for both layouts (4 standard errors).
    for mc, sd in ((check.before, planar_design.sd_before_mm),
                   (check.after, planar_design.sd_after_mm)):
        assert abs(mc.rmse[5] - sd.mean()) < 4 * mc.standard_error[5]
    assert check.gain - 3 * check.gain_standard_error >= 0.30, check


def test_crowded_start_fixed_beads_and_repair(knee):
    poses, g = knee
    rng = np.random.default_rng(4)
    start = rng.uniform(-3, 3, (8, 3))  # every pair closer than the 5 mm separation
    start[0], start[1] = [-15.0, 10.0, 5.0], [15.0, -10.0, -5.0]
    d = design_markers(start, g, poses, box_mm=BOX, min_separation_mm=5.0, sigma_px=0.1,
                       fixed=[0, 1], iterations=ITER)
    check_constraints(d, *BOX, 5.0)
    assert d.fixed.tolist() == [True, True] + [False] * 6
    assert d.history.separation_violation_mm[0] > 3.0
    assert d.history.separation_violation_mm[-1] < 0.05
    assert d.repair_shift_mm < 0.5  # the penalties did nearly all of the work
    mask = np.zeros(8, bool)
    mask[[0, 1]] = True
    d2 = design_markers(start, g, poses, box_mm=BOX, min_separation_mm=5.0, sigma_px=0.1,
                        fixed=mask, iterations=ITER)
    np.testing.assert_array_equal(d2.markers_mm, d.markers_mm)


def test_overlapping_projections_are_pulled_apart(knee):
    # The knee view looks along the body's x axis: beads that differ only in x overlap.
    poses, g = knee
    start = planar_start(seed=2)
    start[1] = start[0] + np.array([10.0, 0.0, 0.0])
    start[1, 0] = np.clip(start[1, 0], -20, 20)
    if abs(start[1, 0] - start[0, 0]) < 6:
        start[1, 0] = start[0, 0] - 10.0
    d = design_markers(start, g, poses, box_mm=BOX, min_separation_mm=5.0, sigma_px=0.1,
                       iterations=ITER)
    assert d.overlaps_before >= len(poses)
    assert d.overlaps_after == 0
    check_constraints(d, *BOX, 5.0)


def test_worst_case_objective(knee):
    poses, g = knee
    d = design_markers(planar_start(seed=5), g, poses, box_mm=BOX, min_separation_mm=5.0,
                       sigma_px=0.1, objective="worst", iterations=ITER)
    check_constraints(d, *BOX, 5.0)
    assert d.objective == "worst"
    assert d.sd_after_mm.max() < 0.7 * d.sd_before_mm.max()
    assert d.gain == pytest.approx(1 - d.sd_after_mm.max() / d.sd_before_mm.max())


def test_reference_point(knee):
    poses, g = knee
    ref = np.array([0.0, 30.0, 40.0])
    d = design_markers(planar_start(), g, poses, box_mm=BOX, min_separation_mm=5.0,
                       sigma_px=0.1, iterations=ITER, reference_mm=ref)
    np.testing.assert_allclose(d.reference_mm, ref)
    np.testing.assert_allclose(d.sd_after_mm, out_of_plane_sd(d.markers_mm, poses, g, 0.1,
                                                              reference_mm=ref))
    np.testing.assert_allclose(d.sd_before_mm, out_of_plane_sd(
        d.initial_markers_mm, poses, g, 0.1, reference_mm=ref))
    assert d.gain >= 0.30
    check_constraints(d, *BOX, 5.0)


def test_sigma_scales_the_report_not_the_layout(knee, planar_design):
    poses, g = knee
    d = design_markers(planar_start(), g, poses, box_mm=BOX, min_separation_mm=5.0,
                       sigma_px=0.3, iterations=ITER)
    np.testing.assert_allclose(d.markers_mm, planar_design.markers_mm, atol=1e-6)
    np.testing.assert_allclose(d.sd_after_mm, 3 * planar_design.sd_after_mm, rtol=1e-5)


@pytest.mark.parametrize("change, match", [
    (dict(sigma_px=0.0), "sigma_px must be positive"),
    (dict(sigma_px=-0.1), "sigma_px must be positive"),
    (dict(min_separation_mm=0.0), "min_separation_mm must be positive"),
    (dict(markers=np.random.default_rng(0).uniform(-4, 4, (100, 3)), box_mm=(-5 * np.ones(3),
                                                                               5 * np.ones(3))),
     "100 beads cannot be 5 mm apart"),
    (dict(markers=np.c_[np.linspace(-10, 10, 6), np.zeros(6), np.zeros(6)]),
     "degenerate start"),
    (dict(markers=np.zeros((6, 3))), "degenerate start"),
    (dict(markers=planar_start() * 2), "outside box_mm"),
    (dict(markers=np.zeros((3, 3))), "at least 4 beads"),
    (dict(markers=np.zeros((4, 2))), r"shape \(n, 3\)"),
    (dict(objective="median"), "objective must be 'mean' or 'worst'"),
    (dict(fixed=np.ones(8, bool)), "every bead is fixed"),
    (dict(fixed=[9]), "fixed must be"),
    (dict(fixed=np.ones(3, bool)), "boolean fixed mask must have shape"),
    (dict(box_mm=(np.ones(3), -np.ones(3))), "lo <= hi"),
    (dict(iterations=0), "iterations must be a positive integer"),
    (dict(penalty_weights=(10.0, 1.0)), "penalty_weights"),
    (dict(reference_mm=np.zeros(2)), r"reference_mm must be a finite \(3,\) point"),
])
def test_bad_input(knee, change, match):
    poses, g = knee
    kw = dict(markers=planar_start(), box_mm=BOX, min_separation_mm=5.0, sigma_px=0.1,
              iterations=ITER)
    kw.update(change)
    markers = kw.pop("markers")
    with pytest.raises(ValueError, match=match):
        design_markers(markers, g, poses, **kw)


def test_fixed_beads_that_break_the_constraints(knee):
    poses, g = knee
    start = planar_start()
    start[1] = start[0] + 1.0
    with pytest.raises(ValueError, match="fixed beads 0 and 1 are"):
        design_markers(start, g, poses, box_mm=BOX, min_separation_mm=5.0, sigma_px=0.1,
                       fixed=[0, 1])
    with pytest.raises(TypeError, match="poses must be a diffpose.Pose"):
        design_markers(start, g, np.zeros((3, 7)), box_mm=BOX, min_separation_mm=5.0,
                       sigma_px=0.1)


def test_plot_design(planar_design, tmp_path):
    import matplotlib.pyplot as plt

    fig = plot_design(planar_design, path=tmp_path / "d.png")
    assert (tmp_path / "d.png").stat().st_size > 1000
    assert len(fig.axes) == 4
    plt.close(fig)
    with pytest.raises(TypeError, match="Design"):
        plot_design(None)


# --- the command ------------------------------------------------------------------------------

def run_cli(argv):
    parser = argparse.ArgumentParser(prog="diffpose")
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def read_markers(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return np.array([[float(r[c]) for c in ("x_mm", "y_mm", "z_mm")] for r in rows]), \
        np.array([r["fixed"] == "1" for r in rows])


def test_cli_random_start(tmp_path, capsys):
    out = tmp_path / "out"
    code = run_cli(["design", "--random", "8", "--seed", "3", "--knee-poses", "6",
                    "--iterations", str(ITER), "--box", "-20", "20", "--out", str(out)])
    assert code == 0
    text = capsys.readouterr().out
    assert "out-of-plane SD (bound)" in text and "wrote" in text
    markers, fixed = read_markers(out / "markers.csv")
    assert markers.shape == (8, 3) and not fixed.any()
    assert np.all(np.abs(markers) <= 20.0)
    dist = np.linalg.norm(markers[:, None] - markers[None], axis=-1)[np.triu_indices(8, 1)]
    assert dist.min() >= 5.0  # written exactly (repr)
    with open(out / "history.csv", newline="") as f:
        hist = list(csv.DictReader(f))
    assert len(hist) == ITER and "mean_sd_mm" in hist[0]
    assert (out / "design.png").stat().st_size > 1000


def test_cli_body_and_poses_files(tmp_path, knee, capsys):
    poses, _ = knee
    body = tmp_path / "body.csv"
    body.write_text("".join(f"{x:.4f},{y:.4f},{z:.4f}\n" for x, y, z in planar_start()))
    pose_csv = tmp_path / "poses.csv"
    rv, t = np.asarray(poses.rotvec), np.asarray(poses.translation_mm)
    pose_csv.write_text("rx_rad,ry_rad,rz_rad,tx_mm,ty_mm,tz_mm\n" + "".join(
        ",".join(repr(float(v)) for v in np.r_[a, b]) + "\n" for a, b in zip(rv, t, strict=True)))
    out = tmp_path / "o"
    code = run_cli(["design", "--body", str(body), "--poses", str(pose_csv), "--sid", "1100",
                    "--pixel-spacing", "0.2", "--shape", "1000", "1000", "--fixed", "0",
                    "--iterations", str(ITER), "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    markers, fixed = read_markers(out / "markers.csv")
    assert fixed.tolist() == [True] + [False] * 7
    np.testing.assert_allclose(markers[0], np.round(planar_start()[0], 4), atol=1e-6)


@pytest.mark.parametrize("extra, match", [
    (["--sigma", "0"], "sigma_px must be positive"),
    (["--sigma", "-1"], "sigma_px must be positive"),
    (["--random", "100", "--box", "5", "--min-separation", "5"], "cannot be 5 mm apart"),
    (["--random", "3"], "at least 4 beads"),
    (["--box", "1", "2", "3"], "--box takes 1, 2 or 6 numbers"),
    (["--sid", "1000"], "go together"),
    (["--calibration", "missing.json"], "missing.json"),
    (["--poses", "nothere.csv"], "nothere.csv"),
])
def test_cli_bad_input_exits_1(tmp_path, capsys, extra, match):
    argv = ["design", "--knee-poses", "6", "--iterations", str(ITER), "--out",
            str(tmp_path / "o")]
    if "--random" not in extra:
        argv += ["--random", "8"]
    code = run_cli(argv + extra)
    err = capsys.readouterr().err
    assert code == 1
    assert err.startswith("diffpose design: error:") and match in err, err


def test_cli_bad_files(tmp_path, capsys):
    bad_body = tmp_path / "b.csv"
    bad_body.write_text("x,y,z\n1,2,3\n4,five,6\n")
    assert run_cli(["design", "--body", str(bad_body), "--out", str(tmp_path)]) == 1
    assert "line 3: y = 'five' is not a number" in capsys.readouterr().err
    bad_poses = tmp_path / "p.csv"
    bad_poses.write_text("rx_rad,ry_rad\n0,0\n")
    assert run_cli(["design", "--random", "8", "--poses", str(bad_poses), "--out",
                    str(tmp_path)]) == 1
    assert "missing column(s) rz_rad" in capsys.readouterr().err
    degenerate = tmp_path / "line.csv"
    degenerate.write_text("".join(f"{i * 6.0},0,0\n" for i in range(6)))
    assert run_cli(["design", "--body", str(degenerate), "--knee-poses", "6", "--out",
                    str(tmp_path)]) == 1
    assert "degenerate start" in capsys.readouterr().err


def test_repair_meets_the_separation_exactly_and_keeps_fixed_beads():
    from diffpose.analysis._design import _repair

    rng = np.random.default_rng(9)
    x = rng.uniform(-2, 2, (10, 3))
    fixed = np.zeros(10, bool)
    fixed[3] = True
    lo, hi = np.full(3, -10.0), np.full(3, 10.0)
    y = _repair(x, fixed, lo, hi, 5.0)
    d = np.linalg.norm(y[:, None] - y[None], axis=-1)[np.triu_indices(10, 1)]
    assert d.min() >= 5.0
    assert np.all(y >= lo) and np.all(y <= hi)
    np.testing.assert_array_equal(y[3], x[3])
    # Two fixed beads too close cannot be repaired.
    fixed[4] = True
    x[4] = x[3] + 0.1
    assert _repair(x, fixed, lo, hi, 5.0) is None


def test_poses_from_a_track_results_csv(tmp_path, knee):
    from diffpose._cli_design import read_poses_csv

    poses, _ = knee
    rv, t = np.asarray(poses.rotvec), np.asarray(poses.translation_mm)
    lines = ["frame,time_s,body,track_status,rx_rad,ry_rad,rz_rad,tx_mm,ty_mm,tz_mm"]
    for i in range(len(rv)):
        vals = ",".join(repr(float(v)) for v in np.r_[rv[i], t[i]])
        lines.append(f"{i},{i / 30},femur,OK,{vals}")
        lines.append(f"{i},{i / 30},tibia,OK,{vals}")
    lines.append(f"{len(rv)},0.5,femur,LOST,,,,,,")  # an untracked frame
    path = tmp_path / "track.csv"
    path.write_text("\n".join(lines) + "\n")
    femur = read_poses_csv(path, "femur")
    np.testing.assert_allclose(femur.translation_mm, t)
    np.testing.assert_allclose(femur.quaternion_wxyz, poses.quaternion_wxyz, atol=1e-12)
    with pytest.raises(ValueError, match="several bodies"):
        read_poses_csv(path)
    with pytest.raises(ValueError, match="no body 'patella'"):
        read_poses_csv(path, "patella")


def test_flat_box_design_warns_coplanar(tmp_path, knee, capsys):
    """Issue 15 (Low): a flat box gave a coplanar layout without a word."""
    from diffpose import CoplanarMarkersWarning

    poses, geometry = knee
    lo, hi = np.array([-20.0, -20.0, 0.0]), np.array([20.0, 20.0, 0.0])
    start = np.random.default_rng(3).uniform(lo, hi, (8, 3))
    with pytest.warns(CoplanarMarkersWarning, match="nearly coplanar"):
        d = design_markers(start, geometry, poses, box_mm=(lo, hi), min_separation_mm=5.0,
                           sigma_px=0.1, iterations=ITER)
    assert np.all(d.markers_mm[:, 2] == 0.0)
    out = tmp_path / "flat"
    code = run_cli(["design", "--random", "8", "--knee-poses", "6", "--iterations", str(ITER),
                    "--box", "-20", "-20", "0", "20", "20", "0", "--out", str(out)])
    assert code == 0
    err = capsys.readouterr().err
    assert "diffpose design: warning:" in err and "coplanar" in err
    assert (out / "markers.csv").exists()
