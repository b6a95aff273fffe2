// The IK step methods (teleop.ik.methods): dq for one (J, e) by each method, in a workspace sized once per
// (m, n) so that a step allocates nothing; the one-sided Jacobi SVD and the cheap bound on cond(J).
#pragma once

#include "common.hpp"

// ------------------------------------------------------------------ the step methods
enum Method { PINV = 0, LEFT_PINV, RIGHT_PINV, DLS, TRANSPOSE, GD, GD_BB, N_METHODS };
static const char *METHOD_NAMES[N_METHODS] = {"pinv", "left-pinv", "right-pinv", "dls",
                                              "transpose", "gd", "gd-bb"};

struct StepParams {  // teleop.ik.methods.StepState's parameters
  double rcond = 1e-6, damping = 3e-3, lm_weight = 1.0, posture_weight = 0.0;
  bool buss = true;
  double bb_alpha0 = 0.5, bb_alpha_min = 1e-3, bb_alpha_max = 1e8;
  int bb_memory = 3;
  double bb_tau0 = 0.5;
  bool bb_nonconvex_max = false;
};

static const int BB_MEMORY_MAX = 64;

struct StepMemory {  // gd-bb's memory (StepState.g_prev, s_prev, bb_alpha, bb_short, bb_tau)
  VecX g_prev, s_prev;
  bool has_g = false, has_s = false, has_alpha = false, has_tau = false;
  double bb_alpha = 0.0, bb_tau = 0.0;
  double bb_short[BB_MEMORY_MAX];  // the last values of s^T y / y^T y, oldest first
  int n_short = 0;
  void reset() { has_g = has_s = has_alpha = has_tau = false; n_short = 0; }
  void took_step(const VecX &s) {
    if (has_g) { s_prev = s; has_s = true; }
  }
};

static const double COND_MAX = 1e8;  // teleop.linalg.COND_MAX

// Workspace of one step: every buffer sized once per (m, n), so a step allocates nothing.
struct Stepper {
  Eigen::Index m = -1, n = -1;
  MatX B, V, G, Jt;  // Jacobi SVD: B (p x r, p >= r) and V (r x r); Gram matrix; J^T
  MatX Li, Gi, P;    // cond_upper_bound: L^-1, G^-1, a square (k x k)
  VecX sigma, x_m, x_n, z, g, y, u;
  Eigen::SelfAdjointEigenSolver<MatX> eig;
  Eigen::PartialPivLU<MatX> lu;
  Eigen::LLT<MatX> llt;
  int sweeps = 0;

  void size(Eigen::Index m_, Eigen::Index n_) {
    if (m_ == m && n_ == n) return;
    m = m_; n = n_;
    Eigen::Index p = std::max(m, n), r = std::min(m, n), k = std::min(m, n);
    B.resize(p, r); V.resize(r, r); sigma.resize(r);
    G.resize(k, k); Jt.resize(n, m);
    Li.resize(k, k); Gi.resize(k, k); P.resize(k, k);
    x_m.resize(m); x_n.resize(n); z.resize(n); g.resize(n); y.resize(n); u.resize(std::max(m, n));
    eig = Eigen::SelfAdjointEigenSolver<MatX>(k);
    lu = Eigen::PartialPivLU<MatX>(k);
    llt = Eigen::LLT<MatX>(k);
  }

