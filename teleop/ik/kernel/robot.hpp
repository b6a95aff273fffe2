// The robot: the Pinocchio model built from URDF text and reduced as teleop.robot.Robot does, its forward
// kinematics and frame Jacobian, integrate / difference; the tasks' (e, J) (teleop.ik.tasks) and the SE3
// helpers between Pinocchio and the numpy side.
#pragma once

#include "common.hpp"

#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/model.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/parsers/urdf.hpp>
#include <pinocchio/spatial/explog.hpp>

// ------------------------------------------------------------------ the robot
inline pin::FrameIndex find_frame(const pin::Model &model, const std::string &name) {
  const pin::FrameType types[] = {pin::BODY, pin::OP_FRAME, pin::FIXED_JOINT, pin::JOINT};
  for (auto t : types)
    if (model.existFrame(name, t)) return model.getFrameId(name, t);
  throw nb::value_error(("unknown end-effector frame '" + name + "'").c_str());
}

// Build the model from URDF text and reduce it exactly as teleop.robot.Robot does (the joints to lock and
// the full model's reference q come from Python, so both agree by construction; the tests check FK).
inline pin::Model build_model(const std::string &xml, const std::vector<std::string> &lock,
                              const VecX &q_ref) {
  pin::Model full;
  pin::urdf::buildModelFromXML(xml, full);
  if (lock.empty()) return full;
  if (q_ref.size() != full.nq) throw nb::value_error("q_ref does not match the full model's nq");
  // A joint named like a link makes buildReducedModel fail (teleop.robot._reduce): rename it meanwhile.
  std::vector<std::pair<std::string, std::string>> clash;
  for (pin::JointIndex j = 1; j < (pin::JointIndex)full.njoints; ++j)
    if (full.existFrame(full.names[j], pin::BODY)) clash.emplace_back(full.names[j], full.names[j] + "#joint");
  auto rename = [](pin::Model &m, const std::string &a, const std::string &b) {
    for (auto &n : m.names) if (n == a) n = b;
    for (auto &f : m.frames) if (f.type == pin::JOINT && f.name == a) f.name = b;
  };
  for (auto &c : clash) rename(full, c.first, c.second);
  std::vector<pin::JointIndex> ids;
  for (auto &name : lock) {
    std::string n = name;
    for (auto &c : clash) if (c.first == name) n = c.second;
    if (!full.existJointName(n)) throw nb::value_error(("cannot lock unknown joint '" + name + "'").c_str());
    ids.push_back(full.getJointId(n));
  }
  pin::Model model;
  pin::buildReducedModel(full, ids, q_ref, model);
  for (auto &c : clash) rename(model, c.second, c.first);
  return model;
}

struct Robot {
  pin::Model model;
  pin::Data data;
  pin::FrameIndex ee;
  int nq, nv;
  pin::Data::Matrix6x J6;  // scratch Jacobian (6 x nv)

  bool vector_space = false;  // every joint revolute (bounded) or prismatic: integrate is q + v, difference q1 - q0
  VecX v_tmp;

  Robot(const std::string &xml, const std::vector<std::string> &lock, const VecX &q_ref,
        const std::string &ee_frame)
      : model(build_model(xml, lock, q_ref)), data(model), ee(find_frame(model, ee_frame)),
        nq(model.nq), nv(model.nv), J6(6, model.nv), v_tmp(model.nv) {
    static const char *flat[] = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
                                 "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"};
    vector_space = nq == nv;
    for (pin::JointIndex i = 1; i < (pin::JointIndex)model.njoints && vector_space; ++i) {
      const std::string name = model.joints[i].shortname();
      vector_space = std::find(std::begin(flat), std::end(flat), name) != std::end(flat);
    }
  }

  // T_world_ee and the LOCAL frame Jacobian in one pass (teleop.robot.Robot.fk_jacobian).
  void fk_jacobian(const Eigen::Ref<const VecX> &q, pin::SE3 &T, MatX &J) {
    pin::computeJointJacobians(model, data, q);
    T = pin::updateFramePlacement(model, data, ee);
    J.setZero();
    pin::getFrameJacobian(model, data, ee, pin::LOCAL, J);
  }
  // Pinocchio's integrate / difference; on a vector space the same arithmetic (q + v, q1 - q0) without the
  // per-joint dispatch.
  void integrate(const Eigen::Ref<const VecX> &q, const Eigen::Ref<const VecX> &v, Eigen::Ref<VecX> out) {
    if (vector_space) out = q + v; else pin::integrate(model, q, v, out);
  }
  // integrate(q, s v) without a temporary
  void integrate_scaled(const Eigen::Ref<const VecX> &q, const VecX &v, double s, Eigen::Ref<VecX> out) {
    if (vector_space) {
      out = q + s * v;
    } else {
      v_tmp = s * v;
      pin::integrate(model, q, v_tmp, out);
    }
  }
  void difference(const Eigen::Ref<const VecX> &q0, const Eigen::Ref<const VecX> &q1, Eigen::Ref<VecX> out) {
    if (vector_space) out = q1 - q0; else pin::difference(model, q0, q1, out);
  }
};

enum Task { POSE = 0, POSITION = 1, WEIGHTED_POSE = 2 };  // the controller runs all three, the Solver 0 and 1

// e, J of a task at (T, J_local) (teleop.ik.tasks): pose (6) or position (3).
inline void pose_task(const pin::SE3 &T, const MatX &Jl, const pin::SE3 &target, VecX &e, MatX &J, Mat6 &Jlog) {
  const pin::SE3 M = T.actInv(target);
  e = pin::log6(M).toVector();
  pin::Jlog6(M.inverse(), Jlog);
  J.resize(6, Jl.cols());  // no-op at the right size
  for (Eigen::Index k = 0; k < Jl.cols(); ++k) J.col(k).head<6>().noalias() = Jlog * Jl.col(k).head<6>();
}
inline void position_task(const pin::SE3 &T, const MatX &Jl, const pin::SE3 &target, VecX &e, MatX &J) {
  e = target.translation() - T.translation();
  J.noalias() = T.rotation() * Jl.topRows(3);
}

inline void distance(const pin::SE3 &a, const pin::SE3 &b, double &dp, double &dr) {
  dp = (b.translation() - a.translation()).norm();
  dr = pin::log3(Eigen::Matrix3d(a.rotation().transpose() * b.rotation())).norm();
}

inline pin::SE3 se3_from(const Eigen::Ref<const Vec3> &p, const double *xyzw) {
  Eigen::Quaterniond qt(xyzw[3], xyzw[0], xyzw[1], xyzw[2]);
  return pin::SE3(qt.normalized().toRotationMatrix(), p);
}
inline void se3_to(const pin::SE3 &T, double *out16) {  // row-major 4 x 4 homogeneous matrix
  Eigen::Map<Eigen::Matrix<double, 4, 4, Eigen::RowMajor>> M(out16);
  M.setIdentity();
  M.topLeftCorner<3, 3>() = T.rotation();
  M.topRightCorner<3, 1>() = T.translation();
}
inline pin::SE3 se3_of(const double *m16) {
  Eigen::Map<const Eigen::Matrix<double, 4, 4, Eigen::RowMajor>> M(m16);
  return pin::SE3(Eigen::Matrix3d(M.topLeftCorner<3, 3>()), Vec3(M.topRightCorner<3, 1>()));
}
