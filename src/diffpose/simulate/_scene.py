"""Scenes for the renderer: `SceneBody` (spheres moving with a pose), `BeadTruth`, and the
NumPy geometry / pose-interpolation helpers the renderer shares with the cines.

Conventions: mm, radians, seconds; pixels `(u, v)` = (column, row), the centre of the
top-left pixel at (0, 0); poses world-from-body.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..geometry import Pose, RigidBody, XrayGeometry
from ._anatomy import Capsule, knee_anatomy
from ._imaging import ImagingParams
from ._knee import KneeSequence


@dataclasses.dataclass(frozen=True)
class SceneBody:
    """One body in a scene: beads (spheres) that move with a pose, and optional anatomy.

    Attributes:
        name: the key of this body's truth.
        markers_mm: `(n,3)` bead centres in the body frame (any `n ≥ 1`; a `RigidBody`
            needs 4, a stylus tip or an occluding ball does not).
        radius_mm: `(n,)` bead radii, mm (a scalar: the same for all).
        pose: world-from-body `Pose`, batched over the `T` frames (or unbatched: static).
        mu_per_mm: `(n,)` bead attenuation per mm (a scalar: the same for all), or `None` for
            `ImagingParams.bead_mu_per_mm`.
        anatomy: background `Capsule`s in the body frame, moving with it.
        occluder: its beads hide the beads of other bodies behind them (e.g. a metal ball):
            such beads are flagged not visible in the truth.

    Build with `SceneBody.of(body, pose, ...)` from a `RigidBody`.
    """

    name: str
    markers_mm: np.ndarray
    radius_mm: np.ndarray | float  # a scalar is broadcast to (n,)
    pose: Pose
    mu_per_mm: np.ndarray | float | None = None
    anatomy: tuple[Capsule, ...] = ()
    occluder: bool = False

    def __post_init__(self):
        m = np.asarray(self.markers_mm, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or m.shape[0] < 1 or not np.all(np.isfinite(m)):
            raise ValueError(f"SceneBody {self.name!r}: markers_mm must be finite (n, 3), n ≥ 1; "
                             f"got shape {m.shape}.")
        r = np.broadcast_to(np.asarray(self.radius_mm, dtype=np.float64), (m.shape[0],)).copy()
        if not np.all(np.isfinite(r)) or np.any(r <= 0):
            raise ValueError(f"SceneBody {self.name!r}: radius_mm must be positive.")
        object.__setattr__(self, "markers_mm", m)
        object.__setattr__(self, "radius_mm", r)
        if self.mu_per_mm is not None:
            mu = np.broadcast_to(np.asarray(self.mu_per_mm, dtype=np.float64),
                                 (m.shape[0],)).copy()
            if not np.all(np.isfinite(mu)) or np.any(mu < 0):
                raise ValueError(f"SceneBody {self.name!r}: mu_per_mm must be non-negative.")
            object.__setattr__(self, "mu_per_mm", mu)
        if not isinstance(self.pose, Pose):
            raise TypeError(f"SceneBody {self.name!r}: pose must be a Pose; got "
                            f"{type(self.pose).__name__}.")
        if len(self.pose.batch_shape) > 1:
            raise ValueError(f"SceneBody {self.name!r}: pose must be batched over frames (T,) "
                             f"or unbatched; got batch shape {self.pose.batch_shape}.")
        anatomy = tuple(self.anatomy)
        if not all(isinstance(c, Capsule) for c in anatomy):
            raise TypeError(f"SceneBody {self.name!r}: anatomy must be Capsule objects.")
        object.__setattr__(self, "anatomy", anatomy)

    @classmethod
    def of(cls, body: RigidBody, pose: Pose, *, mu_per_mm=None, anatomy=(), occluder=False,
           name: str | None = None) -> "SceneBody":
        """From a `RigidBody` (its markers and radii) and its pose(s)."""
        if not isinstance(body, RigidBody):
            raise TypeError(f"SceneBody.of: body must be a RigidBody; got {type(body).__name__}.")
        return cls(name if name is not None else body.name, np.asarray(body.markers_mm),
                   np.asarray(body.radius_mm), pose, mu_per_mm, tuple(anatomy), occluder)

    @property
    def num_frames(self) -> int | None:
        return self.pose.batch_shape[0] if self.pose.batch_shape else None


@dataclasses.dataclass(frozen=True)
class BeadTruth:
    """The truth of one body's beads in a rendered sequence (see the module docstring).

    Attributes:
        centres_px: `(T,n,2)` projected bead centres at the frame times (distorted where the
            imaging has an intensifier distortion), pixels `(u, v)`.
        radius_px: `(T,n)` projected (magnified) bead radius `r f / z`, pixels (before any
            intensifier distortion, which locally stretches it by a few percent).
        visible: `(T,n)` the whole bead disc lies on the detector (and inside the circular
            field), in front of the source, and no occluder covers any part of it.
        overlapped: `(T,n)` the bead's disc touches another (non-occluder) bead's disc.
    """

    centres_px: np.ndarray
    radius_px: np.ndarray
    visible: np.ndarray
    overlapped: np.ndarray


# NumPy SO(3) exp/log for the renderer's sub-exposure poses: the same maths as
# `geometry.so3`, kept on the host because eager JAX calls compile their small operations
# for every new sequence length (measured: ~1.5 s per length, against ~0.1 ms here).
def _so3_exp(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0, (1.0 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a * k + b * (k @ k)


def _so3_log(r: np.ndarray) -> np.ndarray:
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = np.arccos(cos)
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                  r[..., 1, 0] - r[..., 0, 1]], -1)
    small = th < 1e-6
    scale = np.where(small, 0.5 + th ** 2 / 12.0, th / (2.0 * np.sin(np.where(small, 1.0, th))))
    return scale[..., None] * v


def _geometry_np(geometry: XrayGeometry) -> dict:
    g: dict[str, Any] = {
        "source": np.asarray(geometry.source_mm, dtype=np.float64),
        "origin": np.asarray(geometry.detector_origin_mm, dtype=np.float64),
        "u": np.asarray(geometry.detector_u, dtype=np.float64),
        "v": np.asarray(geometry.detector_v, dtype=np.float64),
        "spacing": np.asarray(geometry.pixel_spacing_mm, dtype=np.float64),
        "frame": np.asarray(geometry.detector_frame(), dtype=np.float64),
        "pp": np.asarray(geometry.principal_point_px, dtype=np.float64),
        "focal_uv": np.asarray(geometry.focal_length_px(), dtype=np.float64),
    }
    g["focal_px"] = float(np.mean(g["focal_uv"]))
    return g


def _pose_arrays(pose: Pose, num_frames: int):
    m = np.asarray(pose.as_matrix(), dtype=np.float64)
    if m.ndim == 2:
        m = np.broadcast_to(m, (num_frames, 4, 4))
    return m[:, :3, :3], m[:, :3, 3]


def _sub_exposure_poses(rot, trans, times_s, offsets_s):
    """Poses at `times_s[k] + offsets_s[j]`: `(rot (T,S,3,3), trans (T,S,3))`.

    Velocity between frame `k` and its neighbour on the side of the offset (the other side at
    the ends of the sequence); rotation along the geodesic, translation linear.
    """
    t_count = rot.shape[0]
    s_count = offsets_s.shape[0]
    if t_count == 1 or np.all(offsets_s == 0):
        return (np.broadcast_to(rot[:, None], (t_count, s_count, 3, 3)),
                np.broadcast_to(trans[:, None], (t_count, s_count, 3)))
    idx = np.arange(t_count)
    fwd = np.where(idx < t_count - 1, idx + 1, idx - 1)
    bwd = np.where(idx > 0, idx - 1, idx + 1)
    out_r = np.empty((t_count, s_count, 3, 3))
    out_t = np.empty((t_count, s_count, 3))
    for side, nb in ((1, fwd), (-1, bwd)):
        dt = times_s[nb] - times_s
        w = _so3_log(np.einsum("tji,tjk->tik", rot, rot[nb])) / dt[:, None]
        v = (trans[nb] - trans) / dt[:, None]
        sel = np.flatnonzero(offsets_s >= 0) if side == 1 else np.flatnonzero(offsets_s < 0)
        for j in sel:
            d = offsets_s[j]
            out_r[:, j] = rot @ _so3_exp(w * d)
            out_t[:, j] = trans + v * d
    return out_r, out_t


def _as_scene(scene, params: ImagingParams) -> tuple[list[SceneBody], np.ndarray | None]:
    times = None
    if isinstance(scene, KneeSequence):
        anatomy = knee_anatomy() if params.background == "anatomy" else {}
        items = [SceneBody.of(scene.femur, scene.femur_pose, anatomy=anatomy.get("femur", ())),
                 SceneBody.of(scene.tibia, scene.tibia_pose, anatomy=anatomy.get("tibia", ()))]
        return items, np.asarray(scene.times_s, dtype=np.float64)
    if isinstance(scene, (SceneBody, tuple)) and not (
            isinstance(scene, tuple) and scene and isinstance(scene[0], (SceneBody, tuple))):
        scene = [scene]
    if not isinstance(scene, Sequence) or isinstance(scene, str) or len(scene) == 0:
        raise TypeError("render_frames: scene must be a KneeSequence or a non-empty list of "
                        "SceneBody / (RigidBody, Pose) pairs.")
    items = []
    for item in scene:
        if isinstance(item, SceneBody):
            items.append(item)
        elif (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], RigidBody)
              and isinstance(item[1], Pose)):
            items.append(SceneBody.of(item[0], item[1]))
        else:
            raise TypeError("render_frames: each scene item must be a SceneBody or a "
                            f"(RigidBody, Pose) pair; got {type(item).__name__}.")
    names = [b.name for b in items]
    if len(set(names)) != len(names):
        raise ValueError(f"render_frames: body names must be unique (they key the truth); got "
                         f"{names}. Give each RigidBody a name.")
    return items, times
