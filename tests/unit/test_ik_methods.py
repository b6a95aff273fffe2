"""IK steps against the maths: each method's dq equals its formula, shapes are checked, gd-bb's
Barzilai-Borwein step and memory, Buss's step for transpose, the posture term."""

import math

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


def _bb_two_steps(J, e0, **params):
    """gd-bb's first two steps on the linear model e(q + s) = e - J s; returns (state, dq1, s, y)."""
    st = StepState(bb_alpha0=0.3, **params)
    dq0 = METHODS["gd-bb"].step(J, e0, st)
    assert np.allclose(dq0, 0.3 * J.T @ e0)              # first step: alpha_0
    st.took_step(dq0)
    e1 = e0 - J @ dq0
    dq1 = METHODS["gd-bb"].step(J, e1, st)
    return st, dq1, dq0, -(J.T @ e1) + (J.T @ e0)         # s = q1 - q0, y = grad E1 - grad E0


def test_gd_bb_takes_the_lecture_step_when_s_is_far_from_an_eigenvector():
    J, e0 = np.diag([1.0, 10.0]), np.array([1.0, 0.03])
    st, dq1, s, y = _bb_two_steps(J, e0)
    a_short, a_long = (s @ y) / (y @ y), (s @ s) / (s @ y)
    assert a_short / a_long < 0.5                          # cos^2(s, y) below tau_0
    assert st.bb_alpha == pytest.approx(a_short)           # the lecture's s^T y / y^T y
    assert np.allclose(dq1, a_short * J.T @ (e0 - J @ s))
    assert st.bb_tau == pytest.approx(0.45) and st.bb_short == (pytest.approx(a_short),)


def test_gd_bb_takes_the_long_step_when_s_is_nearly_an_eigenvector():
    J, e0 = np.diag([1.0, 10.0]), np.array([1.0, 1e-4])
    st, dq1, s, y = _bb_two_steps(J, e0)
    a_short, a_long = (s @ y) / (y @ y), (s @ s) / (s @ y)
    assert a_short / a_long > 0.9
    assert st.bb_alpha == pytest.approx(a_long) and st.bb_alpha > a_short
    assert st.bb_tau == pytest.approx(0.55)


def test_gd_bb_rule_over_many_steps_and_the_lecture_formula_alone():
    J = RNG.normal(size=(6, 7))
    e = RNG.normal(size=6)
    st, lecture = StepState(), StepState(bb_memory=1, bb_tau0=math.inf)
    shorts, tau, g_prev, s_prev, branches = [], 0.5, None, None, set()
    for k in range(12):
        dq = METHODS["gd-bb"].step(J, e, st)
        dq_lecture = METHODS["gd-bb"].step(J, e, lecture)
        g = -(J.T @ e)
        if k == 0:
            expected = 0.5
        else:
            y = g - g_prev
            a_short, a_long = (s_prev @ y) / (y @ y), (s_prev @ s_prev) / (s_prev @ y)
            shorts = (shorts + [a_short])[-3:]
            branches.add("short" if a_short / a_long < tau else "long")
            expected, tau = (min(shorts), 0.9 * tau) if a_short / a_long < tau else (a_long, 1.1 * tau)
            assert np.allclose(dq_lecture, a_short * J.T @ e)   # the lecture's formula, with its own memory
        assert st.bb_alpha == pytest.approx(expected) and np.allclose(dq, expected * J.T @ e)
        st.took_step(dq)
        lecture.took_step(dq)                      # the same s for both: their y are equal
        g_prev, s_prev = g, dq
        e = e - J @ dq
    assert len(st.bb_short) == 3 and branches == {"short", "long"}
    st.reset()
    assert st.g_prev is None and st.bb_alpha is None and st.bb_tau is None and st.bb_short == ()


def test_gd_bb_without_positive_curvature_and_clamping():
    J = RNG.normal(size=(6, 7))
    e0 = RNG.normal(size=6)
    for jump in (False, True):
        st = StepState(bb_alpha0=0.3, bb_nonconvex_max=jump)
        dq0 = METHODS["gd-bb"].step(J, e0, st)
        st.took_step(-dq0)                         # a step against the gradient's descent: s^T y < 0 below
        METHODS["gd-bb"].step(J, e0 - J @ dq0, st)
        assert st.bb_alpha == (st.bb_alpha_max if jump else 0.3)
    # no curvature information yet: alpha_0, clamped into the range
    st = StepState(bb_alpha0=5e3, bb_alpha_max=1e3)
    METHODS["gd-bb"].step(J, e0, st)
    assert st.bb_alpha == 1e3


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