  // One-sided (Hestenes) Jacobi SVD of J: B = J (tall or square) or J^T (wide); B V -> columns U Sigma.
  // Relative accuracy for small singular values (Demmel & Veselic), unlike the eigenvalues of J J^T.
  void jacobi(const MatX &J) {
    if (m >= n) B = J; else B = J.transpose();
    const Eigen::Index r = B.cols();
    V.setIdentity();
    const double eps = std::numeric_limits<double>::epsilon();
    for (sweeps = 0; sweeps < 60; ++sweeps) {
      bool rotated = false;
      double worst = 0.0;  // the largest |cos| between two columns met in this sweep
      // squared column norms, fresh each sweep and updated exactly by each rotation within it
      for (Eigen::Index i = 0; i < r; ++i) sigma(i) = B.col(i).squaredNorm();
      for (Eigen::Index i = 0; i + 1 < r; ++i)
        for (Eigen::Index j = i + 1; j < r; ++j) {
          const double a = sigma(i), b = sigma(j), c = B.col(i).dot(B.col(j));
          if (std::abs(c) <= eps * std::sqrt(a * b) || c == 0.0) continue;
          rotated = true;
          worst = std::max(worst, std::abs(c) / std::sqrt(a * b));
          const double zeta = (b - a) / (2.0 * c);
          const double t = std::copysign(1.0, zeta) / (std::abs(zeta) + std::sqrt(1.0 + zeta * zeta));
          const double cs = 1.0 / std::sqrt(1.0 + t * t), sn = cs * t;
          sigma(i) = a - t * c;  // the rotation zeroes c: the norms move by -/+ t c
          sigma(j) = b + t * c;
          for (Eigen::Index k = 0; k < B.rows(); ++k) {
            const double bi = B(k, i), bj = B(k, j);
            B(k, i) = cs * bi - sn * bj; B(k, j) = sn * bi + cs * bj;
          }
          for (Eigen::Index k = 0; k < r; ++k) {
            const double vi = V(k, i), vj = V(k, j);
            V(k, i) = cs * vi - sn * vj; V(k, j) = sn * vi + cs * vj;
          }
        }
      // cyclic Jacobi converges quadratically: a sweep that started within 1e-8 of orthogonal columns leaves
      // them within ~1e-16, so the sweep that would only confirm it is skipped
      if (!rotated || worst < 1e-8) { ++sweeps; break; }
    }
    for (Eigen::Index k = 0; k < r; ++k) sigma(k) = B.col(k).norm();
  }

  // out = J+ x with the Jacobi factors (W+ = 1/sigma above rcond * sigma_max, else 0).
  void pinv_apply(const Eigen::Ref<const VecX> &x, double rcond, Eigen::Ref<VecX> out) const {
    const double smax = sigma.size() ? sigma.maxCoeff() : 0.0, cut = rcond * smax;
    out.setZero();
    for (Eigen::Index k = 0; k < sigma.size(); ++k) {
      const double s = sigma(k);
      if (!(s > cut)) continue;
      if (m >= n) out.noalias() += V.col(k) * (B.col(k).dot(x) / (s * s));   // J = W V^T
      else out.noalias() += B.col(k) * (V.col(k).dot(x) / (s * s));          // J^T = W V^T
    }
  }

  // An upper bound on cond(J), cheap, from the Gram matrix G (k x k) and its Cholesky factor L (docs/METHODS.md):
  // cond(J)^2 = lam_max / lam_min of G <= trace(G) trace(G^-1), trace(G^-1) = |L^-1|_F^2 (up to k^2 cond^2, the
  // cheapest); when that is not below `below`, the tighter lam_max(G) <= |G^2|_F^(1/2) (= (sum lam^4)^(1/4))
  // and 1 / lam_min(G) <= |G^-2|_F^(1/2), G^-1 = L^-T L^-1: cond(J)^2 <= (|G^2|_F |G^-2|_F)^(1/2) (up to
  // k^(1/2) cond^2). Infinity when G is not positive definite.
  double cond_upper_bound(const MatX &J, bool tall_side, double below) {
    if (tall_side) G.noalias() = J.transpose() * J; else G.noalias() = J * J.transpose();
    llt.compute(G);
    if (llt.info() != Eigen::Success) return INF;
    Li.setIdentity();
    llt.matrixL().solveInPlace(Li);
    const double bt = G.trace() * Li.squaredNorm();
    double b = std::isfinite(bt) && bt > 0.0 ? std::sqrt(bt) * (1.0 + 1e-9) : INF;
    if (b < below) return b;
    Gi.noalias() = Li.transpose() * Li;
    P.noalias() = G * G;
    const double g2 = P.norm();
    P.noalias() = Gi * Gi;
    const double bf = std::sqrt(g2 * P.norm());
    if (std::isfinite(bf) && bf > 0.0) b = std::min(b, std::sqrt(bf) * (1.0 + 1e-9));
    return b;
  }

  // Gram matrix of the smaller side and its eigenvalues: cond(J) = sqrt(lam_max / lam_min).
  double gram_cond(const MatX &J, bool tall_side) {
    if (tall_side) G.noalias() = J.transpose() * J; else G.noalias() = J * J.transpose();
    eig.compute(G, Eigen::EigenvaluesOnly);
    const double lo = eig.eigenvalues()(0), hi = eig.eigenvalues()(G.rows() - 1);
    if (hi <= 0.0 || lo <= hi / (COND_MAX * COND_MAX)) return lo <= 0.0 ? INF : std::sqrt(hi / lo);
    return -1.0;  // regular
  }

