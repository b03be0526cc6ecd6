"""The files `solve_points` (`diffpose solve`) writes into its run folder: per body the diffpose
poses CSV, the XMALab transforms and their SDs, the `.tra` file and the pose plot; the relative
kinematics (CSV and plot) and the summary CSV. (`run.json` is committed by `solve_points`.)"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ._outputs import PLOT_LOCK, RunFolder, atomic_file, atomic_path
from .geometry import Pose

if TYPE_CHECKING:
    from ._solve_points import PointsSolution


# --- outputs -------------------------------------------------------------------------------------
def _fmt_table(table: np.ndarray, fmt: str) -> list[str]:
    """Each row of a float table as comma-separated `fmt` numbers, non-finite values empty.
    (One `%` per row: ~20x faster than formatting value by value, which matters at 10,000
    frames.)"""
    table = np.where(np.isfinite(table), table, np.nan)
    row = ",".join([fmt] * table.shape[1])
    return [(row % tuple(r)).replace("nan", "") for r in table.tolist()]


def _write_poses_csv(path, fit, geometry, names, times_s) -> None:
    """diffpose's per-body poses CSV: frame, time, status, pose (rotation vector rad,
    translation mm, quaternion wxyz), SDs on the detector axes (deg, mm), RMS, markers used."""
    from .estimate import Status

    sd = fit.std_detector(geometry)
    pose = fit.pose
    num = np.column_stack([np.asarray(pose.rotvec), np.asarray(pose.translation_mm),
                           np.asarray(pose.quaternion_wxyz),
                           *(np.degrees(sd[k]) for k in ("rot_u", "rot_v", "rot_out")),
                           *(sd[k] for k in ("t_u", "t_v", "t_out")),
                           np.asarray(fit.rms_px)])
    cells = _fmt_table(num, "%.6f")
    status = [Status(int(c)).name for c in np.asarray(fit.status)]
    visible = np.asarray(fit.num_visible).astype(int)
    header = ["frame", "time_s", "status", "rx_rad", "ry_rad", "rz_rad", "tx_mm", "ty_mm",
              "tz_mm", "qw", "qx", "qy", "qz", "sd_rot_u_deg", "sd_rot_v_deg", "sd_rot_out_deg",
              "sd_t_u_mm", "sd_t_v_mm", "sd_t_out_mm", "rms_px", "num_markers"]
    with atomic_file(path) as f:
        f.write(f"# markers: {' '.join(names)}; world-from-body, mm and rad; SDs on the "
                "detector axes (u, v, out-of-plane)\n")
        f.write(",".join(header) + "\n")
        lines = []
        for i, row in enumerate(cells):
            t = "" if times_s is None else f"{times_s[i]:.6f}"
            lines.append(f"{i},{t},{status[i]},{row},{visible[i]}\n")
        f.write("".join(lines))


def _ok_pose(fit) -> Pose:
    """The fit's poses with every non-OK frame NaN (files without a status column)."""
    ok = np.asarray(fit.ok)[:, None]
    q = np.where(ok, np.asarray(fit.pose.quaternion_wxyz), np.nan)
    t = np.where(ok, np.asarray(fit.pose.translation_mm), np.nan)
    return Pose(q, t)


def _write_kinematics(path, dofs, valid, times_s, moving, reference, sequence, statuses):
    header = ["frame", "time_s", "rot1_deg", "rot2_deg", "rot3_deg", "tx_mm", "ty_mm", "tz_mm",
              "valid", f"{moving}_status", f"{reference}_status"]
    cells = _fmt_table(np.where(valid[:, None], dofs, np.nan), "%.6f")
    with atomic_file(path) as f:
        f.write(f"# {moving} relative to {reference}: Cardan '{sequence}' angles (deg), "
                f"translation along {reference}'s axes (mm); valid = both bodies OK (other "
                "frames are left empty)\n")
        f.write(",".join(header) + "\n")
        f.write("".join(
            f"{i},{'' if times_s is None else f'{times_s[i]:.6f}'},{r},"
            f"{int(valid[i])},{statuses[moving][i]},{statuses[reference][i]}\n"
            for i, r in enumerate(cells)))


