// The offline solve (teleop.ik.solve): iterations of a step method with an active set at the joint limits, a
// halving line search and restarts, for the pose and position tasks.
#pragma once

#include "common.hpp"
#include "robot.hpp"
#include "stepper.hpp"

#include <chrono>

// ------------------------------------------------------------------ the offline solver
// teleop.ik.solve._attempt / run_restarts, for the pose and position tasks.

struct SolveParams {
  int method = DLS, task = POSE;
  double alpha = 1.0, tol_pos = 1e-6, tol_rot = 1e-5, tol_grad = 1e-9;
  int max_iters = 100;
  double max_step = 0.5;
  // s for one attempt (solve()'s time_budget, what is left of it): the attempt ends "time-budget" after the
  // iteration that spends it, unless that iteration converged. Infinite: no clock is read.
  double budget_s = INF;
  StepParams step;
};

struct SolveResult {
  bool converged = false;
  long iterations = 0;
  double pos_err = NaN, rot_err = NaN, grad_norm = NaN;
  int restarts_used = 0;
  std::string status = "max-iters";
};

struct Solver {
  Robot robot;
  VecX lower, upper;
  std::vector<int> iq, iv;
  pin::SE3 T;
  MatX Jl, J, J_new, Jw;
  VecX e, e_new, dq, q, q_new, q_best, g, JJg, s, q_tmp;
  std::vector<double> recent;
  Mat6 Jlog;
  Stepper stepper;
  std::vector<char> blocked, hit;

  Solver(const std::string &xml, const std::vector<std::string> &lock, const VecX &q_ref, const std::string &ee,
         const VecX &lower_, const VecX &upper_, const std::vector<int> &iq_, const std::vector<int> &iv_)
      : robot(xml, lock, q_ref, ee), lower(lower_), upper(upper_), iq(iq_), iv(iv_) {
    const int nq = robot.nq, nv = robot.nv;
    if (lower.size() != nq || upper.size() != nq) throw nb::value_error("limits do not match nq");
    Jl.resize(6, nv); dq.resize(nv); q.resize(nq); q_new.resize(nq); q_best.resize(nq); g.resize(nv);
    s.resize(nv); q_tmp.resize(nq);
    blocked.resize(iq.size()); hit.resize(iq.size());
  }

  void measure(const VecX &qq, int task, const pin::SE3 &tgt, VecX &ee, MatX &JJ) {
    robot.fk_jacobian(qq, T, Jl);
    if (task == POSE) pose_task(T, Jl, tgt, ee, JJ, Jlog); else position_task(T, Jl, tgt, ee, JJ);
  }
  void errors(int task, const VecX &ee, double &pe, double &re) const {
    if (task == POSE) {
      const pin::SE3 M = pin::exp6(pin::Motion(Vec6(ee)));
      pe = M.translation().norm(); re = ee.tail<3>().norm();
    } else { pe = ee.norm(); re = 0.0; }
  }
  void clamp(VecX &qq) const {
    for (Eigen::Index i = 0; i < qq.size(); ++i) qq(i) = std::min(std::max(qq(i), lower(i)), upper(i));
  }

  // alpha * step scaled to |dq|_inf <= max_step, with the joints it would push through a limit taken out
  // (an active set). Returns 0 ok, 1 not finite, 2 singular (text in err).
  // gd-bb's projected gradient step (teleop.ik.solve._projected_gradient_step): joints held at a limit
  // (on it, -grad E pointing out) are taken out of J before the one step call. 0 ok, 1 not finite.
  int projected_step(const SolveParams &sp, StepMemory &mem, std::string &err) {
    Jw = J;
    if (!iq.empty()) {
      g.noalias() = J.transpose() * e;
      for (size_t k = 0; k < iq.size(); ++k) {
        const double qa = q(iq[k]), d = g(iv[k]);
        if ((qa <= lower(iq[k]) && d < 0) || (qa >= upper(iq[k]) && d > 0)) Jw.col(iv[k]).setZero();
      }
    }
    err = stepper.step(sp.method, Jw, e, nullptr, sp.step, mem, dq);
    if (!err.empty()) return 2;
    dq *= sp.alpha;
    const double big = dq.size() ? dq.cwiseAbs().maxCoeff() : 0.0;
    if (!std::isfinite(big)) return 1;
    if (big > sp.max_step) dq *= sp.max_step / big;
    return 0;
  }

