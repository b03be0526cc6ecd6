"""`diffpose solve` and `diffpose.pipeline.solve_points`: poses of named bodies from XMALab
2D points, with XMALab / Autoscoper outputs, checked against a synthetic scene's truth."""

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffpose as dp
from diffpose import cli
from diffpose.calibrate import geometry_from_camera_matrix
from diffpose.io import write_xmalab_points, write_xmalab_points3d, write_xmalab_reference
from diffpose.pipeline import solve_points

T = 120
JAW = ("lowerIncisor", "lowerJawAnt", "LowerRtCanine", "LowerLeftJaw", "LowerLeftMolar")
SKULL = ("SkullAnt", "SkullPost", "SkullLeft", "SkullRight", "SkullTop")
K = np.array([[5500.0, 0.0, 510.0], [0.0, 5500.0, 490.0], [0.0, 0.0, 1.0]])
R_CAM = np.asarray(dp.Pose.from_rotvec(np.array([0.05, -0.08, 0.1]), np.zeros(3))
                   .rotation_matrix())
T_CAM_MM = np.array([20.0, -15.0, 100.0])


def _mayacam(path, scale):
    """A MayaCam 2.0 file with its world in units of `scale` mm."""
    rows = lambda m: "\n".join(",".join(repr(float(x)) for x in r) for r in m)  # noqa: E731
    path.write_text(f"image size\n1000,1000\n\ncamera matrix\n{rows(K)}\n\nrotation\n"
                    f"{rows(R_CAM)}\n\ntranslation\n"
                    + "\n".join(repr(float(x)) for x in T_CAM_MM / scale) + "\n")
    return path


def _scene(seed=0):
    rng = np.random.default_rng(seed)
    geometry = geometry_from_camera_matrix(K, R_CAM, T_CAM_MM, (1000, 1000), None)
    bodies = {"jaw": dp.RigidBody(rng.normal(0, 15, (5, 3)), name="jaw"),
              "skull": dp.RigidBody(rng.normal(0, 20, (5, 3)), name="skull")}
    t = np.arange(T) / 250.0
    # bodies about 600 mm in front of the source along the camera axis
    centre = -R_CAM.T @ T_CAM_MM + R_CAM.T @ np.array([0.0, 0.0, 600.0])
    poses = {}
    for k, name in enumerate(bodies):
        rv = np.stack([0.3 * np.sin(2 * np.pi * 2 * t + k), 0.2 * np.cos(2 * np.pi * t),
                       0.1 * t + 0.2 * k], axis=1)
        tr = centre + np.stack([10 * np.sin(2 * np.pi * t) + 25 * k, 5 * np.cos(3 * t),
                                4 * np.sin(5 * t)], axis=1)
        poses[name] = dp.Pose.from_rotvec(rv, tr)
    pixels = {}
    for name, b in bodies.items():
        world = jax.vmap(lambda p: p.apply(b.markers_mm))(poses[name])  # noqa: B023 (called in this iteration)
        pixels[name] = np.asarray(dp.project(geometry, world)) + rng.normal(0, 0.1, (T, 5, 2))
    pixels["jaw"][7, 1] = np.nan  # one marker not tracked in one frame
    pixels["skull"][30:33] = np.nan  # the skull lost for three frames
    return geometry, bodies, poses, pixels


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("solve")
    geometry, bodies, poses, pixels = _scene()
    px = np.concatenate([pixels["jaw"], pixels["skull"]], axis=1)
    write_xmalab_points(d / "points.csv", px, JAW + SKULL)
    _mayacam(d / "cam1_MayaCam.txt", 10.0)
    _mayacam(d / "cam1_mm.txt", 1.0)
    write_xmalab_reference(d / "jaw_ref.csv", bodies["jaw"], JAW, units="cm")
    write_xmalab_reference(d / "skull_ref.csv", bodies["skull"], SKULL, units="cm")
    return d, geometry, bodies, poses, pixels


def _pose_error(est: dp.Pose, truth: dp.Pose, body, ok):
    """Largest marker-position error (mm) over the OK frames."""
    a = np.asarray(jax.vmap(lambda p: p.apply(body.markers_mm))(est))[ok]
    b = np.asarray(jax.vmap(lambda p: p.apply(body.markers_mm))(truth))[ok]
    return float(np.max(np.linalg.norm(a - b, axis=-1)))


