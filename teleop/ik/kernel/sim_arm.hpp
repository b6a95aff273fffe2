// The simulated arm (teleop.sim.SimulatedArm): the plant the replay and the live chain drive.
#pragma once

#include "common.hpp"
#include "robot.hpp"

// ------------------------------------------------------------------ the arm interface
// What the chain (Pipeline, and the native loop that steps it) asks of the arm it drives: the measured
// configuration at the start of a tick, and one period toward a position command. The kinematic SimArm below is
// one; a physics arm (MuJoCo's mj_step through its C API: no GIL) is another, plugged in with Pipeline::arm.
struct Arm {
  virtual ~Arm() = default;
  virtual const VecX &measured_q() const = 0;                     // nq, Pinocchio's order
  virtual void step(const Eigen::Ref<const VecX> &q_command) = 0;  // nq, finite
};

// ------------------------------------------------------------------ the simulated arm
// teleop.sim.SimulatedArm.step, operation for operation (its constants are read off the Python object, so
// the two give the same bits; tests/test_kernel_pipeline.py holds them together).
struct SimArm final : Arm {
  Robot *robot = nullptr;  // the controller's model: integrate / difference only
  double dt = 0.001, beta = 1.0;
  VecX v_max, neg_v_max, dv, lower, upper, inv_c, adt, lim_lower, lim_upper;
  std::vector<int> lim_q, lim_v;
  VecX q, q_cmd_prev, v, qc, e, v_cmd, d, room, v_des, lo, hi, q_new;

  void size() {
    const int nq = robot->nq, nv = robot->nv;
    const size_t m = lim_v.size();
    q.resize(nq); q_cmd_prev.resize(nq); qc.resize(nq); q_new.resize(nq);
    v.resize(nv); e.resize(nv); v_cmd.resize(nv); v_des.resize(nv); lo.resize(nv); hi.resize(nv);
    d.resize(nv + 2 * m); room.resize(nv + 2 * m);
    neg_v_max = -v_max;
  }

  void brake() {  // SimulatedArm._brake: room = the stopping speeds of the distances d
    for (Eigen::Index i = 0; i < d.size(); ++i) {
      double D = std::max(d(i), 0.0);
      D *= inv_c(i);
      double n = std::sqrt(8.0 * D + 1.0);
      n -= 1.0;
      n *= 0.5;
      n = std::floor(n);
      double f = n * (n + 1.0);
      f *= -0.5;
      f += D;
      f /= n + 1.0;
      f = std::min(std::max(f, 0.0), 1.0);
      n += f;
      n *= adt(i);
      room(i) = n;
    }
  }

  const VecX &measured_q() const override { return q; }

  // one dt toward q_command (nq, finite); q is the new measured configuration
  void step(const Eigen::Ref<const VecX> &q_command) override {
    const int nv = robot->nv;
    const size_t m = lim_v.size();
    for (Eigen::Index i = 0; i < qc.size(); ++i) qc(i) = std::min(std::max(q_command(i), lower(i)), upper(i));
    robot->difference(q, qc, e);
    robot->difference(q_cmd_prev, qc, v_cmd);
    v_cmd *= 1.0 / dt;
    for (int i = 0; i < nv; ++i) v_cmd(i) = std::min(std::max(v_cmd(i), neg_v_max(i)), v_max(i));
    q_cmd_prev = qc;
    for (int i = 0; i < nv; ++i) d(i) = std::abs(e(i));
    for (size_t k = 0; k < m; ++k) {
      const double qi = q(lim_q[k]);
      d(nv + k) = lim_upper(k) - qi;
      d(nv + m + k) = qi - lim_lower(k);
    }
    brake();
    const double bd = beta / dt;
    for (int i = 0; i < nv; ++i) {
      double vd = e(i) * bd;
      if (e(i) > 0) vd = std::min(vd, v_cmd(i) + room(i));
      else if (e(i) < 0) vd = std::max(vd, v_cmd(i) - room(i));
      v_des(i) = vd;
      lo(i) = std::max(v(i) - dv(i), neg_v_max(i));
      hi(i) = std::min(v(i) + dv(i), v_max(i));
    }
    for (size_t k = 0; k < m; ++k) {
      const int iv = lim_v[k];
      hi(iv) = std::min(hi(iv), room(nv + k));
      lo(iv) = std::max(lo(iv), -room(nv + m + k));
    }
    for (int i = 0; i < nv; ++i) v(i) = std::max(lo(i), std::min(v_des(i), hi(i)));
    robot->integrate_scaled(q, v, dt, q_new);
    for (Eigen::Index i = 0; i < q_new.size(); ++i) q(i) = std::min(std::max(q_new(i), lower(i)), upper(i));
  }
};
