"""The pseudo-inverses against the maths: the four Penrose conditions, the one-sided identities,
numpy.linalg.pinv as an independent oracle, and clear errors where the closed forms do not apply."""

import numpy as np
import pytest

from teleop import linalg
from teleop.errors import SingularJacobianError

RNG = np.random.default_rng(7)


def _matrices():
    out = []
    for shape in [(3, 2), (6, 4), (2, 3), (6, 7), (3, 3), (6, 6)]:
        for _ in range(5):
            out.append(RNG.normal(size=shape))
    for n, m, r in [(6, 7, 4), (3, 2, 1), (4, 4, 2), (7, 6, 3)]:  # rank-deficient
        for _ in range(3):
            out.append(RNG.normal(size=(n, r)) @ RNG.normal(size=(r, m)))
    return out


def penrose(A, Ap, tol=1e-9):
    s = max(1.0, np.abs(A).max()) * max(1.0, np.abs(Ap).max())
    assert np.allclose(A @ Ap @ A, A, atol=tol * s)            # 1. A A+ A = A
    assert np.allclose(Ap @ A @ Ap, Ap, atol=tol * s)          # 2. A+ A A+ = A+
    assert np.allclose((A @ Ap).T, A @ Ap, atol=tol * s)       # 3. (A A+)^T = A A+
    assert np.allclose((Ap @ A).T, Ap @ A, atol=tol * s)       # 4. (A+ A)^T = A+ A


@pytest.mark.parametrize("A", _matrices(), ids=lambda A: f"{A.shape[0]}x{A.shape[1]}")
def test_pinv_svd_penrose_and_numpy(A):
    Ap = linalg.pinv_svd(A, rcond=1e-10)
    assert Ap.shape == A.T.shape
    penrose(A, Ap)
    assert np.allclose(Ap, np.linalg.pinv(A, rcond=1e-10), atol=1e-10)


@pytest.mark.parametrize("shape", [(3, 2), (6, 4), (5, 5)])
def test_left_pinv(shape):
    for _ in range(10):
        A = RNG.normal(size=shape)
        L = linalg.left_pinv(A)
        assert np.allclose(L @ A, np.eye(shape[1]), atol=1e-10)
        penrose(A, L)
        assert np.allclose(L, np.linalg.pinv(A), atol=1e-9)


@pytest.mark.parametrize("shape", [(2, 3), (6, 7), (5, 5)])
def test_right_pinv(shape):
    for _ in range(10):
        A = RNG.normal(size=shape)
        R = linalg.right_pinv(A)
        assert np.allclose(A @ R, np.eye(shape[0]), atol=1e-10)
        penrose(A, R)
        assert np.allclose(R, np.linalg.pinv(A), atol=1e-9)


def test_square_closed_forms_equal_the_inverse():
    A = RNG.normal(size=(4, 4))
    inv = np.linalg.inv(A)
    for f in (linalg.left_pinv, linalg.right_pinv, linalg.pinv_svd):
        assert np.allclose(f(A), inv, atol=1e-10)


def test_closed_forms_raise_on_wrong_shape():
    with pytest.raises(SingularJacobianError, match="tall"):
        linalg.left_pinv(RNG.normal(size=(6, 7)))
    with pytest.raises(SingularJacobianError, match="wide"):
        linalg.right_pinv(RNG.normal(size=(3, 2)))


def test_closed_forms_raise_on_rank_deficiency_and_bad_conditioning():
    rank1 = np.outer([1.0, 2.0], [3.0, 4.0])
    for f in (linalg.left_pinv, linalg.right_pinv):
        with pytest.raises(SingularJacobianError, match="condition number"):
            f(rank1)
    U, _, Vt = np.linalg.svd(RNG.normal(size=(3, 3)))
    ill = U @ np.diag([1.0, 1e-3, 1e-9]) @ Vt          # cond 1e9 > COND_MAX
    fine = U @ np.diag([1.0, 1e-2, 1e-4]) @ Vt         # cond 1e4: the Gram matrix (cond 1e8) still resolves it
    with pytest.raises(SingularJacobianError):
        linalg.left_pinv(ill)
    assert np.allclose(linalg.left_pinv(fine) @ fine, np.eye(3), atol=1e-6)


def test_pinv_cutoff_zeroes_small_singular_values():
    U, _, Vt = np.linalg.svd(RNG.normal(size=(3, 3)))
    A = U @ np.diag([2.0, 1.0, 1e-8]) @ Vt
    Ap = linalg.pinv_svd(A, rcond=1e-6)   # 1e-8 < 1e-6 * 2: treated as zero
    w = np.linalg.svd(Ap, compute_uv=False)
    assert np.allclose(sorted(w), [0.0, 0.5, 1.0], atol=1e-9)
    A_cut = U @ np.diag([2.0, 1.0, 0.0]) @ Vt
    penrose(A_cut, Ap)


def test_damped_matches_normal_equations_and_is_bounded():
    for shape in [(6, 7), (3, 2), (4, 4)]:
        A = RNG.normal(size=shape)
        lam = 0.1
        D = linalg.damped(A, lam)
        ref = np.linalg.solve(A.T @ A + lam**2 * np.eye(shape[1]), A.T)
        assert np.allclose(D, ref, atol=1e-10)
    # singular A: damped stays finite and bounded by 1/(2 lam)
    D = linalg.damped(np.outer([1.0, 2.0], [3.0, 4.0]), 0.01)
    assert np.all(np.isfinite(D)) and np.linalg.norm(D, 2) <= 1 / (2 * 0.01) + 1e-9