def test_cli_solve_end_to_end(scene, capsys):
    d, geometry, bodies, poses, _ = scene
    out = d / "results"
    args = ["solve", str(d / "points.csv"), "--camera", "1", "--body", f"jaw={d / 'jaw_ref.csv'}",
            "--body", f"skull={d / 'skull_ref.csv'}", "--calibration",
            str(d / "cam1_MayaCam.txt"), "--units", "cm", "--fps", "250", "--out", str(out),
            "--moving", "jaw", "--reference", "skull"]
    assert cli.main(args) == 0
    text = capsys.readouterr().out
    assert "jaw: 5 markers" in text and "kinematics: jaw relative to skull" in text
    for name in ("jaw", "skull"):
        for suffix in ("_poses.csv", "_transforms.csv", "_transforms_sd.csv", ".tra",
                       "_pose.png"):
            assert (out / f"{name}{suffix}").is_file(), name + suffix
    for f in ("kinematics.csv", "kinematics.png", "summary.csv", "run.json"):
        assert (out / f).is_file(), f
    # diffpose poses CSV (mm) against the truth
    with open(out / "jaw_poses.csv", newline="") as f:
        rows = list(csv.DictReader(line for line in f if not line.startswith("#")))
    assert len(rows) == T and rows[1]["time_s"] == "0.004000"
    assert {r["status"] for r in rows} == {"OK"}
    t_est = np.array([[float(r[c]) for c in ("tx_mm", "ty_mm", "tz_mm")] for r in rows])
    np.testing.assert_allclose(t_est, np.asarray(poses["jaw"].translation_mm), atol=2.0)
    assert float(rows[0]["sd_t_out_mm"]) > 3 * float(rows[0]["sd_t_u_mm"])  # single plane
    # XMALab transforms, read by an independent parser: column-major world-from-body, in cm
    m = np.loadtxt(out / "skull_transforms.csv", delimiter=",", skiprows=1)
    assert m.shape == (T, 16)
    mats = m.reshape(T, 4, 4).transpose(0, 2, 1)
    assert np.all(np.isnan(mats[30:33]))  # lost frames are NaN rows, not poses
    ok = np.all(np.isfinite(m), axis=1)
    truth = np.asarray(poses["skull"].as_matrix())
    np.testing.assert_allclose(mats[ok, :3, :3], truth[ok, :3, :3], atol=0.01)
    np.testing.assert_allclose(mats[ok, :3, 3] * 10.0, truth[ok, :3, 3], atol=2.0)
    np.testing.assert_allclose(mats[ok, 3], np.tile([0, 0, 0, 1.0], (ok.sum(), 1)))
    # Autoscoper .tra: one row-major 4x4 per line, cm
    tra = np.loadtxt(out / "skull.tra", delimiter=",").reshape(T, 4, 4)
    np.testing.assert_allclose(tra[ok], mats[ok], atol=1e-9)
    run = json.loads((out / "run.json").read_text())
    assert run["kind"] == "solve" and run["options"]["units"] == "cm"
    assert run["bodies"]["skull"]["status_counts"]["TOO_FEW_MARKERS"] == 3
    assert run["bodies"]["jaw"]["markers"] == list(JAW)
    assert set(run["inputs"]["bodies"]) == {"jaw", "skull"}
    with open(out / "summary.csv", newline="") as f:
        summ = {r["body"]: r for r in csv.DictReader(f)}
    assert summ["skull"]["ok"] == str(T - 3) and summ["jaw"]["frames"] == str(T)
    with open(out / "kinematics.csv", newline="") as f:
        kin = list(csv.DictReader(line for line in f if not line.startswith("#")))
    assert [r["valid"] for r in kin[29:34]] == ["1", "0", "0", "0", "1"]
    assert kin[30]["rot1_deg"] == ""


