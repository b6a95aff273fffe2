// The whole chain (teleop.control.pipeline.Pipeline): the compiled shaping (shaping.hpp), the controller tick
// and the simulated arm, a tick at a time, and the log row each tick writes (teleop.record.rows.RowFiller).
#pragma once

#include "common.hpp"
#include "controller.hpp"
#include "shaping.hpp"
#include "physics_arm.hpp"
#include "sim_arm.hpp"

#include <cstdint>
#include <memory>

namespace shaping = teleop::shaping;

// ------------------------------------------------------------------ one log row (teleop.schema)
// Byte offsets of the row's fields (from the numpy dtype, in ROW_FIELDS order) and the row being written:
// like teleop.record.rows.RowFiller, one row buffer that each tick updates, so fields a tick does not write
// (the last target's, the reference before the first target, the goal) keep their last values.
static const char *ROW_FIELDS[] = {"tick", "deadline_index", "deadline_s", "stamp_ns", "lateness_s", "compute_s",
                                   "has_target", "target_mode", "engaged", "ref_kind", "status", "ctl_mode",
                                   "method", "iterations", "session", "seq", "recv_s", "target_p", "target_quat",
                                   "ref_p", "ref_quat", "goal_p", "goal_quat", "q", "q_cmd", "v_cmd", "ee_p",
                                   "ee_quat", "err", "err_pos_m", "err_rot_rad"};
enum RowField { F_TICK, F_DLI, F_DL, F_STAMP, F_LATE, F_COMPUTE, F_HAS_TARGET, F_TMODE, F_ENGAGED, F_REF_KIND,
                F_STATUS, F_CTL_MODE, F_METHOD, F_ITER, F_SESSION, F_SEQ, F_RECV, F_TP, F_TQ, F_RP, F_RQ, F_GP,
                F_GQ, F_Q, F_QCMD, F_VCMD, F_EEP, F_EEQ, F_ERR, F_ERRP, F_ERRR, N_ROW_FIELDS };
static const int SESSION_BYTES = 64;

struct RowWriter {
  std::vector<size_t> off;
  std::vector<uint8_t> row;  // the running row (starts as teleop.schema.empty_row)
  std::vector<std::string> sessions;  // session id -> its bytes (at most SESSION_BYTES)
  double t0_mono = 0.0;
  int64_t t0_ns = 0;

  template <class T> void put(int f, T value) { std::memcpy(row.data() + off[f], &value, sizeof(T)); }
  void put_n(int f, const double *x, size_t n) { std::memcpy(row.data() + off[f], x, n * sizeof(double)); }

  void fill(int64_t tick, int64_t deadline_index, double deadline_s, double lateness_s, double compute_s,
            const shaping::Target *tg, const shaping::Reference &ref, const CtlState &st, const VecX &q,
            const VecX &q_cmd, int status) {
    put<int64_t>(F_TICK, tick);
    put<int64_t>(F_DLI, deadline_index);
    put<double>(F_DL, deadline_s);
    put<int64_t>(F_STAMP, t0_ns + (int64_t)std::nearbyint((deadline_s - t0_mono) * 1e9));
    put<double>(F_LATE, lateness_s);
    put<double>(F_COMPUTE, compute_s);
    if (tg) {
      put<uint8_t>(F_HAS_TARGET, 1);
      uint8_t *sb = row.data() + off[F_SESSION];
      std::memset(sb, 0, SESSION_BYTES);
      if (tg->session >= 0 && (size_t)tg->session < sessions.size()) {
        const std::string &b = sessions[tg->session];
        std::memcpy(sb, b.data(), std::min<size_t>(b.size(), SESSION_BYTES));
      }
      put<int64_t>(F_SEQ, tg->seq);
      put<double>(F_RECV, tg->recv_s);
      put<uint8_t>(F_TMODE, tg->mode == 1 ? 1 : 0);
      put<uint8_t>(F_ENGAGED, tg->engaged ? 1 : 0);
      put_n(F_TP, tg->p, 3);
      put_n(F_TQ, tg->q, 4);
    } else {
      put<uint8_t>(F_HAS_TARGET, 0);
    }
    put<uint8_t>(F_REF_KIND, (uint8_t)((ref.kind + 1) % 4));  // schema.REF_KINDS: none, interpolated, ...
    if (ref.kind != shaping::NONE) {
      put_n(F_RP, ref.p, 3);
      put_n(F_RQ, ref.q, 4);
    }
    double pose[7];
    Eigen::Map<Vec3> pp(pose);
    Eigen::Map<Eigen::Vector4d> pq(pose + 3);
    if (st.has_goal) {
      pp = st.goal.translation();
      pq = Eigen::Quaterniond(st.goal.rotation()).coeffs();
      put_n(F_GP, pose, 3);
      put_n(F_GQ, pose + 3, 4);
    }
    pp = st.T_ee.translation();
    pq = Eigen::Quaterniond(st.T_ee.rotation()).coeffs();
    put_n(F_EEP, pose, 3);
    put_n(F_EEQ, pose + 3, 4);
    put_n(F_Q, q.data(), q.size());
    put_n(F_QCMD, q_cmd.data(), q_cmd.size());
    put_n(F_VCMD, st.v.data(), st.v.size());
    put_n(F_ERR, st.err.data(), 6);
    put<double>(F_ERRP, st.err_pos_m);
    put<double>(F_ERRR, st.err_rot_rad);
    put<uint16_t>(F_ITER, (uint16_t)st.iterations);
    put<uint8_t>(F_STATUS, (uint8_t)status);
    put<uint8_t>(F_CTL_MODE, (uint8_t)st.mode);
  }
};