  // dq = J^T S^-1 e with S (m x m) factored in `fac`, plus the posture term z - J^T S^-1 J z when asked: the right
  // pseudo-inverse (S = J J^T) and damped least squares on a wide or square J (S = J J^T + lambda^2 I).
  template <class Fac>
  void solve_right(const Fac &fac, const MatX &J, const VecX &e, bool post, Eigen::Ref<VecX> dq) {
    x_m = fac.solve(e);
    dq.noalias() = J.transpose() * x_m;
    if (post) {
      u.head(m).noalias() = J * z;
      x_m = fac.solve(u.head(m));
      dq += z;
      dq.noalias() -= J.transpose() * x_m;
    }
  }
  // dq = S^-1 J^T e with S (n x n) factored in `fac`, plus z - S^-1 J^T J z: the left pseudo-inverse
  // (S = J^T J) and damped least squares on a tall J (S = J^T J + lambda^2 I).
  template <class Fac>
  void solve_left(const Fac &fac, const MatX &J, const VecX &e, bool post, Eigen::Ref<VecX> dq) {
    x_n.noalias() = J.transpose() * e;
    dq = fac.solve(x_n);
    if (post) {
      x_m.noalias() = J * z;
      x_n.noalias() = J.transpose() * x_m;
      dq += z - fac.solve(x_n);
    }
  }

  // Damped least squares on a 6-row J (the pose task of an arm with n >= 6 joints) in fixed-size 6 x 6
  // arithmetic: A = J J^T + lambda^2 I built from the columns (rank-one updates), its Cholesky factor, and
  // dq = J^T A^-1 e (+ z - J^T A^-1 J z).
  Mat6 A6;
  void dls6(const MatX &J, const VecX &e, bool post, double lam2, Eigen::Ref<VecX> dq) {
    A6.setZero();
    for (Eigen::Index k = 0; k < n; ++k) {
      const auto c = J.col(k).head<6>();
      A6.noalias() += c * c.transpose();
    }
    A6.diagonal().array() += lam2;
    Eigen::LLT<Mat6> f(A6);
    const Vec6 e6 = e.head<6>();
    Vec6 x = f.solve(e6);
    dq.noalias() = J.transpose() * x;
    if (post) {
      const Vec6 u6 = J * z;
      x = f.solve(u6);
      dq += z;
      dq.noalias() -= J.transpose() * x;
    }
  }

