// Bindings of the step methods (stepper.hpp): their names and ids, StepParams, StepMemory, one step on a given
// (J, e) and the Jacobi SVD, for the per-call tests against teleop.ik.methods.
#include "common.hpp"
#include "stepper.hpp"

void bind_step(nb::module_ &m) {
  m.attr("METHODS") = std::vector<std::string>(METHOD_NAMES, METHOD_NAMES + N_METHODS);
  m.def("method_id", &method_id);

  nb::class_<StepParams>(m, "StepParams")
      .def(nb::init<>())
      .def_rw("rcond", &StepParams::rcond).def_rw("damping", &StepParams::damping)
      .def_rw("lm_weight", &StepParams::lm_weight).def_rw("posture_weight", &StepParams::posture_weight)
      .def_rw("buss", &StepParams::buss).def_rw("bb_alpha0", &StepParams::bb_alpha0)
      .def_rw("bb_alpha_min", &StepParams::bb_alpha_min).def_rw("bb_alpha_max", &StepParams::bb_alpha_max)
      .def_rw("bb_memory", &StepParams::bb_memory).def_rw("bb_tau0", &StepParams::bb_tau0)
      .def_rw("bb_nonconvex_max", &StepParams::bb_nonconvex_max);

  nb::class_<StepMemory>(m, "StepMemory")
      .def("__init__", [](StepMemory *s, int n) {
        new (s) StepMemory();
        s->g_prev = VecX::Zero(n); s->s_prev = VecX::Zero(n);
      })
      .def("reset", &StepMemory::reset)
      .def("took_step", [](StepMemory &s, In1 d) { s.took_step(VecX(cvec(d, d.shape(0), "s"))); },
           nb::arg("s").noconvert())
      .def_ro("has_g", &StepMemory::has_g).def_ro("has_s", &StepMemory::has_s)
      .def_prop_ro("bb_alpha", [](const StepMemory &s) { return s.has_alpha ? s.bb_alpha : NaN; })
      .def_prop_ro("bb_tau", [](const StepMemory &s) { return s.has_tau ? s.bb_tau : NaN; })
      .def_prop_ro("bb_short", [](const StepMemory &s) {
        return std::vector<double>(s.bb_short, s.bb_short + s.n_short);
      });

  // One step on given (J, e): the per-call check against teleop.ik.methods.
  m.def("step", [](const std::string &method, In2 J_, In1 e_, nb::object d_post_, const StepParams &p,
                   StepMemory &mem, Arr1 dq_) {
        const Eigen::Index rows = J_.shape(0), cols = J_.shape(1);
        MatX J = cmat(J_, rows, cols, "J");
        VecX e = cvec(e_, rows, "e");
        auto dq = vec(dq_, cols, "dq");
        VecX d_post;
        const VecX *dp = nullptr;
        if (!d_post_.is_none()) {
          In1 a = nb::cast<In1>(d_post_, false);
          d_post = cvec(a, cols, "d_posture"); dp = &d_post;
        }
        if (mem.g_prev.size() != cols) { mem.g_prev = VecX::Zero(cols); mem.s_prev = VecX::Zero(cols); }
        static thread_local Stepper st;
        VecX out(cols);
        std::string err = st.step(method_id(method), J, e, dp, p, mem, out);
        if (!err.empty()) return err;
        dq = out;
        return std::string();
      },
      nb::arg("method"), nb::arg("J").noconvert(), nb::arg("e").noconvert(), nb::arg("d_posture").none(),
      nb::arg("params"), nb::arg("memory"), nb::arg("dq").noconvert(),
      "dq = step(J, e) of a method into dq; returns '' or the text of a SingularJacobianError");

  m.def("jacobi_svd", [](In2 J_, Arr1 sigma_) {
        MatX J = cmat(J_, J_.shape(0), J_.shape(1), "J");
        Stepper st;
        st.size(J.rows(), J.cols());
        st.jacobi(J);
        auto sg = vec(sigma_, st.sigma.size(), "sigma");
        sg = st.sigma;
        return st.sweeps;
      }, nb::arg("J").noconvert(), nb::arg("sigma").noconvert(),
      "the singular values of J by one-sided Jacobi into sigma (unsorted); returns the sweeps taken");
}
