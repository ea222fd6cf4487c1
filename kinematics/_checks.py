"""Input checks shared by the kinematics modules (pytransform3d's ``check_*`` habit).

Each function returns the normalised value or raises :class:`~ammr.errors.InputError` naming the
argument (``field``) and the offending value. Nothing is clamped or repaired silently.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ammr.errors import InputError

__all__ = ["check_finite", "check_positive", "check_vector", "check_matrix_stack", "check_transform",
           "as_transform"]


def _short(value: Any) -> Any:
    """A value small enough to put in an error message."""
    try:
        arr = np.asarray(value)
        if arr.size > 16:
            return f"<array shape {arr.shape}>"
        return arr.tolist()
    except Exception:  # pragma: no cover - exotic objects
        return repr(value)[:80]


def check_finite(value: Any, field: str) -> float:
    """``value`` as a finite float."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{field} = {value!r}: must be a number", field=field, value=value) from None
    if not math.isfinite(x):
        raise InputError(f"{field} = {x!r}: must be finite", field=field, value=x)
    return x


def check_positive(value: Any, field: str) -> float:
    """``value`` as a finite float > 0."""
    x = check_finite(value, field)
    if x <= 0.0:
        raise InputError(f"{field} = {x!r}: must be > 0", field=field, value=x)
    return x


def check_vector(value: Any, n: int, field: str) -> np.ndarray:
    """``value`` as a finite float64 array of shape (n,)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{field} = {_short(value)!r}: must be {n} numbers", field=field, value=value) from None
    if arr.shape != (n,):
        raise InputError(f"{field} has shape {arr.shape}: must be ({n},)", field=field, value=_short(value))
    if not np.isfinite(arr).all():
        raise InputError(f"{field} = {arr.tolist()}: must be finite", field=field, value=arr.tolist())
    return arr


def check_matrix_stack(value: Any, tail: tuple[int, ...], field: str) -> np.ndarray:
    """``value`` as a finite float64 array of shape (N, *tail); a single (*tail) becomes (1, *tail)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{field}: must be an array of shape (N, {tail})", field=field, value=_short(value)) from None
    if arr.shape == tail:
        arr = arr[None]
    if arr.ndim != len(tail) + 1 or arr.shape[1:] != tail:
        raise InputError(f"{field} has shape {arr.shape}: must be (N, {', '.join(map(str, tail))})",
                         field=field, value=_short(value))
    if not np.isfinite(arr).all():
        bad = int(np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1))[0, 0]) if len(arr) else 0
        raise InputError(f"{field}[{bad}] is not finite", field=field, value=_short(arr[bad]))
    return arr


def check_transform(value: Any, field: str, *, tol: float = 1e-6) -> np.ndarray:
    """``value`` as a (4, 4) homogeneous rigid transform: finite, bottom row [0 0 0 1],
    rotation orthonormal with determinant +1 (each within ``tol``)."""
    try:
        T = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{field}: must be a 4x4 transform", field=field, value=_short(value)) from None
    if T.shape != (4, 4):
        raise InputError(f"{field} has shape {T.shape}: must be (4, 4)", field=field, value=_short(value))
    if not np.isfinite(T).all():
        raise InputError(f"{field} is not finite: {T.tolist()}", field=field, value=T.tolist())
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > tol:
        raise InputError(f"{field} bottom row is {T[3].tolist()}: must be [0, 0, 0, 1]", field=field, value=T.tolist())
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol:
        raise InputError(f"{field} rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {tol:g})",
                         field=field, value=T.tolist())
    if np.linalg.det(R) < 0.0:
        raise InputError(f"{field} rotation is a reflection (det < 0)", field=field, value=T.tolist())
    return T


def as_transform(value: Any, field: str) -> np.ndarray:
    """A (4, 4) transform from a ``Pose3`` (anything with ``.matrix()``), an array, or ``None``
    (identity). Returns a new array."""
    if value is None:
        return np.eye(4)
    if hasattr(value, "matrix") and callable(value.matrix):
        value = value.matrix()
    return check_transform(value, field).copy()