  // pinv: dq = J+ e (+ z - J+ J z) with the Jacobi factors.
  void step_pinv(const MatX &J, const VecX &e, bool post, double rcond, Eigen::Ref<VecX> dq) {
    jacobi(J);
    pinv_apply(e, rcond, dq);
    if (post) {
      x_m.noalias() = J * z;
      pinv_apply(x_m, rcond, x_n);
      dq += z - x_n;
    }
  }
  // The closed-form left and right pseudo-inverses (an LU of the Gram matrix): "" or the error text.
  std::string step_left_pinv(const MatX &J, const VecX &e, bool post, Eigen::Ref<VecX> dq) {
    if (m < n)
      return "left pseudo-inverse needs a tall matrix (rows >= columns), got " + std::to_string(m) + "x" +
             std::to_string(n);
    double c = gram_cond(J, true);
    if (c >= 0.0) return "left pseudo-inverse: condition number " + std::to_string(c) + " exceeds 1e+08";
    lu.compute(G);
    solve_left(lu, J, e, post, dq);
    return "";
  }
  std::string step_right_pinv(const MatX &J, const VecX &e, bool post, Eigen::Ref<VecX> dq) {
    if (m > n)
      return "right pseudo-inverse needs a wide matrix (rows <= columns), got " + std::to_string(m) + "x" +
             std::to_string(n);
    double c = gram_cond(J, false);
    if (c >= 0.0) return "right pseudo-inverse: condition number " + std::to_string(c) + " exceeds 1e+08";
    lu.compute(G);
    solve_right(lu, J, e, post, dq);
    return "";
  }
  // Damped least squares, lambda^2 = damping^2 + lm_weight E (Levenberg-Marquardt's error term).
  void step_dls(const MatX &J, const VecX &e, bool post, const StepParams &p, Eigen::Ref<VecX> dq) {
    const double lam2 = p.damping * p.damping + p.lm_weight * 0.5 * e.squaredNorm();
    if (m == 6 && n >= 6) { dls6(J, e, post, lam2, dq); return; }
    if (m <= n) G.noalias() = J * J.transpose(); else G.noalias() = J.transpose() * J;
    G.diagonal().array() += lam2;
    llt.compute(G);
    if (m <= n) solve_right(llt, J, e, post, dq); else solve_left(llt, J, e, post, dq);
  }
  // The Jacobian transpose, with Buss's step length when asked.
  void step_transpose(const MatX &J, const VecX &e, bool buss, Eigen::Ref<VecX> dq) {
    g.noalias() = J.transpose() * e;
    dq = g;
    if (buss) {
      x_m.noalias() = J * g;
      const double den = x_m.squaredNorm();
      if (den > 0.0) dq *= e.dot(x_m) / den;
    }
  }
  // Gradient descent with Barzilai-Borwein steps (ABBmin's choice between the short and the long one).
  void step_gd_bb(const MatX &J, const VecX &e, const StepParams &p, StepMemory &mem, Eigen::Ref<VecX> dq) {
    g.noalias() = -(J.transpose() * e);  // grad E
    double a = mem.has_alpha ? mem.bb_alpha : p.bb_alpha0;
    if (mem.has_g && mem.has_s) {
      y = g - mem.g_prev;
      const double sy = mem.s_prev.dot(y), ss = mem.s_prev.squaredNorm(), yy = y.squaredNorm();
      if (sy > 0.0 && yy > 0.0) {
        const double a_short = sy / yy, a_long = ss / sy;  // the lecture's formula, and BB's other one
        const int cap = std::max(1, std::min(p.bb_memory, BB_MEMORY_MAX));
        if (mem.n_short >= cap) {  // keep the last cap values
          const int drop = mem.n_short - cap + 1;
          for (int i = drop; i < mem.n_short; ++i) mem.bb_short[i - drop] = mem.bb_short[i];
          mem.n_short -= drop;
        }
        mem.bb_short[mem.n_short++] = a_short;
        const double tau = mem.has_tau ? mem.bb_tau : p.bb_tau0;
        if (a_short / a_long < tau) {  // cos^2(s, y) small: the smallest recent short step (ABBmin)
          a = mem.bb_short[0];
          for (int i = 1; i < mem.n_short; ++i) a = std::min(a, mem.bb_short[i]);
          mem.bb_tau = 0.9 * tau;
        } else {
          a = a_long;
          mem.bb_tau = 1.1 * tau;
        }
        mem.has_tau = true;
      } else if (p.bb_nonconvex_max) {
        a = p.bb_alpha_max;
      }
    }
    a = std::min(std::max(a, p.bb_alpha_min), p.bb_alpha_max);
    mem.bb_alpha = a; mem.has_alpha = true;
    mem.g_prev = g; mem.has_g = true; mem.has_s = false;
    dq = -a * g;
  }

  // dq for one method. Returns "" or an error text (a closed form meeting a singular J).
  std::string step(int method, const MatX &J, const VecX &e, const VecX *d_post, const StepParams &p,
                   StepMemory &mem, Eigen::Ref<VecX> dq) {
    size(J.rows(), J.cols());
    const bool post = d_post != nullptr && p.posture_weight > 0.0;
    if (post) z = p.posture_weight * (*d_post);
    switch (method) {
      case PINV: step_pinv(J, e, post, p.rcond, dq); return "";
      case LEFT_PINV: return step_left_pinv(J, e, post, dq);
      case RIGHT_PINV: return step_right_pinv(J, e, post, dq);
      case DLS: step_dls(J, e, post, p, dq); return "";
      case TRANSPOSE: step_transpose(J, e, p.buss, dq); return "";
      case GD:
        dq.noalias() = J.transpose() * e;
        return "";
      case GD_BB: step_gd_bb(J, e, p, mem, dq); return "";
    }
    return "unknown method " + std::to_string(method);
  }
};

inline int method_id(const std::string &name) {
  for (int i = 0; i < N_METHODS; ++i) if (name == METHOD_NAMES[i]) return i;
  throw nb::value_error(("unknown IK method '" + name + "'").c_str());
}
