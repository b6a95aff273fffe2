// Bindings of the controller (controller.hpp): its constants, ControllerParams, ControllerState, the Controller's
// tick (three entry points: a TickReference, none, or field by field) and TickReference.
#include "common.hpp"
#include "controller.hpp"

void bind_controller(nb::module_ &m) {
  // The controller arithmetic's version: bumped by any change that alters a tick's bits; equal to the numpy
  // path's (teleop.control) and recorded in every log's fingerprint (tests check the two agree).
  m.attr("ARITHMETIC_VERSION") = 3;
  m.attr("ERROR_FLOOR") = ERROR_FLOOR;
  m.attr("STATUS_TOL") = STATUS_TOL;
  m.attr("COND_DEADBAND") = COND_DEADBAND;
  m.attr("COND_SINGULAR") = COND_SINGULAR;
  m.attr("SINGULAR_SNAP") = SINGULAR_SNAP;

  nb::class_<CtlParams>(m, "ControllerParams")
      .def(nb::init<>())
      .def_rw("dt", &CtlParams::dt).def_rw("method", &CtlParams::method).def_rw("alpha", &CtlParams::alpha)
      .def_rw("steps_per_tick", &CtlParams::steps_per_tick).def_rw("hold_after_s", &CtlParams::hold_after_s)
      .def_rw("halt_after_s", &CtlParams::halt_after_s)
      .def_rw("resume_distance_m", &CtlParams::resume_distance_m)
      .def_rw("resume_angle_rad", &CtlParams::resume_angle_rad)
      .def_rw("max_ee_speed_mps", &CtlParams::max_ee_speed_mps)
      .def_rw("max_ee_angular_speed_radps", &CtlParams::max_ee_angular_speed_radps)
      .def_rw("cond_slowdown", &CtlParams::cond_slowdown).def_rw("cond_halt", &CtlParams::cond_halt)
      .def_rw("max_error_m", &CtlParams::max_error_m).def_rw("length_scale", &CtlParams::length_scale)
      .def_rw("task", &CtlParams::task).def_rw("orientation_weight", &CtlParams::orientation_weight)
      .def_rw("step", &CtlParams::step);

  nb::class_<CtlState>(m, "ControllerState")
      .def("copy", [](const CtlState &s) { return CtlState(s); })
      .def_rw("mode", &CtlState::mode)
      .def_prop_ro("v", [](CtlState &s) {
        return nb::ndarray<nb::numpy, double, nb::ndim<1>>(s.v.data(), {(size_t)s.v.size()}, nb::handle());
      }, nb::rv_policy::reference_internal)
      .def_prop_ro("err", [](CtlState &s) {
        return nb::ndarray<nb::numpy, double, nb::ndim<1>>(s.err.data(), {6}, nb::handle());
      }, nb::rv_policy::reference_internal)
      .def_ro("has_goal", &CtlState::has_goal)
      .def("goal", [](const CtlState &s, Arr2 out) { se3_to(s.goal, mat(out, 4, 4, "out").data()); },
           nb::arg("out").noconvert())
      .def("T_ee", [](const CtlState &s, Arr2 out) { se3_to(s.T_ee, mat(out, 4, 4, "out").data()); },
           nb::arg("out").noconvert())
      .def_ro("has_T_ee", &CtlState::has_T_ee)
      .def("write_poses", [](const CtlState &s, Arr1 out_) {
        // [goal p (3), goal quat xyzw (4), ee p (3), ee quat xyzw (4)] for a log row; returns has_goal
        auto o = vec(out_, 14, "out");
        if (s.has_goal) {
          o.segment<3>(0) = s.goal.translation();
          o.segment<4>(3) = Eigen::Quaterniond(s.goal.rotation()).coeffs();
        }
        o.segment<3>(7) = s.T_ee.translation();
        o.segment<4>(10) = Eigen::Quaterniond(s.T_ee.rotation()).coeffs();
        return s.has_goal;
      }, nb::arg("out").noconvert())
      .def_ro("engaged", &CtlState::engaged).def_ro("has_clutch", &CtlState::has_clutch)
      .def_ro("cond_prev", &CtlState::cond_prev).def_ro("cond", &CtlState::cond)
      .def_ro("cond_bounded", &CtlState::cond_bounded).def_ro("ee_speed_over", &CtlState::ee_speed_over)
      .def_ro("singular_halt", &CtlState::singular_halt)
      .def_ro("err_pos_m", &CtlState::err_pos_m).def_ro("err_rot_rad", &CtlState::err_rot_rad)
      .def_ro("iterations", &CtlState::iterations).def_ro("captured", &CtlState::captured)
      .def_rw("inhibit", &CtlState::inhibit)
      .def_prop_ro("fault", [](const CtlState &s) { return s.has_fault ? nb::cast(s.fault) : nb::none(); })
      .def_ro("faults", &CtlState::faults).def_ro("fault_braking", &CtlState::fault_braking)
      .def_prop_ro("bb_alpha", [](const CtlState &s) { return s.mem.has_alpha ? s.mem.bb_alpha : NaN; });

  nb::class_<Controller>(m, "Controller")
      .def("__init__", [](Controller *c, const std::string &xml, const std::vector<std::string> &lock, In1 q_ref,
                          const std::string &ee, const CtlParams &p, In1 q_rest, In1 v_max, In1 a_max, In1 lower,
                          In1 upper, const std::vector<int> &iq, const std::vector<int> &iv, double margin) {
        auto M = [](const In1 &a) { return VecX(cvec(a, a.shape(0), "array")); };
        new (c) Controller(xml, lock, M(q_ref), ee, p, M(q_rest), M(v_max), M(a_max), M(lower), M(upper), iq, iv,
                           margin);
      })
      .def_prop_ro("nq", [](const Controller &c) { return c.robot.nq; })
      .def_prop_ro("nv", [](const Controller &c) { return c.robot.nv; })
      .def("initial_state", &Controller::initial_state)
      // step(state, q, ref) -> (q_cmd, status code): one tick from the measured q (a float64 array of nq) and a
      // TickReference (a default-constructed one, kind 3: no reference); q_cmd is a new array. Positional
      // arguments only (nanobind's fast call).
      .def("step", [](Controller &c, CtlState &st, nb::handle q_, const TickRef &r) {
        const int nq = c.robot.nq;
        Eigen::Map<const VecX> q(np_vec(q_.ptr(), nq, "q", false), nq);
        PyObject *out = np_new(nq);
        Eigen::Map<VecX> qc((double *)PyArray_DATA((PyArrayObject *)out), nq);
        const bool new_session = r.relative && r.session != st.session;
        if (r.relative) st.session = r.session;
        int code;
        try {
          code = c.tick(st, q, r.kind, r.age_s, r.new_target, Eigen::Map<const Vec3>(r.p), r.q, r.relative, r.engaged,
                        new_session, qc);
        } catch (...) {
          Py_DECREF(out);
          throw;
        }
        PyObject *t = PyTuple_New(2);
        PyTuple_SET_ITEM(t, 0, out);
        PyTuple_SET_ITEM(t, 1, PyLong_FromLong(code));
        return nb::steal(t);
      })
      .def("tick", [](Controller &c, CtlState &st, nb::handle q_, nb::handle qcmd_) {
        const int nq = c.robot.nq;
        Eigen::Map<const VecX> q(np_vec(q_.ptr(), nq, "q", false), nq);
        Eigen::Map<VecX> qc(np_vec(qcmd_.ptr(), nq, "q_cmd", true), nq);
        static const double quat[4] = {0, 0, 0, 1};
        return c.tick(st, q, K_NONE, INF, false, Vec3::Zero(), quat, false, false, false, qc);
      }, nb::arg("state"), nb::arg("q"), nb::arg("q_cmd"), "a tick without a reference, into q_cmd")
      .def("tick_ref", [](Controller &c, CtlState &st, nb::handle q_, nb::handle qcmd_, int kind, double age_s,
                          bool new_target, nb::handle pos_, nb::handle quat_, bool relative, bool engaged,
                          bool new_session) {
        const int nq = c.robot.nq;
        Eigen::Map<const VecX> q(np_vec(q_.ptr(), nq, "q", false), nq);
        Eigen::Map<VecX> qc(np_vec(qcmd_.ptr(), nq, "q_cmd", true), nq);
        Eigen::Map<const Vec3> pos(np_vec(pos_.ptr(), 3, "position", false));
        const double *quat = np_vec(quat_.ptr(), 4, "quaternion", false);
        return c.tick(st, q, kind, age_s, new_target, pos, quat, relative, engaged, new_session, qc);
      }, nb::arg("state"), nb::arg("q"), nb::arg("q_cmd"), nb::arg("kind"), nb::arg("age_s"),
         nb::arg("new_target"), nb::arg("position"), nb::arg("quat_xyzw"), nb::arg("relative"), nb::arg("engaged"),
         nb::arg("new_session"), "a tick with a reference given field by field, into q_cmd");

  nb::class_<TickRef>(m, "TickReference")
      .def(nb::init<>())
      .def("set", [](TickRef &r, int kind, double age_s, bool new_target, nb::handle p_, nb::handle q_, bool relative,
                     bool engaged, int session) {
        if (kind < K_INTERPOLATED || kind > K_NONE) throw nb::value_error("TickReference: kind must be 0..3");
        const double *p = np_vec(p_.ptr(), 3, "position", false), *q = np_vec(q_.ptr(), 4, "quat_xyzw", false);
        r.kind = kind; r.age_s = age_s; r.new_target = new_target;
        std::copy(p, p + 3, r.p); std::copy(q, q + 4, r.q);
        r.relative = relative; r.engaged = engaged; r.session = session;
      }, nb::arg("kind"), nb::arg("age_s"), nb::arg("new_target"), nb::arg("position"), nb::arg("quat_xyzw"),
         nb::arg("relative"), nb::arg("engaged"), nb::arg("session"))
      .def_ro("kind", &TickRef::kind).def_ro("age_s", &TickRef::age_s).def_ro("new_target", &TickRef::new_target)
      .def_ro("relative", &TickRef::relative).def_ro("engaged", &TickRef::engaged)
      .def_ro("session", &TickRef::session)
      .def_prop_ro("position_m", [](const TickRef &r) { return nb::make_tuple(r.p[0], r.p[1], r.p[2]); })
      .def_prop_ro("quat_xyzw", [](const TickRef &r) { return nb::make_tuple(r.q[0], r.q[1], r.q[2], r.q[3]); });
}
