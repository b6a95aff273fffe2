"""Pseudo-inverses of the lecture "Inverse of the Jacobian": pure numpy, no robot.

For an n x m matrix A:
- ``pinv_svd(A, rcond)``: A = U W V^T, A+ = V W+ U^T, where W+ holds 1/w_i for every singular value
  w_i > rcond * w_max and 0 otherwise (numpy.linalg.pinv's convention for the cutoff).
- ``left_pinv(A)`` = (A^T A)^-1 A^T for tall (n >= m) A with independent columns: left_pinv(A) @ A = I.
- ``right_pinv(A)`` = A^T (A A^T)^-1 for wide (n <= m) A with independent rows: A @ right_pinv(A) = I.
  For square A both equal A^-1.
- ``damped(A, lam)`` = A^T (A A^T + lam^2 I)^-1 = (A^T A + lam^2 I)^-1 A^T: damped least squares, defined
  for every A and lam > 0, never a division by a vanishing singular value.

The closed forms raise SingularJacobianError when the shape does not fit, or when A's condition number
exceeds COND_MAX = 1e8 (computed from the Gram matrix's eigenvalues: cond(A) = sqrt(cond(A^T A));
beyond 1e8, cond(A^T A) > 1e16 is past what float64 resolves, so the inverse would be noise). That test is at
the edge of rounding (eigvalsh's absolute error is ~eps * lam_max, about the cutoff itself): an exactly singular Gram
matrix can pass it, and numpy's inverse then raises LinAlgError, which is re-raised as SingularJacobianError too,
so no numpy error leaves the closed forms (measured: a UR5 solve from its singular zero pose,
tests/unit/test_solve_defaults.py).
"""

from __future__ import annotations

import numpy as np

from teleop.errors import SingularJacobianError

COND_MAX = 1e8
RCOND_DEFAULT = 1e-10


def pinv_svd(A: np.ndarray, rcond: float = RCOND_DEFAULT) -> np.ndarray:
    """Moore-Penrose pseudo-inverse via SVD with a relative cutoff on the singular values."""
    A = np.asarray(A, dtype=float)
    U, w, Vt = np.linalg.svd(A, full_matrices=False)
    cutoff = rcond * (w[0] if w.size else 0.0)
    w_plus = np.zeros_like(w)
    keep = w > cutoff
    w_plus[keep] = 1.0 / w[keep]
    return (Vt.T * w_plus) @ U.T


def _gram_inverse(G: np.ndarray, what: str) -> np.ndarray:
    """G^-1 for a symmetric positive semi-definite Gram matrix, or SingularJacobianError."""
    lam = np.linalg.eigvalsh(G)
    if lam[-1] <= 0.0 or lam[0] <= lam[-1] / COND_MAX**2:
        cond = np.inf if lam[0] <= 0.0 else float(np.sqrt(lam[-1] / lam[0]))
        raise SingularJacobianError(f"{what}: condition number {cond:.3g} exceeds {COND_MAX:.0e} "
                                    "(the matrix is singular or nearly so; use pinv or dls)")
    try:
        return np.linalg.inv(G)
    except np.linalg.LinAlgError:  # exactly singular although eigvalsh's rounding (~eps * lam_max) passed the test
        raise SingularJacobianError(f"{what}: the Gram matrix is singular (an exact zero pivot; its smallest "
                                    f"eigenvalue {lam[0]:.3g} is rounding noise next to {lam[-1]:.3g}); "
                                    "use pinv or dls") from None


def left_pinv(A: np.ndarray) -> np.ndarray:
    """(A^T A)^-1 A^T, for tall or square A with linearly independent columns."""
    A = np.asarray(A, dtype=float)
    n, m = A.shape
    if n < m:
        raise SingularJacobianError(f"left pseudo-inverse needs a tall matrix (rows >= columns), got {n}x{m}; "
                                    "A^T A is singular for a wide matrix (use right-pinv, pinv or dls)")
    return _gram_inverse(A.T @ A, "left pseudo-inverse") @ A.T


def right_pinv(A: np.ndarray) -> np.ndarray:
    """A^T (A A^T)^-1, for wide or square A with linearly independent rows."""
    A = np.asarray(A, dtype=float)
    n, m = A.shape
    if n > m:
        raise SingularJacobianError(f"right pseudo-inverse needs a wide matrix (rows <= columns), got {n}x{m}; "
                                    "A A^T is singular for a tall matrix (use left-pinv, pinv or dls)")
    return A.T @ _gram_inverse(A @ A.T, "right pseudo-inverse")


def damped(A: np.ndarray, lam: float) -> np.ndarray:
    """Damped least-squares inverse A^T (A A^T + lam^2 I)^-1 (solved in the smaller dimension)."""
    A = np.asarray(A, dtype=float)
    n, m = A.shape
    lam2 = float(lam) ** 2
    if n <= m:
        return A.T @ np.linalg.inv(A @ A.T + lam2 * np.eye(n))
    return np.linalg.inv(A.T @ A + lam2 * np.eye(m)) @ A.T


def shape_kind(A_or_shape) -> str:
    """"square", "tall" (more rows than columns) or "wide"."""
    n, m = A_or_shape if isinstance(A_or_shape, tuple) else np.shape(A_or_shape)
    return "square" if n == m else ("tall" if n > m else "wide")
