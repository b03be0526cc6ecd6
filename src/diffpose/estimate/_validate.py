"""Checks at the API boundary: wrong shapes, types and settings raise here, with a message that
says what to do; data problems inside a batch become per-frame statuses instead."""

from __future__ import annotations

from typing import Any, Literal, overload

import jax
import jax.core
import jax.numpy as jnp
import numpy as np

from ..geometry import Pose, RigidBody, XrayGeometry
from ._residuals import visibility


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def compute_dtype(dtype):
    """The float precision the solvers compute in for inputs of `dtype`.

    float32 and float64 are kept (float64 only where x64 is enabled, JAX's rule); integers,
    and floats narrower than 32 bits (float16, bfloat16: 11 significant bits cannot hold a
    pixel coordinate of a 1000-pixel image to 0.1 px, and optimistix' branches reject them),
    are promoted to the default float dtype `jnp.result_type(float)` (float64 unless x64 is
    disabled).
    """
    dt = jnp.dtype(dtype)
    if jnp.issubdtype(dt, jnp.floating) and dt.itemsize >= 4:
        return jnp.result_type(dt)  # float64 → float32 when x64 is off
    return jnp.result_type(float)


def as_float_array(x, name: str, dtype=None):
    """`x` as a floating JAX array in the solvers' precision (`compute_dtype`), or a
    TypeError naming `name` (strings, booleans, complex or object arrays)."""
    if isinstance(x, (list, tuple)):
        try:
            x = np.asarray(x)
        except ValueError:
            raise TypeError(f"{name} must be a rectangular array of numbers (ragged nested "
                            "lists given).") from None
    if not hasattr(x, "dtype") or not hasattr(x, "shape"):
        raise TypeError(f"{name} must be an array; got {type(x).__name__}.")
    try:
        kind = np.dtype(x.dtype)
    except TypeError:  # JAX-only dtypes (bfloat16 is a NumPy extension type, so it passes)
        kind = None
    if kind is None or kind == np.bool_ or not (jnp.issubdtype(kind, jnp.floating)
                                                 or jnp.issubdtype(kind, jnp.integer)):
        raise TypeError(f"{name} must hold real numbers; got dtype {x.dtype}.")
    arr = jnp.asarray(x)
    return arr.astype(compute_dtype(arr.dtype) if dtype is None else dtype)


@overload
def check_positive_scalar(value, name: str, allow_none: Literal[False]) -> Any: ...


@overload
def check_positive_scalar(value, name: str, allow_none: bool = True) -> Any | None: ...


def check_positive_scalar(value, name: str, allow_none: bool = True):
    if value is None:
        if allow_none:
            return None
        raise ValueError(f"{name} is required.")
    if _is_traced(value):
        return value
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a positive number; got {value!r}.") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be positive and finite; got {value!r}.")
    return v


def check_inputs(body, pixels, geometry, *, mask, init, sigma_px, max_steps, gn_steps,
                 max_rms_px):
    """Validate solver inputs. Returns `(pixels (T,n,2), visible (T,n), init)`."""
    if not isinstance(body, RigidBody):
        raise TypeError(f"body must be a diffpose.RigidBody; got {type(body).__name__}.")
    if not isinstance(geometry, XrayGeometry):
        raise TypeError(f"geometry must be a diffpose.XrayGeometry; got "
                        f"{type(geometry).__name__}.")
    n = body.num_markers
    px = as_float_array(pixels, "pixels")
    if px.ndim != 3 or px.shape[1:] != (n, 2):
        raise ValueError(f"pixels must have shape (T, {n}, 2) for body {body.name!r} with {n} "
                         f"markers; got {px.shape}. Put NaN where a marker is not visible.")
    if px.shape[0] == 0:
        raise ValueError("pixels is an empty sequence (T = 0): there is nothing to solve.")
    if mask is not None:
        m = jnp.asarray(mask)
        if m.shape != px.shape[:2]:
            raise ValueError(f"mask must have shape {px.shape[:2]} (frames, markers); got "
                             f"{m.shape}.")
        if not (m.dtype == jnp.bool_ or jnp.issubdtype(m.dtype, jnp.integer)):
            raise TypeError(f"mask must be boolean (True = visible); got dtype {m.dtype}.")
        mask = m.astype(bool)
    visible = visibility(px, mask)
    if init is not None:
        if not isinstance(init, Pose):
            raise TypeError(f"init must be a diffpose.Pose; got {type(init).__name__}.")
        if init.batch_shape not in ((), (px.shape[0],)):
            raise ValueError(f"init must be one Pose or a batch of {px.shape[0]} poses; got "
                             f"batch shape {init.batch_shape}.")
        if not _is_traced(init.translation_mm) and not bool(
                jnp.all(jnp.isfinite(init.translation_mm))
                & jnp.all(jnp.isfinite(init.quaternion_wxyz))):
            raise ValueError("init contains NaN or inf; pass init=None for frames without a "
                             "starting pose.")
        init = Pose(init.quaternion_wxyz.astype(px.dtype), init.translation_mm.astype(px.dtype))
    check_positive_scalar(sigma_px, "sigma_px")
    check_positive_scalar(max_rms_px, "max_rms_px")
    for value, name, lo in ((max_steps, "max_steps", 1), (gn_steps, "gn_steps", 0)):
        if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < lo:
            raise ValueError(f"{name} must be an integer >= {lo}; got {value!r}.")
    if gn_steps > 2**28:
        # the solve's loop counts its iterations (3 gn_steps + 3 before converging) in int32
        raise ValueError(f"gn_steps must be at most 2**28; got {gn_steps!r}.")
    return px, visible, init