// ------------------------------------------------------------------ the whole chain
// teleop.control.pipeline.Pipeline on the kernel: shaping -> Controller.tick -> simulated arm, one call a
// tick, or every tick of a replay in one call (run).
struct Pipeline {
  Controller *ctl;
  shaping::Shaper shaper;
  SimArm sim;
  std::unique_ptr<PhysicsArm> physics;  // set_physics: MuJoCo (physics_arm.hpp) instead of the kinematic arm
  Arm *arm = &sim;  // the arm the chain drives (sim_arm.hpp's interface): the kinematic one unless plugged
  CtlState st;
  RowWriter rows;
  VecX q_start, q_cmd;
  int last_status = 0;

  Pipeline(const Pipeline &) = delete;  // `arm` may point into this object
  Pipeline &operator=(const Pipeline &) = delete;
  Pipeline(Controller &c, const shaping::Params &sp) : ctl(&c), shaper(sp) {
    sim.robot = &c.robot;
    st = c.initial_state();
    q_start.resize(c.robot.nq); q_cmd.resize(c.robot.nq);
  }

  // one tick at time t (s); the arm has moved afterwards
  int step(const shaping::Target *tg, double t) {
    if (tg) {
      const bool has_old = shaper.has_newest();
      if (st.mode == HALT ||
          (tg->mode == 1 && has_old && (tg->session != shaper.newest().session || tg->mode != shaper.newest().mode)))
        shaper.reset();
    }
    const shaping::Reference &r = shaper.shape(tg, t);
    q_start = arm->measured_q();
    int code;
    if (r.kind == shaping::NONE) {
      static const double quat[4] = {0, 0, 0, 1};
      code = ctl->tick(st, q_start, K_NONE, INF, false, Vec3::Zero(), quat, false, false, false, q_cmd);
    } else {
      const bool rel = r.mode == 1;
      const bool new_session = rel && r.session != st.session;
      if (rel) st.session = r.session;
      code = ctl->tick(st, q_start, r.kind, r.age_s, r.new_target, Eigen::Map<const Vec3>(r.p), r.q, rel, r.engaged,
                       new_session, q_cmd);
    }
    arm->step(q_cmd);
    last_status = code;
    return code;
  }

  // the live loop's tick: (q_cmd (a new array), status code, the reference's new_target, its receive time)
  shaping::Target live_target;
  bool live_has_target = false;
  nb::object live_step(const shaping::Target *tg, double t) {
    live_has_target = tg != nullptr;
    if (tg) live_target = *tg;
    const int code = step(live_has_target ? &live_target : nullptr, t);
    PyObject *out = np_new(q_cmd.size());
    std::copy(q_cmd.data(), q_cmd.data() + q_cmd.size(), (double *)PyArray_DATA((PyArrayObject *)out));
    const shaping::Reference &r = shaper.reference();
    PyObject *tup = PyTuple_New(4);
    PyTuple_SET_ITEM(tup, 0, out);
    PyTuple_SET_ITEM(tup, 1, PyLong_FromLong(code));
    PyTuple_SET_ITEM(tup, 2, PyBool_FromLong(r.new_target));
    PyTuple_SET_ITEM(tup, 3, PyFloat_FromDouble(r.recv_s));
    return nb::steal(tup);
  }
};

