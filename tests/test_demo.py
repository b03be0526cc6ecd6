"""diffpose.demo, diffpose.plots and the diffpose command."""

import csv
import dataclasses
import subprocess
import sys

import numpy as np
import pytest

import diffpose as dp
from diffpose import cli, demo
from diffpose.plots import plot_kinematics
from diffpose.simulate import knee_flexion_sequence

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, demo.run_demo(out, cycles=1, verbose=False)


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(line for line in f if not line.startswith("#")))


def test_demo_writes_outputs(demo_run):
    out, summary = demo_run
    assert summary["num_frames"] == 56
    for name in ("knee_cine.dcm", "calibration.json", "femur.csv", "tibia.csv", "initial.csv",
                 "poses.csv", "kinematics.csv", "kinematics.png"):
        assert (out / name).exists(), name
    rows = _rows(out / "kinematics.csv")
    assert len(rows) == 56
    for col in ("time_s", "flexion_deg", "abduction_deg", "rotation_deg", "tx_mm", "ty_mm",
                "tz_mm", "true_flexion_deg", "true_tz_mm", "valid", "tibia_status",
                "femur_status"):
        assert col in rows[0]
    assert {r["femur_status"] for r in rows} == {"OK"}
    assert float(rows[-1]["time_s"]) == pytest.approx(55 / 30)
    true_flex = np.array([float(r["true_flexion_deg"]) for r in rows])
    assert true_flex.max() == pytest.approx(55.0, abs=0.5)
    png = (out / "kinematics.png").read_bytes()
    assert png.startswith(PNG_SIGNATURE) and len(png) > 10_000
    overlays = sorted((out / "overlays").glob("frame_*.png"))
    assert len(overlays) >= 3 and overlays[0].read_bytes().startswith(PNG_SIGNATURE)
    poses = _rows(out / "poses.csv")
    assert len(poses) == 2 * 56 and {p["body"] for p in poses} == {"femur", "tibia"}
    # the DICOM file carries the geometry and timing that the pipeline read back
    rad = dp.io.read_radiographs(out / "knee_cine.dcm")
    assert len(rad) == 56 and rad.geometry_hints.sid_mm == pytest.approx(1100.0)
    assert rad.pixel_spacing_mm == pytest.approx((0.2, 0.2))


def test_demo_accuracy(demo_run):
    _, s = demo_run
    assert s["frames_used"] >= 54
    assert min(s["tracked_fraction"].values()) >= 0.99
    assert max(s["centroid_rms_px"].values()) < 0.1
    assert s["rms_error"]["flexion_deg"] < 0.2
    assert s["rms_error"]["abduction_deg"] < 0.5
    assert s["rms_error"]["rotation_deg"] < 0.5
    for name in ("femur", "tibia"):
        b = s["bodies"][name]
        assert b["status_counts"].get("OK", 0) >= 54
        assert 0.01 < b["sigma_px_estimated"] < 0.15
        # single-plane RSA: out-of-plane is by far the worst direction
        assert b["translation_rms_mm"]["out"] > 5 * b["translation_rms_mm"]["u"]
        # the predicted SD is the right size (the anatomy's fixed centroid bias adds to it)
        assert 0.5 < b["translation_rms_mm"]["out"] / b["predicted_sd_mm"]["out"] < 2.5
    assert "flexion" in s["report"] and "out-of-plane" in s["report"]
    assert "tracked" in s["report"]


def test_summary_excludes_bad_frames():
    seq = knee_flexion_sequence(cycles=1)
    femur_px = seq.femur_px.copy()
    femur_px[10, :5] = np.nan  # 3 visible beads: TOO_FEW_MARKERS
    femur_px[20, 0] += 25.0  # a mislocated bead: HIGH_RESIDUAL
    seq = dataclasses.replace(seq, femur_px=femur_px)
    fits = demo.solve_knee(seq)
    status = np.asarray(fits["femur"].status)
    assert status[10] == dp.Status.TOO_FEW_MARKERS
    assert status[20] == dp.Status.HIGH_RESIDUAL
    summary, est, truth, used = demo.summarize(seq, fits)
    assert summary["frames_excluded"] == 2 and not used[10] and not used[20]
    assert summary["bodies"]["femur"]["frames_excluded"] == 2
    assert summary["bodies"]["tibia"]["frames_excluded"] == 0
    assert np.all(np.isnan(est[10]))
    assert all(np.isfinite(v) for v in summary["rms_error"].values())
    assert summary["rms_error"]["flexion_deg"] < 0.2
    report = demo._format_report(summary, fits)
    assert "TOO_FEW_MARKERS" in report and "HIGH_RESIDUAL" in report


def test_cli_demo(tmp_path, capsys):
    assert cli.main(["demo", "--out", str(tmp_path), "--cycles", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "RMS error" in out and "out-of-plane" in out
    assert (tmp_path / "kinematics.csv").exists() and (tmp_path / "kinematics.png").exists()


def test_cli_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"diffpose {dp.__version__}"


def test_cli_usage_errors(capsys):
    assert cli.main([]) == 2
    with pytest.raises(SystemExit) as exc:
        cli.main(["demo", "--cycles", "0"])
    assert exc.value.code == 2
    assert "--cycles" in capsys.readouterr().err


def test_python_m_diffpose_version():
    r = subprocess.run([sys.executable, "-m", "diffpose", "--version"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"diffpose {dp.__version__}"


def test_plot_kinematics(tmp_path):
    t = np.linspace(0, 1, 20)
    dofs = np.column_stack([np.sin(t), 0 * t, 0.1 * t, t, 2 * t, 20 + 0 * t])
    valid = np.ones(20, bool)
    valid[5] = False
    path = plot_kinematics(t, dofs, dofs, path=tmp_path / "sub" / "k.png", valid=valid)
    with open(path, "rb") as f:
        assert f.read().startswith(PNG_SIGNATURE)


def test_plot_kinematics_bad_input(tmp_path):
    t = np.linspace(0, 1, 20)
    with pytest.raises(ValueError, match=r"dofs must have shape \(T, 6\)"):
        plot_kinematics(t, np.zeros((20, 5)), path=tmp_path / "k.png")
    with pytest.raises(ValueError, match="truth must have shape"):
        plot_kinematics(t, np.zeros((20, 6)), np.zeros((19, 6)), path=tmp_path / "k.png")
    with pytest.raises(ValueError, match="six strings"):
        plot_kinematics(t, np.zeros((20, 6)), labels=("a", "b"), path=tmp_path / "k.png")
