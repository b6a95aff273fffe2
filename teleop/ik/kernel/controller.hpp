// The controller tick (teleop.control.controller.Controller.tick): the goal from the shaped reference, the mode
// transitions, the IK steps toward the goal and the safety layer (teleop.control.safety), in that order.
#pragma once

#include "common.hpp"
#include "robot.hpp"
#include "stepper.hpp"

// ------------------------------------------------------------------ the controller
// Mirrors teleop.control.controller (Status, modes, the order of the safety layer).
enum Status { OK = 0, INTERPOLATED, EXTRAPOLATED, VELOCITY_CLAMPED, SINGULAR_SLOWDOWN, JOINT_LIMIT,
              REJECTED_INPUT, STALE_HOLD, SINGULAR_HALT, HALTED };
enum Mode { TRACK = 0, HOLD = 1, HALT = 2 };
enum Kind { K_INTERPOLATED = 0, K_EXTRAPOLATED = 1, K_HELD = 2, K_NONE = 3 };

// teleop.control.safety's guards against decisions taken by rounding noise (the same values; a test holds them equal)
constexpr double ERROR_FLOOR = 1e-12;   // a task error |e| at or below this is zero
constexpr double STATUS_TOL = 1e-9;     // a limit shows in the status only above this relative change
constexpr double COND_DEADBAND = 1e-9;  // moving away: cond fell by more than this fraction
constexpr double COND_SINGULAR = 1e12;  // the singularity measure above this is noise: infinite

struct CtlParams {  // ControllerParams
  double dt = 0.001;
  int method = DLS;
  double alpha = 1.0;
  int steps_per_tick = 1;
  double hold_after_s = 0.1, halt_after_s = 0.5, resume_distance_m = 0.02, resume_angle_rad = 0.2;
  double max_ee_speed_mps = 1.0, max_ee_angular_speed_radps = 3.0;
  double cond_slowdown = 30.0, cond_halt = 100.0, max_error_m = 0.5;
  double length_scale = 1.0;  // Robot.length_scale: the singularity measure's length (m)
  int task = POSE;                  // teleop.ik.tasks: POSE, POSITION or WEIGHTED_POSE
  double orientation_weight = 0.0;  // WEIGHTED_POSE: the rotation rows' weight (m/rad)
  StepParams step;
};

struct CtlState {  // ControllerState
  int mode = HALT;
  VecX v;
  bool has_goal = false;
  pin::SE3 goal = pin::SE3::Identity();
  bool engaged = false;
  bool has_clutch = false;
  pin::SE3 clutch_ee = pin::SE3::Identity(), clutch_op = pin::SE3::Identity();
  double cond_prev = 1.0;
  bool singular_halt = false;
  StepMemory mem;
  double err_pos_m = NaN, err_rot_rad = NaN;
  Vec6 err = Vec6::Zero();
  pin::SE3 T_ee = pin::SE3::Identity();
  bool has_T_ee = false;
  int iterations = 0;
  bool captured = false, inhibit = false;
  std::string fault;
  bool has_fault = false;
  long faults = 0;
  bool fault_braking = false;
  double cond = NaN;  // the condition number of this tick's task Jacobian (nan when no IK step ran), or its
                     // certified upper bound when that is below the singularity thresholds
  long cond_bounded = 0;  // ticks whose cond was such a bound
  long ee_speed_over = 0;  // ticks whose command stayed over the end-effector speed limits (ControllerState's)
  int session = -1;       // relative mode: the session id of the last reference (TickRef.session)
};

// A shaped reference in the kernel's own form (teleop.control.shaping.Reference's fields that the tick reads):
// what the compiled shaping hands the tick, and what teleop.control.controller converts a Python Reference to.
struct TickRef {
  int kind = K_NONE;
  double age_s = INF;
  bool new_target = false;
  double p[3] = {0, 0, 0}, q[4] = {0, 0, 0, 1};
  bool relative = false, engaged = false;
  int session = -1;  // relative mode: an id per session (a new id re-captures the clutch)
};