def test_solve_points_units_frame_rate_and_array_kinds(scene):
    """cm files and mm files give the same poses in mm; the frame rate changes only the times;
    NumPy, JAX and read-only pixels give the same fits."""
    d, geometry, bodies, poses, pixels = scene
    cm = solve_points(d / "points.csv", {"jaw": d / "jaw_ref.csv", "skull": d / "skull_ref.csv"},
                      d / "cam1_MayaCam.txt", units="cm", fps=250)
    write_xmalab_reference(d / "jaw_mm.csv", bodies["jaw"], JAW)
    write_xmalab_reference(d / "skull_mm.csv", bodies["skull"], SKULL)
    mm = solve_points(d / "points.csv", {"jaw": d / "jaw_mm.csv", "skull": d / "skull_mm.csv"},
                      d / "cam1_mm.txt", units="mm", fps=30)
    for n in ("jaw", "skull"):
        np.testing.assert_allclose(np.asarray(cm.fits[n].pose.translation_mm),
                                   np.asarray(mm.fits[n].pose.translation_mm), atol=1e-6,
                                   equal_nan=True)
        assert _pose_error(cm.fits[n].pose, poses[n], bodies[n], np.asarray(cm.fits[n].ok)) < 3
    np.testing.assert_allclose(cm.times_s * 250, mm.times_s * 30)
    px = np.concatenate([pixels["jaw"], pixels["skull"]], axis=1)
    ro = px.copy()
    ro.setflags(write=False)
    spec = {"jaw": (bodies["jaw"], JAW), "skull": (bodies["skull"], SKULL)}
    ref = None
    for arr in (px, jnp.asarray(px), ro):
        s = solve_points((arr, JAW + SKULL), spec, geometry)
        q = np.asarray(s.fits["jaw"].pose.quaternion_wxyz)
        if ref is None:
            ref = q
        np.testing.assert_allclose(q, ref, atol=1e-9)
    assert s.times_s is None and s.moving is None
    t = np.arange(T) / 250.0
    t_ro = t.copy()
    t_ro.setflags(write=False)
    for times in (t, jnp.asarray(t), t_ro):
        s = solve_points((px, JAW + SKULL), {"jaw": spec["jaw"]}, geometry, times_s=times)
        np.testing.assert_allclose(s.times_s, t)
    with pytest.raises(ValueError, match="strictly increasing"):
        solve_points((px, JAW + SKULL), {"jaw": spec["jaw"]}, geometry, times_s=t[::-1])
    with pytest.raises(ValueError, match=r"shape \(120,\)"):
        solve_points((px, JAW + SKULL), {"jaw": spec["jaw"]}, geometry, times_s=t[:5])
    with pytest.raises(ValueError, match=r"pixels must have shape \(T, 10, 2\)"):
        solve_points((px[..., 0], JAW + SKULL), spec, geometry)


def test_body_frame_invariance_and_explicit_names(scene, tmp_path):
    """A reference in another body frame gives the same marker positions in the world; a
    reference whose labels differ from the points file is mapped with FILE:names."""
    d, geometry, bodies, poses, _ = scene
    shift = dp.Pose.from_rotvec(np.array([0.4, -0.3, 1.0]), np.array([30.0, -5.0, 12.0]))
    moved = dp.RigidBody(np.asarray(shift.apply(bodies["jaw"].markers_mm)), name="jaw")
    write_xmalab_reference(tmp_path / "jaw_other.csv", moved, [f"m{i}" for i in range(5)],
                           units="cm")
    s = solve_points(d / "points.csv", {"jaw": (tmp_path / "jaw_other.csv", list(JAW))},
                     d / "cam1_MayaCam.txt", units="cm")
    base = solve_points(d / "points.csv", {"jaw": d / "jaw_ref.csv"}, d / "cam1_MayaCam.txt",
                        units="cm")
    a = np.asarray(jax.vmap(lambda p: p.apply(moved.markers_mm))(s.fits["jaw"].pose))
    b = np.asarray(jax.vmap(lambda p: p.apply(bodies["jaw"].markers_mm))(base.fits["jaw"].pose))
    ok = np.asarray(base.fits["jaw"].ok)
    np.testing.assert_allclose(a[ok], b[ok], atol=1e-5)
    with pytest.raises(ValueError, match="no marker.*'m0'"):
        solve_points(d / "points.csv", {"jaw": tmp_path / "jaw_other.csv"},
                     d / "cam1_MayaCam.txt", units="cm")


def test_bodies_as_marker_names_with_3d_points(scene, tmp_path, capsys):
    """`--body jaw=m1,m2,...` with an XMALab 3D points file: the body frame is the world at the
    first frame where every marker has a position."""
    d, geometry, bodies, poses, _ = scene
    world = {n: np.asarray(jax.vmap(lambda p: p.apply(bodies[n].markers_mm))(poses[n]))  # noqa: B023 (called in this iteration)
             for n in bodies}
    pts3d = np.concatenate([world["jaw"], world["skull"]], axis=1)[:10].copy()
    pts3d[0, 2] = np.nan  # frame 0 incomplete for the jaw: frame 1 defines its frame
    write_xmalab_points3d(tmp_path / "pts3d.csv", pts3d, JAW + SKULL, units="cm")
    out = tmp_path / "out"
    args = ["solve", str(d / "points.csv"), "--body", "jaw=" + ",".join(JAW), "--body",
            f"skull={d / 'skull_ref.csv'}", "--markers3d", str(tmp_path / "pts3d.csv"),
            "--calibration", str(d / "cam1_MayaCam.txt"), "--units", "cm", "--out", str(out),
            "--no-plots"]
    assert cli.main(args) == 0, capsys.readouterr().err
    s = solve_points(d / "points.csv", {"jaw": list(JAW)}, d / "cam1_MayaCam.txt",
                     units="cm", markers3d=tmp_path / "pts3d.csv")
    np.testing.assert_allclose(np.asarray(s.bodies["jaw"].markers_mm), world["jaw"][1],
                               atol=1e-6)
    # the pose at frame 1 is then the identity, and the others move the markers correctly
    est = np.asarray(jax.vmap(lambda p: p.apply(s.bodies["jaw"].markers_mm))(s.fits["jaw"].pose))
    ok = np.asarray(s.fits["jaw"].ok)
    assert np.max(np.linalg.norm(est - world["jaw"], axis=-1)[ok]) < 3.0
    assert not (out / "jaw_pose.png").exists() and (out / "jaw_poses.csv").exists()