def _write_summary(path, sol: PointsSolution, geometry) -> None:
    from .estimate import Status

    codes = [s.name for s in Status]
    header = ["body", "markers", "frames", *(c.lower() for c in codes), "sigma_px",
              "median_sd_t_u_mm", "median_sd_t_v_mm", "median_sd_t_out_mm",
              "median_sd_rot_out_deg", "median_rms_px"]
    with atomic_file(path) as f:
        f.write(",".join(header) + "\n")
        for n, fit in sol.fits.items():
            counts = sol.status_counts()[n]
            ok = np.asarray(fit.ok)
            sd = fit.std_detector(geometry)

            def med(x):
                x = np.asarray(x)[ok]  # noqa: B023 (called in this iteration)
                return f"{np.median(x):.6g}" if x.size else ""

            f.write(",".join([n, str(len(sol.markers[n])), str(sol.num_frames),
                              *(str(counts.get(c, 0)) for c in codes),
                              f"{float(fit.sigma_px):.6g}", med(sd["t_u"]), med(sd["t_v"]),
                              med(sd["t_out"]), med(np.degrees(sd["rot_out"])),
                              med(fit.rms_px)]) + "\n")


def _tra_units(units):
    return units.strip().lower() if units.strip().lower() in ("mm", "cm") else "mm"


def _write_outputs(run: RunFolder, sol: PointsSolution, units: str, sequence: str,
                   plots: bool) -> dict:
    from .estimate import Status
    from .io import write_pose_sd, write_tra, write_xmalab_transforms

    rel = {}
    times = sol.times_s
    for n, fit in sol.fits.items():
        _write_poses_csv(run.path(f"{n}_poses.csv"), fit, sol.geometry, sol.markers[n], times)
        write_xmalab_transforms(run.path(f"{n}_transforms.csv"), {n: _ok_pose(fit)},
                                units=units)
        write_pose_sd(run.path(f"{n}_transforms_sd.csv"), {n: fit}, sol.geometry, units=units)
        write_tra(run.path(f"{n}.tra"), {n: _ok_pose(fit)}, units=_tra_units(units))
        rel.update({f"{n}_poses": f"{n}_poses.csv", f"{n}_transforms": f"{n}_transforms.csv",
                    f"{n}_transforms_sd": f"{n}_transforms_sd.csv", f"{n}_tra": f"{n}.tra"})
        if plots:
            from .plots import plot_pose_uncertainty

            t = times if times is not None else np.arange(sol.num_frames, dtype=float)
            with PLOT_LOCK, atomic_path(run.path(f"{n}_pose.png")) as tmp:
                plot_pose_uncertainty(t, fit, sol.geometry, tmp,
                                      title=f"{n}: pose on the detector axes, ±2 SD")
            rel[f"{n}_pose_png"] = f"{n}_pose.png"
    if sol.moving is not None:
        statuses = {n: [Status(int(c)).name for c in np.asarray(f.status)]
                    for n, f in sol.fits.items()}
        _write_kinematics(run.path("kinematics.csv"), sol.kinematics, sol.kinematics_valid,
                          times, sol.moving, sol.reference, sequence, statuses)
        rel["kinematics"] = "kinematics.csv"
        if plots:
            from .plots import plot_kinematics

            t = times if times is not None else np.arange(sol.num_frames, dtype=float)
            labels = (f"rotation 1 ({sequence[0]})", f"rotation 2 ({sequence[1]})",
                      f"rotation 3 ({sequence[2]})", "t_x", "t_y", "t_z")
            with PLOT_LOCK, atomic_path(run.path("kinematics.png")) as tmp:
                plot_kinematics(t, sol.kinematics, None, labels, tmp, degrees=True,
                                valid=sol.kinematics_valid,
                                title=f"{sol.moving} relative to {sol.reference}")
            rel["kinematics_png"] = "kinematics.png"
    _write_summary(run.path("summary.csv"), sol, sol.geometry)
    rel["summary"] = "summary.csv"
    return rel