inline double uniform_scale(const VecX &v, const VecX &limit) {
  double k = 1.0;
  for (Eigen::Index i = 0; i < v.size(); ++i) {
    const double a = std::abs(v(i));
    if (a > limit(i)) k = std::min(k, limit(i) / a);
  }
  return k;
}
inline double stopping_speed(double d, double a, double dt) {
  const double adt = a * dt;
  return adt * (std::sqrt(2.0 * std::max(d, 0.0) / (adt * dt) + 0.25) - 0.5);
}
constexpr double SINGULAR_SNAP = 0.02;  // teleop.control.safety.SINGULAR_SNAP
inline double singularity_scale(double cond, double low, double high) {  // teleop.control.safety's
  if (!std::isfinite(cond) || cond >= high) return 0.0;
  if (cond <= low) return 1.0;
  const double k = (high - cond) / (high - low);
  return k <= SINGULAR_SNAP ? 0.0 : k;
}

// The goal a tick takes from its reference (Controller._goal): whether there is a reference, a goal, and
// whether the reference is fresh.
struct TickGoal {
  bool has_ref = false, has_goal = false, fresh = false;
  pin::SE3 goal;
};

struct Controller {
  Robot robot;
  CtlParams p;
  VecX q_rest, v_max, dv_max, lo_q, hi_q, a_lim, lower, upper;
  std::vector<int> iq, iv;
  // buffers
  pin::SE3 T, Tk;
  MatX Jl, Jl0, J, Js;
  VecX e, dq, d_post, q_ik, q_next, s, v_des, v, tw, q_tmp, box_lo, box_hi, anchor, ta;
  Mat6 Jlog;
  Stepper stepper;

  Controller(const std::string &xml, const std::vector<std::string> &lock, const VecX &q_ref,
             const std::string &ee, const CtlParams &params, const VecX &q_rest_, const VecX &v_max_,
             const VecX &a_max, const VecX &lower_, const VecX &upper_, const std::vector<int> &iq_,
             const std::vector<int> &iv_, double margin)
      : robot(xml, lock, q_ref, ee), p(params), q_rest(q_rest_), v_max(v_max_), lower(lower_), upper(upper_),
        iq(iq_), iv(iv_) {
    const int nq = robot.nq, nv = robot.nv;
    if (q_rest.size() != nq || v_max.size() != nv || a_max.size() != nv || lower.size() != nq ||
        upper.size() != nq)
      throw nb::value_error("controller arrays do not match the robot's nq / nv");
    if (p.method < 0 || p.method >= N_METHODS) throw nb::value_error("unknown method id");
    if (p.task < POSE || p.task > WEIGHTED_POSE) throw nb::value_error("unknown task id");
    const Eigen::Index rows = p.task == POSITION ? 3 : 6;
    dv_max = a_max * p.dt;
    lo_q.resize(iq.size()); hi_q.resize(iq.size()); a_lim.resize(iq.size());
    for (size_t k = 0; k < iq.size(); ++k) {
      lo_q(k) = lower(iq[k]) + margin; hi_q(k) = upper(iq[k]) - margin; a_lim(k) = a_max(iv[k]);
    }
    Jl.resize(6, nv); Jl0.resize(6, nv); J.resize(rows, nv); Js.resize(rows, nv);
    e.resize(rows); dq.resize(nv); d_post.resize(nv); q_ik.resize(nq); q_next.resize(nq); s.resize(nv);
    v_des.resize(nv); v.resize(nv); tw.resize(6); q_tmp.resize(nq);
    box_lo.resize(iq.size()); box_hi.resize(iq.size()); anchor.resize(nv); ta.resize(6);
    stepper.size(rows, nv);
  }