  int limited_step(const SolveParams &sp, StepMemory &mem, std::string &err) {
    Jw = J;
    std::fill(blocked.begin(), blocked.end(), 0);
    while (true) {
      err = stepper.step(sp.method, Jw, e, nullptr, sp.step, mem, dq);
      if (!err.empty()) return 2;
      dq *= sp.alpha;
      const double big = dq.size() ? dq.cwiseAbs().maxCoeff() : 0.0;
      if (!std::isfinite(big)) return 1;
      if (big > sp.max_step) dq *= sp.max_step / big;
      if (iq.empty()) return 0;
      robot.integrate(q, dq, q_tmp);
      bool any_new = false;
      for (size_t k = 0; k < iq.size(); ++k) {
        const double qn = q_tmp(iq[k]), d = dq(iv[k]);
        hit[k] = (qn < lower(iq[k]) && d < 0) || (qn > upper(iq[k]) && d > 0);
        if (hit[k] && !blocked[k]) any_new = true;
      }
      if (!any_new) return 0;
      MatX Jtry = J;
      for (size_t k = 0; k < iq.size(); ++k) {
        blocked[k] = blocked[k] || hit[k];
        if (blocked[k]) Jtry.col(iv[k]).setZero();
      }
      if (sp.method == LEFT_PINV || sp.method == RIGHT_PINV) {
        Eigen::JacobiSVD<MatX> svd(Jtry);
        const auto &w = svd.singularValues();
        const double c = w(w.size() - 1) <= 0.0 ? INF : w(0) / w(w.size() - 1);
        if (c > COND_MAX) return 0;
      }
      Jw = Jtry;
    }
  }

  // Halve dq until E at the new clamped q is <= bound.
  double descend(const SolveParams &sp, const pin::SE3 &tgt, double bound) {
    double E_new = INF;
    for (int h = 0; h <= 20; ++h) {
      robot.integrate(q, dq, q_new);
      clamp(q_new);
      measure(q_new, sp.task, tgt, e_new, J_new);
      E_new = 0.5 * e_new.squaredNorm();
      if (E_new <= bound) break;
      dq *= 0.5;
    }
    return E_new;
  }

  SolveResult attempt(const SolveParams &sp, const pin::SE3 &tgt, const VecX &q0, bool tall) {
    SolveResult r;
    StepMemory mem;
    mem.g_prev = VecX::Zero(robot.nv); mem.s_prev = VecX::Zero(robot.nv);
    q = q0;
    measure(q, sp.task, tgt, e, J);
    double E = 0.5 * e.squaredNorm();
    recent.assign(1, E);
    long it = 0;
    std::string status = "max-iters";
    const bool timed = std::isfinite(sp.budget_s);
    const auto t_start = std::chrono::steady_clock::now();
    while (true) {
      double pe, re;
      errors(sp.task, e, pe, re);
      g.noalias() = J.transpose() * e;
      if ((pe <= sp.tol_pos && re <= sp.tol_rot) || (tall && g.norm() <= sp.tol_grad)) { status = "converged"; break; }
      if (it >= sp.max_iters) break;
      std::string err;
      const int rc = sp.method == GD_BB ? projected_step(sp, mem, err) : limited_step(sp, mem, err);
      if (rc == 2) { status = "singular"; break; }
      if (rc == 1) { status = "stalled"; break; }
      double bound = E;
      if (sp.method == GD_BB) bound = *std::max_element(recent.begin(), recent.end());
      double E_new = descend(sp, tgt, bound);
      if (E_new > bound) {
        g.noalias() = J.transpose() * e;
        JJg.noalias() = J * g;
        const double den = JJg.squaredNorm();
        dq = g * (den > 0.0 ? e.dot(JJg) / den : 1.0);
        const double big = dq.size() ? dq.cwiseAbs().maxCoeff() : 0.0;
        if (big > sp.max_step) dq *= sp.max_step / big;
        E_new = descend(sp, tgt, bound);
      }
      ++it;
      if (E_new > bound) { status = "stalled"; break; }
      robot.difference(q, q_new, s);
      mem.took_step(s);
      q.swap(q_new); e.swap(e_new); J.swap(J_new); E = E_new;
      recent.push_back(E);
      if (recent.size() > 10) recent.erase(recent.begin());
      if (timed && std::chrono::duration<double>(std::chrono::steady_clock::now() - t_start).count() >= sp.budget_s) {
        double pe2, re2;
        errors(sp.task, e, pe2, re2);
        g.noalias() = J.transpose() * e;
        if (!((pe2 <= sp.tol_pos && re2 <= sp.tol_rot) || (tall && g.norm() <= sp.tol_grad))) {
          status = "time-budget";
          break;
        }
      }
    }
    double pe, re;
    errors(sp.task, e, pe, re);
    r.converged = status == "converged"; r.iterations = it; r.pos_err = pe; r.rot_err = re;
    r.grad_norm = (J.transpose() * e).norm(); r.status = status;
    return r;
  }

  // From starts[0], then the other rows in order: the first converged attempt, else the smallest error.
  SolveResult solve(const SolveParams &sp, const pin::SE3 &tgt, const Eigen::Ref<const RowMatX> &starts,
                    Eigen::Ref<VecX> q_out) {
    const bool tall = (sp.task == POSE ? 6 : 3) > robot.nv;
    SolveResult best;
    bool have = false;
    long total = 0;
    for (Eigen::Index i = 0; i < starts.rows(); ++i) {
      SolveResult r = attempt(sp, tgt, starts.row(i).transpose(), tall);
      total += r.iterations;
      r.restarts_used = (int)i;
      if (!have || r.converged || (!best.converged && r.pos_err + r.rot_err < best.pos_err + best.rot_err)) {
        best = r; have = true; q_best = q;
      }
      if (r.converged) break;
    }
    best.iterations = total;
    q_out = q_best;
    return best;
  }
};
