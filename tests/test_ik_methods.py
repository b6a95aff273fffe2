"""IK steps against the maths: each method's dq equals its formula, shapes are checked, gd-bb's
Barzilai-Borwein step and memory, Buss's step for transpose, the posture term."""

import numpy as np
import pytest

from teleop.errors import InputError
from teleop.ik.methods import METHODS, StepState, check_fits, get_method

RNG = np.random.default_rng(11)
LECTURE_TABLE = {  # the lecture's three cases: which methods fit J's shape
    (2, 2): {"pinv", "left-pinv", "right-pinv", "dls", "transpose", "gd", "gd-bb"},
    (3, 2): {"pinv", "left-pinv", "dls", "transpose", "gd", "gd-bb"},
    (6, 7): {"pinv", "right-pinv", "dls", "transpose", "gd", "gd-bb"},
    (3, 7): {"pinv", "right-pinv", "dls", "transpose", "gd", "gd-bb"},
}


@pytest.mark.parametrize("shape", list(LECTURE_TABLE))
def test_methods_fit_the_lecture_table(shape):
    assert {m.name for m in METHODS.values() if m.accepts(shape)} == LECTURE_TABLE[shape]
    for m in METHODS.values():
        if m.name not in LECTURE_TABLE[shape]:
            with pytest.raises(InputError, match="does not fit"):
                check_fits(m, shape)


def test_each_step_equals_its_formula():
    for shape in [(2, 2), (3, 2), (6, 7)]:
        J = RNG.normal(size=shape)
        e = RNG.normal(size=shape[0])
        st = StepState(damping=0.1)
        pinv = np.linalg.pinv(J)
        assert np.allclose(METHODS["pinv"].step(J, e, st), pinv @ e)
        lam2 = 0.01 + 0.5 * (e @ e)    # damping^2 + lm_weight * E (Sugihara)
        assert np.allclose(METHODS["dls"].step(J, e, st), J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(shape[0]), e))
        assert np.allclose(METHODS["dls"].step(J, e, StepState(damping=0.1, lm_weight=0.0)),
                           J.T @ np.linalg.solve(J @ J.T + 0.01 * np.eye(shape[0]), e))
        assert np.allclose(METHODS["gd"].step(J, e, st), J.T @ e)
        JJte = J @ J.T @ e
        assert np.allclose(METHODS["transpose"].step(J, e, st), (e @ JJte) / (JJte @ JJte) * (J.T @ e))
        assert np.allclose(METHODS["transpose"].step(J, e, StepState(buss=False)), J.T @ e)
        if shape[0] >= shape[1]:
            assert np.allclose(METHODS["left-pinv"].step(J, e, st), np.linalg.solve(J.T @ J, J.T @ e))
        if shape[0] <= shape[1]:
            assert np.allclose(METHODS["right-pinv"].step(J, e, st), J.T @ np.linalg.solve(J @ J.T, e))


def test_square_closed_forms_are_the_newton_step_of_the_inverse():
    J = RNG.normal(size=(2, 2))
    e = RNG.normal(size=2)
    for name in ("pinv", "left-pinv", "right-pinv"):
        assert np.allclose(METHODS[name].step(J, e, StepState()), np.linalg.solve(J, e))


def test_gd_bb_uses_the_lecture_formula_and_resets():
    J = RNG.normal(size=(6, 7))
    st = StepState(bb_alpha0=0.3)
    e0 = RNG.normal(size=6)
    dq0 = METHODS["gd-bb"].step(J, e0, st)
    assert np.allclose(dq0, 0.3 * J.T @ e0)              # first step: alpha_0
    st.took_step(dq0)
    e1 = e0 - J @ dq0                                      # a linear model of the new error
    dq1 = METHODS["gd-bb"].step(J, e1, st)
    s, y = dq0, -(J.T @ e1) + (J.T @ e0)                   # s = q1 - q0, y = grad E1 - grad E0
    a = (s @ y) / (y @ y)
    assert np.allclose(dq1, a * (J.T @ e1))
    assert st.bb_alpha == pytest.approx(a)
    st.reset()
    assert st.g_prev is None and st.bb_alpha is None
    # guarded: no curvature information (y = 0) keeps the previous alpha, clamped into the range
    st = StepState(bb_alpha0=5e3)
    METHODS["gd-bb"].step(J, e0, st)
    assert st.bb_alpha == st.bb_alpha_max


def test_posture_in_the_null_space_does_not_disturb_the_task():
    J = RNG.normal(size=(6, 7))
    e = RNG.normal(size=6)
    d = RNG.normal(size=7)
    st = StepState(posture_weight=0.5)
    for name in ("pinv", "right-pinv"):
        dq = METHODS[name].step(J, e, st, d)
        assert np.allclose(J @ dq, e)                      # the task is still solved exactly
        assert not np.allclose(dq, np.linalg.pinv(J) @ e)  # and the posture moved the null space
    dq = METHODS["dls"].step(J, e, st, d)
    lam2 = st.damping**2 + 0.5 * (e @ e)
    Jd = J.T @ np.linalg.inv(J @ J.T + lam2 * np.eye(6))
    assert np.allclose(dq, Jd @ e + (np.eye(7) - Jd @ J) @ (0.5 * d))


def test_unknown_method():
    with pytest.raises(InputError, match="unknown IK method 'newton'"):
        get_method("newton")