  // cond of the end-effector Jacobian Jl_ (6 x nv, LOCAL) with its linear rows over the length scale
  // (Robot.conditioning; infinite above COND_SINGULAR); the linear rows only for the position task
  // (Controller._measure). Below `below` a certified upper bound stands in (counted in *bounded): there the value
  // changes nothing the controller does (no scaling, no halt, no look-ahead; docs/METHODS.md).
  double scaled_cond(const MatX &Jl_, double below, long *bounded) {
    Js = Jl_.topRows(Js.rows());  // sized once (the task's rows): no allocation
    Js.topRows<3>() /= p.length_scale;
    const bool tall = Js.rows() > Js.cols();
    if (bounded != nullptr) {
      const double b = stepper.cond_upper_bound(Js, tall, below);
      if (b < below) { *bounded += 1; return b; }
    }
    stepper.size(Js.rows(), Js.cols());
    stepper.jacobi(Js);  // singular values to eps sigma_max: cond to eps cond (the Gram matrix's, eps cond^2)
    const double smax = stepper.sigma.maxCoeff(), smin = stepper.sigma.minCoeff();
    const double c = smin <= 0.0 ? INF : smax / smin;
    return c > COND_SINGULAR ? INF : c;  // above it the value is rounding noise: singular
  }
  // Whether v_des leads away from the singularity: the measure at q + v_des dt is below cond by more than
  // COND_DEADBAND (Controller._leads_away; a standstill never does).
  bool leads_away(const Eigen::Ref<const VecX> &q, double cond) {
    if (!v_des.allFinite() || v_des.cwiseAbs().maxCoeff() == 0.0) return false;
    robot.integrate_scaled(q, v_des, p.dt, q_tmp);
    robot.fk_jacobian(q_tmp, Tk, Jl);
    return scaled_cond(Jl, 0.0, nullptr) < cond * (1.0 - COND_DEADBAND);
  }

  // Per bounded joint: the speeds [box_lo, box_hi] from which it can still stop before its limit (minus the
  // margin), widened to stay within its acceleration bound around v_prev (Controller._position_box).
  void position_box(const Eigen::Ref<const VecX> &q, const VecX &v_prev) {
    for (size_t k = 0; k < iq.size(); ++k) {
      const double qi = q(iq[k]), vp = v_prev(iv[k]), dvm = dv_max(iv[k]);
      box_hi(k) = std::max(stopping_speed(hi_q(k) - qi, a_lim(k), p.dt), vp - dvm);
      box_lo(k) = std::min(-stopping_speed(qi - lo_q(k), a_lim(k), p.dt), vp + dvm);
    }
  }
  void into_box(VecX &u) const {
    for (size_t k = 0; k < iq.size(); ++k) u(iv[k]) = std::min(std::max(u(iv[k]), box_lo(k)), box_hi(k));
  }
  double ee_speed_excess(const VecX &t) const {  // teleop.control.safety.ee_speed_excess
    return std::max(std::sqrt(t.head<3>().squaredNorm()) / p.max_ee_speed_mps,
                    std::sqrt(t.tail<3>().squaredNorm()) / p.max_ee_angular_speed_radps);
  }
  static double segment_fraction(const Vec3 &a, const Vec3 &d, double limit) {  // safety.segment_fraction
    const double dd = d.dot(d), ad = a.dot(d), rest = limit * limit - a.dot(a);
    if (dd + 2.0 * ad <= rest) return 1.0;
    if (rest <= 0.0) return 0.0;
    return rest / (ad + std::sqrt(ad * ad + dd * rest));
  }
  // v (within every joint limit, tw = Jl0 v) is over the end-effector speed limits: Controller._ee_speed_pullback.
  // Returns 1 when the command stays over them (v_prev over them at this q beyond one tick of braking), else 0.
  int ee_speed_pullback(const VecX &v_prev) {
    anchor = v_prev;
    into_box(anchor);
    ta.noalias() = Jl0 * anchor;
    if (ee_speed_excess(ta) > 1.0) {
      anchor = v_prev - uniform_scale(v_prev, dv_max) * v_prev;
      into_box(anchor);
      ta.noalias() = Jl0 * anchor;
      const double ex = ee_speed_excess(ta);
      if (ex > 1.0) {
        if (ee_speed_excess(tw) > ex) v = anchor;
        return 1;
      }
    }
    const Vec6 d = tw - ta;
    const double sf = std::min(segment_fraction(ta.head<3>(), d.head<3>(), p.max_ee_speed_mps),
                               segment_fraction(ta.tail<3>(), d.tail<3>(), p.max_ee_angular_speed_radps));
    v = anchor + sf * (v - anchor);
    return 0;
  }