def test_solve_bad_input_fails_before_any_output(scene, tmp_path, capsys):
    d, *_ = scene
    out = tmp_path / "o"
    base = ["solve", str(d / "points.csv"), "--body", f"jaw={d / 'jaw_ref.csv'}", "--body",
            f"skull={d / 'skull_ref.csv'}", "--calibration", str(d / "cam1_MayaCam.txt"),
            "--units", "cm", "--out", str(out)]
    cases = [
        (["--camera", "2"], "camera"),
        (["--moving", "jaw"], "--reference"),
        (["--moving", "jaws", "--reference", "skull"], "no body named 'jaws'"),
    ]
    for extra, match in cases:
        assert cli.main(base + extra) == 1, extra
        assert match in capsys.readouterr().err, extra
    with pytest.raises(SystemExit) as exc:  # a usage error: exit code 2
        cli.main(base + ["--units", "inch"])
    assert exc.value.code == 2 and "--units" in capsys.readouterr().err
    with pytest.raises(ValueError, match="units must be one of"):
        solve_points(d / "points.csv", {"jaw": d / "jaw_ref.csv"}, d / "cam1_MayaCam.txt",
                     units="inch")
    bad = base.copy()
    bad[3] = "jaw=lowerIncisor,lowerJawAnt,LowerRtCanine"
    assert cli.main(bad + ["--markers3d", str(d / "points.csv")]) == 1
    assert "at least 4" in capsys.readouterr().err
    bad[3] = "jaw=lowerIncisor,lowerJawAnt,LowerRtCanine,LowerLeftJw,LowerLeftMolar"
    assert cli.main(bad) == 1
    assert "markers3d" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    args = base.copy()
    args[args.index(str(out))] = str(tmp_path / "file")
    assert cli.main(args) == 1
    assert "is a file" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ValueError, match=r"'LowerLeftJw' \(did you mean 'LowerLeftJaw'\?\)"):
        solve_points(d / "points.csv", {"jaw": (d / "jaw_ref.csv", list(JAW[:3]) + [
            "LowerLeftJw", JAW[4]])}, d / "cam1_MayaCam.txt", units="cm")
    with pytest.raises(ValueError, match="fps"):
        solve_points(d / "points.csv", {"jaw": d / "jaw_ref.csv"}, d / "cam1_MayaCam.txt",
                     units="cm", fps=-1.0)
    with pytest.raises(ValueError, match="image_size"):
        dp.io.write_merged_dlts(tmp_path / "dlt.csv", np.arange(1.0, 12.0)[None])
        solve_points(d / "points.csv", {"jaw": d / "jaw_ref.csv"}, tmp_path / "dlt.csv",
                     units="cm")
    assert list(tmp_path.iterdir()) == [tmp_path / "file", tmp_path / "dlt.csv"] or sorted(
        p.name for p in tmp_path.iterdir()) == ["dlt.csv", "file"]


def test_solve_smoothed_from_points(scene):
    d, geometry, bodies, poses, pixels = scene
    s = solve_points(d / "points.csv", {"skull": d / "skull_ref.csv"}, d / "cam1_MayaCam.txt",
                     units="cm", fps=250, smooth=True)
    fit = s.fits["skull"]
    status = np.asarray(fit.status)
    assert np.all(status[:30] == dp.Status.OK) and np.all(status[33:] == dp.Status.OK)
    assert _pose_error(fit.pose, poses["skull"], bodies["skull"], np.asarray(fit.ok)) < 3


