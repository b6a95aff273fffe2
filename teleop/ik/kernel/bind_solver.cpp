// Bindings of the offline solve (solver.hpp): SolveParams, SolveResult and the Solver.
#include "common.hpp"
#include "solver.hpp"

void bind_solver(nb::module_ &m) {
  nb::class_<SolveParams>(m, "SolveParams")
      .def(nb::init<>())
      .def_rw("method", &SolveParams::method).def_rw("task", &SolveParams::task)
      .def_rw("alpha", &SolveParams::alpha).def_rw("tol_pos", &SolveParams::tol_pos)
      .def_rw("tol_rot", &SolveParams::tol_rot).def_rw("tol_grad", &SolveParams::tol_grad)
      .def_rw("max_iters", &SolveParams::max_iters).def_rw("max_step", &SolveParams::max_step)
      .def_rw("budget_s", &SolveParams::budget_s).def_rw("step", &SolveParams::step);

  nb::class_<SolveResult>(m, "SolveResult")
      .def_ro("converged", &SolveResult::converged).def_ro("iterations", &SolveResult::iterations)
      .def_ro("pos_err", &SolveResult::pos_err).def_ro("rot_err", &SolveResult::rot_err)
      .def_ro("grad_norm", &SolveResult::grad_norm).def_ro("restarts_used", &SolveResult::restarts_used)
      .def_ro("status", &SolveResult::status);

  nb::class_<Solver>(m, "Solver")
      .def("__init__", [](Solver *s, const std::string &xml, const std::vector<std::string> &lock, In1 q_ref,
                          const std::string &ee, In1 lower, In1 upper, const std::vector<int> &iq,
                          const std::vector<int> &iv) {
        auto M = [](const In1 &a) { return VecX(cvec(a, a.shape(0), "array")); };
        new (s) Solver(xml, lock, M(q_ref), ee, M(lower), M(upper), iq, iv);
      })
      .def("solve", [](Solver &s, const SolveParams &sp, In2 T_, In2 starts_, Arr1 q_out_) {
        const pin::SE3 tgt = se3_of(cmat(T_, 4, 4, "T_target").data());
        if ((int)starts_.shape(1) != s.robot.nq || starts_.shape(0) < 1)
          throw nb::value_error("starts must have shape (k >= 1, nq)");
        Eigen::Map<const RowMatX> starts(starts_.data(), starts_.shape(0), starts_.shape(1));
        auto q_out = vec(q_out_, s.robot.nq, "q_out");
        return s.solve(sp, tgt, starts, q_out);
      }, nb::arg("params"), nb::arg("T_target").noconvert(), nb::arg("starts").noconvert(),
         nb::arg("q_out").noconvert());
}