  CtlState initial_state() const {
    CtlState st;
    st.v = VecX::Zero(robot.nv);
    st.mem.g_prev = VecX::Zero(robot.nv);
    st.mem.s_prev = VecX::Zero(robot.nv);
    return st;
  }


  // ---- goal (Controller._goal): g from the reference (kind K_NONE: none); returns the status of its kind
  int goal_of(CtlState &st, int ref_kind, double age_s, const Vec3 &pos, const double *quat, bool relative,
              bool engaged, bool new_session, TickGoal &g) {
    int status = OK;
    st.captured = false;
    g.has_ref = ref_kind != K_NONE;
    if (g.has_ref) {
      if (ref_kind == K_INTERPOLATED) status = INTERPOLATED;
      else if (ref_kind == K_EXTRAPOLATED) status = EXTRAPOLATED;
      g.fresh = engaged && age_s <= p.hold_after_s && !st.inhibit;
      const pin::SE3 T_op = se3_from(pos, quat);
      if (!relative) {
        st.engaged = engaged; st.has_clutch = false;
        g.has_goal = engaged;
        if (engaged) g.goal = T_op;
      } else {
        if (engaged && (!st.engaged || !st.has_clutch || new_session)) {
          st.clutch_ee = T; st.clutch_op = T_op; st.has_clutch = true;
          st.captured = true;
          st.mem.reset();
        }
        st.engaged = engaged;
        if (!engaged || !st.has_clutch) {
          g.fresh = false;
        } else {
          const Eigen::Matrix3d R = T_op.rotation() * st.clutch_op.rotation().transpose() * st.clutch_ee.rotation();
          const Vec3 pp = st.clutch_ee.translation() + (T_op.translation() - st.clutch_op.translation());
          g.goal = pin::SE3(R, pp);
          g.has_goal = true;
        }
      }
    }
    return status;
  }

  // ---- mode transitions; returns whether a new target is rejected (HALT, too far from the arm to resume)
  bool transitions(CtlState &st, const TickGoal &g, double age_s, bool new_target) {
    const double age = g.has_ref ? age_s : INF;
    bool rejected = false;
    if (st.mode == HALT) {
      if (st.fault_braking) st.fault_braking = st.v.cwiseAbs().maxCoeff() != 0.0;
      if (!st.fault_braking && g.fresh && g.has_goal) {
        double dp, dr;
        distance(T, g.goal, dp, dr);
        if (st.captured || (dp <= p.resume_distance_m && dr <= p.resume_angle_rad)) st.mode = TRACK;
        else if (new_target) rejected = true;
      }
    } else if (age > p.halt_after_s) {
      st.mode = HALT;
    } else if (!g.fresh) {
      st.mode = HOLD;
    } else {
      st.mode = TRACK;
    }
    if (st.mode == TRACK && g.has_goal) {
      st.goal = g.goal; st.has_goal = true;
      if (new_target && p.method == GD_BB) st.mem.reset();
    }
    return rejected;
  }

