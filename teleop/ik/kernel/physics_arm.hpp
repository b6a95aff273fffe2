// The physics arm inside the compiled chain: teleop.physics.MujocoArm.step ("increment" commands, MuJoCo's
// coordinates = q: no continuous joint) operation for operation, calling MuJoCo's mj_step through its C API (the
// libmujoco the mujoco wheel ships, found with dlopen on the path Python gives): no Python, no GIL, so the native
// loop can step it. The model and data are the Python MujocoArm's own (their addresses; the arrays qpos and ctrl
// are MuJoCo's memory): while the chain runs, Python must not touch them.
#pragma once

#include "common.hpp"
#include "robot.hpp"
#include "sim_arm.hpp"

#include <dlfcn.h>

struct PhysicsArm final : Arm {
  using StepFn = void (*)(const void *, void *);
  StepFn mj_step = nullptr;
  const void *model = nullptr;
  void *data = nullptr;
  double *qpos = nullptr, *ctrl = nullptr;  // MuJoCo's arrays (the data's)
  std::vector<int> qadr;                    // qpos address of each of our joints (nq of them)
  Robot *robot = nullptr;
  int substeps = 1;
  VecX lower, upper, follow, ff_dt;  // joint limits; following-error bound; (Kd / Kp) / dt
  VecX th_ref, q, qc, inc, th, dth, lo, hi;
  nb::object keep;  // the Python MujocoArm: its model, data and arrays live while this does

  static StepFn find_step(const std::string &lib) {
    void *h = dlopen(lib.c_str(), RTLD_NOW | RTLD_NOLOAD);  // the one Python's mujoco loaded
    if (!h) h = dlopen(lib.c_str(), RTLD_NOW);
    if (!h) throw std::runtime_error("PhysicsArm: cannot open " + lib + ": " + dlerror());
    auto f = (StepFn)dlsym(h, "mj_step");
    if (!f) throw std::runtime_error("PhysicsArm: no mj_step in " + lib);
    return f;
  }

  static double clip(double x, double a, double b) {  // numpy's clip, tie for tie: min(max(x, a), b)
    const double t = x > a ? x : a;
    return t < b ? t : b;
  }

  const VecX &measured_q() const override { return q; }

  // MujocoArm.step with command = "increment", for finite commands (the controller's)
  void step(const Eigen::Ref<const VecX> &q_command) override {
    const Eigen::Index n = q.size();
    for (Eigen::Index i = 0; i < n; ++i) qc(i) = std::min(std::max(q_command(i), lower(i)), upper(i));
    robot->difference(q, qc, inc);
    th = th_ref + inc;
    for (Eigen::Index i = 0; i < n; ++i) {
      const double m = qpos[qadr[i]];
      lo(i) = m - follow(i);
      hi(i) = m + follow(i);
    }
    for (Eigen::Index i = 0; i < n; ++i) th(i) = clip(th(i), lo(i), hi(i));
    for (Eigen::Index i = 0; i < n; ++i) th(i) = clip(th(i), lower(i), upper(i));
    dth = th - th_ref;
    if (substeps == 1) {
      for (Eigen::Index i = 0; i < n; ++i) ctrl[i] = th_ref(i) + dth(i) * ff_dt(i);
      mj_step(model, data);
    } else {
      for (int k = 0; k < substeps; ++k) {
        const double f = (double)k / (double)substeps;
        for (Eigen::Index i = 0; i < n; ++i) ctrl[i] = (th_ref(i) + dth(i) * f) + dth(i) * ff_dt(i);
        mj_step(model, data);
      }
    }
    th_ref = th;
    for (Eigen::Index i = 0; i < n; ++i) q(i) = qpos[qadr[i]];
  }
};