def test_solve_then_compare_against_truth(scene, tmp_path, capsys):
    """`diffpose solve`'s poses CSV goes straight into `diffpose compare` against reference
    poses in XMALab's transforms layout (cm)."""
    from diffpose.io import write_xmalab_transforms

    d, geometry, bodies, poses, _ = scene
    out = tmp_path / "res"
    assert cli.main(["solve", str(d / "points.csv"), "--body", f"jaw={d / 'jaw_ref.csv'}",
                     "--calibration", str(d / "cam1_MayaCam.txt"), "--units", "cm", "--fps",
                     "250", "--no-plots", "--out", str(out)]) == 0
    write_xmalab_transforms(tmp_path / "truth.csv", {"jaw": poses["jaw"]}, units="cm")
    capsys.readouterr()
    assert cli.main(["compare", str(out / "jaw_poses.csv"), str(tmp_path / "truth.csv"),
                     "--ref-format", "xmalab", "--units", "cm", "--calibration",
                     str(d / "cam1_MayaCam.txt"), "--out", str(tmp_path / "cmp")]) == 0
    assert (tmp_path / "cmp" / "comparison.csv").is_file()


def test_dlt_and_distorted_points_give_the_mayacam_poses(scene, tmp_path):
    """The same camera as an XMALab MergedDlts file (1-based, v up, world in cm) gives the
    MayaCam poses; points recorded through a lens with the MayaCam file's undistortion
    coefficients, undistorted with points_distorted=True, give the poses of the ideal ones."""
    import cv2

    from diffpose.calibrate import geometry_to_dlt

    d, geometry, bodies, poses, pixels = scene
    spec = {"jaw": d / "jaw_ref.csv"}
    base = solve_points(d / "points.csv", spec, d / "cam1_MayaCam.txt", units="cm")
    c = np.asarray(geometry_to_dlt(geometry, origin="bottom_left_1"), np.float64)
    c[[0, 1, 2, 4, 5, 6, 8, 9, 10]] *= 10.0  # world in cm
    # camera 1 of a two-camera file (camera picks the DLT column and the points' columns)
    dp.io.write_merged_dlts(tmp_path / "MergedDlts.csv", np.stack([c, c * 0 + 1.0]))
    s = solve_points(d / "points.csv", spec, tmp_path / "MergedDlts.csv", units="cm",
                     camera=1, image_size=(1000, 1000))
    ok = np.asarray(base.fits["jaw"].ok)
    a = np.asarray(jax.vmap(lambda p: p.apply(bodies["jaw"].markers_mm))(base.fits["jaw"].pose))
    b = np.asarray(jax.vmap(lambda p: p.apply(bodies["jaw"].markers_mm))(s.fits["jaw"].pose))
    np.testing.assert_allclose(b[ok], a[ok], atol=1e-3)
    # a lens: distort the ideal pixels with OpenCV's model, write the coefficients
    coeffs = np.array([-20.0, 500.0, 0.002, -0.001, 0.0, 0.0, 0.0, 0.0])
    text = (d / "cam1_MayaCam.txt").read_text() + "\nundistortion\n" + "\n".join(
        repr(float(x)) for x in coeffs) + "\n"
    (tmp_path / "lens_MayaCam.txt").write_text(text)
    ideal = pixels["jaw"]
    good = np.all(np.isfinite(ideal), axis=-1)
    norm = cv2.undistortPoints(ideal[good].reshape(-1, 1, 2), K, None).reshape(-1, 3 - 1)
    rays = np.concatenate([norm, np.ones((len(norm), 1))], axis=1)
    dist_px, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, coeffs)
    recorded = np.full_like(ideal, np.nan)
    recorded[good] = dist_px.reshape(-1, 2)
    assert np.nanmax(np.abs(recorded - ideal)) > 2.0  # the lens matters
    s_ideal = solve_points((ideal, JAW), {"jaw": (bodies["jaw"], JAW)}, geometry)
    s_dist = solve_points((recorded, JAW), {"jaw": d / "jaw_ref.csv"},
                          tmp_path / "lens_MayaCam.txt", units="cm", points_distorted=True)
    a = np.asarray(jax.vmap(lambda p: p.apply(bodies["jaw"].markers_mm))(s_ideal.fits["jaw"].pose))
    b = np.asarray(jax.vmap(lambda p: p.apply(bodies["jaw"].markers_mm))(s_dist.fits["jaw"].pose))
    np.testing.assert_allclose(b[ok], a[ok], atol=1e-3)
    # without the flag the points are taken as undistorted: visibly different poses
    s_raw = solve_points((recorded, JAW), {"jaw": d / "jaw_ref.csv"},
                         tmp_path / "lens_MayaCam.txt", units="cm")
    c = np.asarray(jax.vmap(lambda p: p.apply(bodies["jaw"].markers_mm))(s_raw.fits["jaw"].pose))
    assert np.nanmax(np.abs(c - a)) > 0.1