  // The IK steps (steps_per_tick of them) from the measured q toward st.goal: v_des, and cond (the singularity
  // measure at q, taken at the first step). Throws on a task error that is not finite or a singular closed form.
  void ik_steps(CtlState &st, const Eigen::Ref<const VecX> &q, double &cond, bool &rot_done) {
    q_ik = q;
    for (int k = 0; k < p.steps_per_tick; ++k) {
      if (k) robot.fk_jacobian(q_ik, Tk, Jl); else Tk = T;
      if (p.task == POSITION) position_task(Tk, Jl, st.goal, e, J);
      else pose_task(Tk, Jl, st.goal, e, J, Jlog);
      if (!e.allFinite()) throw std::runtime_error("the task error is not finite");
      if (k == 0) {
        st.err.head(e.size()) = e;  // unweighted; the position task's in world axes, the rest 0
        if (p.task != POSITION) {
          // log6's rotation part is log3 of the same product R_ee^T R_goal that distance() takes
          st.err_rot_rad = e.tail<3>().norm();
          rot_done = true;
        }
      }
      // at the goal to rounding: no step (teleop.control.safety.ERROR_FLOOR)
      if (e.squaredNorm() <= ERROR_FLOOR * ERROR_FLOOR) e.setZero();
      st.iterations = k + 1;
      const double n = e.head<3>().norm();
      if (n > p.max_error_m) e *= p.max_error_m / n;
      if (p.task == WEIGHTED_POSE) {  // teleop.ik.tasks.Task.weigh: the rotation rows times the weight
        e.tail<3>() *= p.orientation_weight;
        J.bottomRows<3>() *= p.orientation_weight;
      }
      const bool post = p.step.posture_weight > 0.0;
      if (post) robot.difference(q_ik, q_rest, d_post);
      std::string err = stepper.step(p.method, J, e, post ? &d_post : nullptr, p.step, st.mem, dq);
      if (k == 0) {  // the singularity measure, at the measured q (Robot.scaled_jacobian, Robot.conditioning)
        cond = scaled_cond(Jl0, std::min(p.cond_slowdown, p.cond_halt), &st.cond_bounded);
        st.cond = cond;
      }
      if (!err.empty()) throw std::runtime_error("SingularJacobianError: " + err);
      robot.integrate_scaled(q_ik, dq, p.alpha, q_next);
      robot.difference(q_ik, q_next, s);
      st.mem.took_step(s);
      q_ik = q_next;
    }
    robot.difference(q, q_ik, v_des);
    v_des /= p.dt;
  }

  // ---- IK toward the goal (or braking): v_des; returns the singularity measure for the safety layer
  double ik_toward_goal(CtlState &st, const Eigen::Ref<const VecX> &q, int &status) {
    v_des.setZero();
    double cond = st.cond_prev;
    const bool ik = st.mode != HALT && st.has_goal;
    bool rot_done = false;  // err_rot_rad: the angle of the task error's rotation part when the IK step runs
    if (st.has_goal && !ik) distance(T, st.goal, st.err_pos_m, st.err_rot_rad);
    if (ik) st.err_pos_m = (st.goal.translation() - T.translation()).norm();
    st.err.setZero();
    if (ik) {
      std::string fault;
      try {
        ik_steps(st, q, cond, rot_done);
        if (st.mode == HOLD) status = std::max(status, (int)STALE_HOLD);
      } catch (const std::exception &ex) {
        fault = ex.what();
        if (fault.empty()) fault = "exception";
      }
      if (!rot_done) distance(T, st.goal, st.err_pos_m, st.err_rot_rad);
      if (!fault.empty()) {
        st.faults += 1;
        if (!st.has_fault) { st.fault = "teleop.ik.kernel (C++) tick: " + fault + "\n"; st.has_fault = true; }
        st.mode = HALT;
        st.fault_braking = true;
        st.mem.reset();
        st.iterations = 0;
        v_des.setZero();
        cond = st.cond_prev;
        status = std::max(status, (int)HALTED);
      }
    } else {
      status = std::max(status, (int)HALTED);
    }
    return cond;
  }

