"""Sparse rigid bodies: marker (bead) centres in the body's own frame."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.core
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike
from scipy.spatial import cKDTree  # pyright: ignore[reportAttributeAccessIssue]


class CoplanarMarkersWarning(UserWarning):
    """The markers of a body lie close to a plane: poses may be ambiguous (mirror solutions)."""


class RigidBody(eqx.Module):
    """A sparse object: `markers_mm (n,3)` bead centres in its own frame, `radius_mm`.

    Preconditions, checked at construction on concrete inputs:

    - at least 4 markers (fewer leave the single-view pose undetermined, thesis §2.2.2 (i));
    - all coordinates finite;
    - not collinear (a line of beads leaves the rotation about it undetermined);
    - no two markers at the same place (exact or near duplicates, closer than 1e-9 of the
      layout's spread): they would project to one blob, could never be detected separately
      and would count twice in the solvers' four-marker minimum, so they raise `ValueError`
      rather than being merged silently.

    `radius_mm` is a scalar (every bead) or one radius per marker `(n,)`.

    A layout whose out-of-plane spread is below `coplanar_tolerance` (ratio of the smallest
    to the largest principal extent, default 0.05) raises a `CoplanarMarkersWarning`: such
    bodies have mirror-ambiguous poses; the solvers then flag `AMBIGUOUS` frames.
    """

    markers_mm: jnp.ndarray
    radius_mm: jnp.ndarray
    name: str = eqx.field(static=True)

    def __init__(self, markers_mm, radius_mm: ArrayLike | Sequence[float] = 0.5, name: str = "",
                 *, coplanar_tolerance=0.05):
        m = jnp.asarray(markers_mm)
        if not jnp.issubdtype(m.dtype, jnp.floating):
            m = m.astype(jnp.result_type(float))
        if m.ndim != 2 or m.shape[-1] != 3:
            raise ValueError(f"RigidBody {name!r}: markers_mm must have shape (n, 3); got "
                             f"{m.shape}.")
        n = m.shape[0]
        if n < 4:
            raise ValueError(f"RigidBody {name!r}: a body needs at least 4 markers for a "
                             f"single-view pose; got {n}.")
        if np.ndim(radius_mm) == 0 or np.shape(radius_mm) == (1,):
            r = jnp.broadcast_to(jnp.reshape(jnp.asarray(radius_mm, dtype=m.dtype), ()), (n,))
        elif np.shape(radius_mm) == (n,):
            r = jnp.asarray(radius_mm, dtype=m.dtype)
        else:
            raise ValueError(f"RigidBody {name!r}: radius_mm must be a scalar or have shape "
                             f"({n},) (one radius per marker); got shape "
                             f"{np.shape(radius_mm)}.")
        self.markers_mm = m
        self.radius_mm = r
        self.name = str(name)
        if isinstance(m, jax.core.Tracer) or isinstance(r, jax.core.Tracer):
            return
        mm = np.asarray(m, dtype=np.float64)
        if not np.all(np.isfinite(mm)):
            raise ValueError(f"RigidBody {name!r}: markers_mm contains NaN or inf.")
        if not np.all(np.isfinite(np.asarray(r))) or np.any(np.asarray(r) <= 0):
            raise ValueError(f"RigidBody {name!r}: radius_mm must be positive and finite.")
        sv = np.linalg.svd(mm - mm.mean(0), compute_uv=False)
        pairs = sorted(cKDTree(mm).query_pairs(1e-9 * sv[0])) if sv[0] > 0 else []
        if pairs:
            listed = ", ".join(f"{a} and {b}" for a, b in pairs[:5])
            raise ValueError(f"RigidBody {name!r}: markers {listed} coincide (duplicated "
                             "rows?); two beads at one place project to one blob and cannot be "
                             "told apart. Remove the duplicates.")
        if sv[0] <= 0 or sv[1] / sv[0] < 1e-6:
            raise ValueError(f"RigidBody {name!r}: the markers are collinear (or coincide); "
                             "the rotation about their line cannot be measured.")
        if sv[2] / sv[0] < coplanar_tolerance:
            warnings.warn(
                f"RigidBody {name!r}: the markers are nearly coplanar (out-of-plane spread "
                f"{sv[2] / sv[0]:.3f} of the in-plane spread); poses may have mirror "
                "ambiguities, which the solvers flag as AMBIGUOUS.",
                CoplanarMarkersWarning,
                stacklevel=2,
            )

    @property
    def num_markers(self) -> int:
        return self.markers_mm.shape[0]

    def subset(self, indices, name: str | None = None) -> "RigidBody":
        """A body made of some of this body's markers (e.g. 4 of 8 beads, thesis §3.2.5)."""
        idx = np.asarray(indices)
        return RigidBody(self.markers_mm[idx], self.radius_mm[idx],
                         name=self.name if name is None else name)
