// Bindings of the robot (robot.hpp): its model, forward kinematics and frame Jacobian, and the tasks' (e, J).
#include "common.hpp"
#include "robot.hpp"

void bind_robot(nb::module_ &m) {
  nb::class_<Robot>(m, "Robot")
      .def("__init__", [](Robot *r, const std::string &xml, const std::vector<std::string> &lock, In1 q_ref,
                          const std::string &ee) {
        new (r) Robot(xml, lock, cvec(q_ref, q_ref.shape(0), "q_ref"), ee);
      }, nb::arg("urdf_xml"), nb::arg("lock"), nb::arg("q_ref").noconvert(), nb::arg("ee_frame"))
      .def_ro("nq", &Robot::nq).def_ro("nv", &Robot::nv)
      .def_prop_ro("joint_names", [](const Robot &r) {
        return std::vector<std::string>(r.model.names.begin() + 1, r.model.names.end());
      })
      .def("fk_jacobian", [](Robot &r, In1 q_, Arr2 T_, Arr2 J_) {
        auto q = cvec(q_, r.nq, "q");
        auto To = mat(T_, 4, 4, "T");
        auto Jo = mat(J_, 6, r.nv, "J");
        pin::SE3 T; MatX J(6, r.nv);
        r.fk_jacobian(q, T, J);
        se3_to(T, To.data());
        Jo = J;
      }, nb::arg("q").noconvert(), nb::arg("T").noconvert(), nb::arg("J").noconvert())
      .def("task", [](Robot &r, const std::string &task, In1 q_, In2 Tt_, Arr1 e_, Arr2 J_) {
        auto q = cvec(q_, r.nq, "q");
        const pin::SE3 tgt = se3_of(cmat(Tt_, 4, 4, "T_target").data());
        pin::SE3 T; MatX Jl(6, r.nv), J; VecX e; Mat6 Jlog;
        r.fk_jacobian(q, T, Jl);
        if (task == "pose") pose_task(T, Jl, tgt, e, J, Jlog);
        else if (task == "position") position_task(T, Jl, tgt, e, J);
        else throw nb::value_error("the kernel's tasks are pose and position");
        vec(e_, e.size(), "e") = e;
        mat(J_, J.rows(), J.cols(), "J") = J;
      }, nb::arg("task"), nb::arg("q").noconvert(), nb::arg("T_target").noconvert(), nb::arg("e").noconvert(),
         nb::arg("J").noconvert());
}