  // ---- safety layer, velocity: the joint and end-effector speed limits and the singularity scaling on v_des
  void limit_velocity(CtlState &st, const Eigen::Ref<const VecX> &q, double cond, int &status) {
    const double k_v = uniform_scale(v_des, v_max);
    v_des *= k_v;
    tw.noalias() = Jl0 * v_des;
    const double lin = tw.head<3>().squaredNorm(), ang = tw.tail<3>().squaredNorm();
    const double k_c = std::min({1.0, p.max_ee_speed_mps / std::sqrt(std::max(lin, 1e-300)),
                                 p.max_ee_angular_speed_radps / std::sqrt(std::max(ang, 1e-300))});
    v_des *= k_c;
    if (k_v < 1.0 - STATUS_TOL || k_c < 1.0 - STATUS_TOL) status = std::max(status, (int)VELOCITY_CLAMPED);
    if (st.mode != HALT && st.has_goal) {
      const bool away = cond > p.cond_slowdown && leads_away(q, cond);
      double k_s = away ? 1.0 : singularity_scale(cond, p.cond_slowdown, p.cond_halt);
      if (st.singular_halt && cond > p.cond_slowdown && !away) k_s = 0.0;
      st.singular_halt = k_s == 0.0;
      if (k_s < 1.0) {
        v_des *= k_s;
        status = std::max(status, (int)(k_s == 0.0 ? SINGULAR_HALT : SINGULAR_SLOWDOWN));
      }
      st.cond_prev = cond;
    }
  }

  // ---- safety layer, command: v from v_des within the acceleration limit, the joint limits' box and the
  // end-effector speed limits; a command that is not finite brakes
  void limit_command(CtlState &st, const Eigen::Ref<const VecX> &q, int &status) {
    // acceleration limit: one factor on the change of velocity
    v = v_des - st.v;  // dv
    const double k_a = uniform_scale(v, dv_max);
    v = st.v + k_a * v;
    if (k_a < 1.0 - STATUS_TOL && status < VELOCITY_CLAMPED) status = VELOCITY_CLAMPED;
    position_box(q, st.v);
    bool hit = false;
    for (size_t k = 0; k < iq.size(); ++k) {
      const double vi = v(iv[k]);
      const double c = std::min(std::max(vi, box_lo(k)), box_hi(k));
      if (c != vi) {
        if (std::abs(c - vi) > STATUS_TOL * dv_max(iv[k])) hit = true;
        v(iv[k]) = c;
      }
    }
    if (hit) status = std::max(status, (int)JOINT_LIMIT);
    // the final command's end-effector speed: blending in v_prev may have raised it (Controller._ee_speed_pullback)
    tw.noalias() = Jl0 * v;
    const double excess = ee_speed_excess(tw);
    if (excess > 1.0) {
      st.ee_speed_over += ee_speed_pullback(st.v);
      if (excess > 1.0 + STATUS_TOL) status = std::max(status, (int)VELOCITY_CLAMPED);
    }
    if (!v.allFinite()) {
      for (Eigen::Index i = 0; i < v.size(); ++i)
        v(i) = st.v(i) - std::min(std::max(st.v(i), -dv_max(i)), dv_max(i));
      status = std::max(status, (int)REJECTED_INPUT);
    }
  }

  // One tick (teleop.control.controller.Controller.tick). ref_kind K_NONE: no reference.
  int tick(CtlState &st, const Eigen::Ref<const VecX> &q, int ref_kind, double age_s, bool new_target,
           const Vec3 &pos, const double *quat, bool relative, bool engaged, bool new_session,
           Eigen::Ref<VecX> q_cmd) {
    robot.fk_jacobian(q, T, Jl);
    Jl0 = Jl;
    st.T_ee = T; st.has_T_ee = true;
    st.iterations = 0;
    st.cond = NaN;
    TickGoal g;
    int status = goal_of(st, ref_kind, age_s, pos, quat, relative, engaged, new_session, g);
    const bool rejected = transitions(st, g, age_s, new_target);
    const double cond = ik_toward_goal(st, q, status);
    limit_velocity(st, q, cond, status);
    limit_command(st, q, status);
    st.v = v;
    robot.integrate_scaled(q, v, p.dt, q_tmp);
    for (Eigen::Index i = 0; i < q_tmp.size(); ++i) q_cmd(i) = std::min(std::max(q_tmp(i), lower(i)), upper(i));
    return rejected ? (int)REJECTED_INPUT : status;
  }
};
