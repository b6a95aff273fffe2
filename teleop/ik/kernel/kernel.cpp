// teleop's compiled hot path: the whole controller tick, every IK step method and the offline solve on
// Pinocchio's own algorithms (header-only), with preallocated buffers. The numpy code in teleop/ik and
// teleop/control is the readable reference; tests/test_kernel.py holds the two to each other.
//
// Conventions are those of the Python code (teleop/robot.py, teleop/ik/tasks.py, teleop/ik/methods.py,
// teleop/control/controller.py): J_local is the LOCAL frame Jacobian of the end-effector; the pose task error
// is e = log6(T_ee^-1 T_target) in the end-effector frame with J = Jlog6(M^-1) J_local (de/dq = -J); the
// position task is e = p_target - p_ee in world axes with J = R_ee J_local[:3].
//
// Arrays cross the boundary as float64 C-contiguous numpy arrays and are never converted: a wrong dtype
// or layout is a TypeError, not a silent copy that would swallow an output.

#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

// numpy's C API for the per-tick calls: reading a float64 array's data pointer costs a few checks, where
// nanobind's ndarray caster (kept for everything else) costs about a microsecond per call of the tick.
#define NPY_NO_DEPRECATED_API NPY_2_0_API_VERSION
#include <numpy/arrayobject.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/model.hpp>
#include <pinocchio/multibody/data.hpp>
#include <pinocchio/multibody/model.hpp>
#include <pinocchio/parsers/urdf.hpp>
#include <pinocchio/spatial/explog.hpp>

#include "shaping.hpp"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/LU>

#include <algorithm>
#include <cstring>
#include <cmath>
#include <limits>
#include <stdexcept>
#include <string>
#include <vector>

namespace nb = nanobind;
namespace pin = pinocchio;
namespace shaping = teleop::shaping;

using VecX = Eigen::VectorXd;
using MatX = Eigen::MatrixXd;
using Vec3 = Eigen::Vector3d;
using Vec6 = Eigen::Matrix<double, 6, 1>;
using Mat6 = Eigen::Matrix<double, 6, 6>;
using RowMatX = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

using Arr1 = nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Arr2 = nb::ndarray<double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using In1 = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;  // read-only accepted
using In2 = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;

static const double INF = std::numeric_limits<double>::infinity();
static const double NaN = std::numeric_limits<double>::quiet_NaN();

// ------------------------------------------------------------------ array helpers
// A 1-d float64 C-contiguous numpy array of n entries: its data; else TypeError (dtype, layout, not an array)
// or ValueError (size, read-only output). Never a conversion copy.
static double *np_vec(PyObject *o, npy_intp n, const char *what, bool out) {
  if (!PyArray_Check(o)) throw nb::type_error((std::string(what) + ": expected a numpy float64 array").c_str());
  PyArrayObject *a = (PyArrayObject *)o;
  if (PyArray_TYPE(a) != NPY_DOUBLE || PyArray_NDIM(a) != 1 || !PyArray_IS_C_CONTIGUOUS(a) || !PyArray_ISNOTSWAPPED(a))
    throw nb::type_error((std::string(what) + ": expected a 1-d C-contiguous float64 array").c_str());
  if (PyArray_DIM(a, 0) != n)
    throw nb::value_error((std::string(what) + ": expected " + std::to_string(n) + " entries, got " +
                           std::to_string(PyArray_DIM(a, 0))).c_str());
  if (out && !PyArray_ISWRITEABLE(a)) throw nb::value_error((std::string(what) + ": the array is read-only").c_str());
  return (double *)PyArray_DATA(a);
}
static PyObject *np_new(npy_intp n) {
  PyObject *o = PyArray_SimpleNew(1, &n, NPY_DOUBLE);
  if (!o) throw nb::python_error();
  return o;
}

static Eigen::Map<VecX> vec(Arr1 &a, Eigen::Index n, const char *what) {
  if ((Eigen::Index)a.shape(0) != n)
    throw nb::value_error((std::string(what) + ": expected " + std::to_string(n) + " entries, got " +
                           std::to_string(a.shape(0))).c_str());
  return Eigen::Map<VecX>(a.data(), n);
}
static Eigen::Map<const VecX> cvec(const In1 &a, Eigen::Index n, const char *what) {
  if ((Eigen::Index)a.shape(0) != n)
    throw nb::value_error((std::string(what) + ": expected " + std::to_string(n) + " entries, got " +
                           std::to_string(a.shape(0))).c_str());
  return Eigen::Map<const VecX>(a.data(), n);
}
static Eigen::Map<const RowMatX> cmat(const In2 &a, Eigen::Index r, Eigen::Index c, const char *what) {
  if ((Eigen::Index)a.shape(0) != r || (Eigen::Index)a.shape(1) != c)
    throw nb::value_error((std::string(what) + ": expected shape (" + std::to_string(r) + ", " +
                           std::to_string(c) + "), got (" + std::to_string(a.shape(0)) + ", " +
                           std::to_string(a.shape(1)) + ")").c_str());
  return Eigen::Map<const RowMatX>(a.data(), r, c);
}
static Eigen::Map<RowMatX> mat(Arr2 &a, Eigen::Index r, Eigen::Index c, const char *what) {
  if ((Eigen::Index)a.shape(0) != r || (Eigen::Index)a.shape(1) != c)
    throw nb::value_error((std::string(what) + ": expected shape (" + std::to_string(r) + ", " +
                           std::to_string(c) + "), got (" + std::to_string(a.shape(0)) + ", " +
                           std::to_string(a.shape(1)) + ")").c_str());
  return Eigen::Map<RowMatX>(a.data(), r, c);
}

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

  // dq for one method. Returns "" or an error text (a closed form meeting a singular J).
  std::string step(int method, const MatX &J, const VecX &e, const VecX *d_post, const StepParams &p,
                   StepMemory &mem, Eigen::Ref<VecX> dq) {
    size(J.rows(), J.cols());
    const bool post = d_post != nullptr && p.posture_weight > 0.0;
    if (post) z = p.posture_weight * (*d_post);
    switch (method) {
      case PINV: {
        jacobi(J);
        pinv_apply(e, p.rcond, dq);
        if (post) {
          x_m.noalias() = J * z;
          pinv_apply(x_m, p.rcond, x_n);
          dq += z - x_n;
        }
        return "";
      }
      case LEFT_PINV: {
        if (m < n)
          return "left pseudo-inverse needs a tall matrix (rows >= columns), got " + std::to_string(m) + "x" +
                 std::to_string(n);
        double c = gram_cond(J, true);
        if (c >= 0.0) return "left pseudo-inverse: condition number " + std::to_string(c) + " exceeds 1e+08";
        lu.compute(G);
        solve_left(lu, J, e, post, dq);
        return "";
      }
      case RIGHT_PINV: {
        if (m > n)
          return "right pseudo-inverse needs a wide matrix (rows <= columns), got " + std::to_string(m) + "x" +
                 std::to_string(n);
        double c = gram_cond(J, false);
        if (c >= 0.0) return "right pseudo-inverse: condition number " + std::to_string(c) + " exceeds 1e+08";
        lu.compute(G);
        solve_right(lu, J, e, post, dq);
        return "";
      }
      case DLS: {
        const double lam2 = p.damping * p.damping + p.lm_weight * 0.5 * e.squaredNorm();
        if (m == 6 && n >= 6) { dls6(J, e, post, lam2, dq); return ""; }
        if (m <= n) G.noalias() = J * J.transpose(); else G.noalias() = J.transpose() * J;
        G.diagonal().array() += lam2;
        llt.compute(G);
        if (m <= n) solve_right(llt, J, e, post, dq); else solve_left(llt, J, e, post, dq);
        return "";
      }
      case TRANSPOSE: {
        g.noalias() = J.transpose() * e;
        dq = g;
        if (p.buss) {
          x_m.noalias() = J * g;
          const double den = x_m.squaredNorm();
          if (den > 0.0) dq *= e.dot(x_m) / den;
        }
        return "";
      }
      case GD:
        dq.noalias() = J.transpose() * e;
        return "";
      case GD_BB: {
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
        return "";
      }
    }
    return "unknown method " + std::to_string(method);
  }
};

// ------------------------------------------------------------------ the robot
static pin::FrameIndex find_frame(const pin::Model &model, const std::string &name) {
  const pin::FrameType types[] = {pin::BODY, pin::OP_FRAME, pin::FIXED_JOINT, pin::JOINT};
  for (auto t : types)
    if (model.existFrame(name, t)) return model.getFrameId(name, t);
  throw nb::value_error(("unknown end-effector frame '" + name + "'").c_str());
}

// Build the model from URDF text and reduce it exactly as teleop.robot.Robot does (the joints to lock and
// the full model's reference q come from Python, so both agree by construction; the tests check FK).
static pin::Model build_model(const std::string &xml, const std::vector<std::string> &lock,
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
static void pose_task(const pin::SE3 &T, const MatX &Jl, const pin::SE3 &target, VecX &e, MatX &J, Mat6 &Jlog) {
  const pin::SE3 M = T.actInv(target);
  e = pin::log6(M).toVector();
  pin::Jlog6(M.inverse(), Jlog);
  J.resize(6, Jl.cols());  // no-op at the right size
  for (Eigen::Index k = 0; k < Jl.cols(); ++k) J.col(k).head<6>().noalias() = Jlog * Jl.col(k).head<6>();
}
static void position_task(const pin::SE3 &T, const MatX &Jl, const pin::SE3 &target, VecX &e, MatX &J) {
  e = target.translation() - T.translation();
  J.noalias() = T.rotation() * Jl.topRows(3);
}

static void distance(const pin::SE3 &a, const pin::SE3 &b, double &dp, double &dr) {
  dp = (b.translation() - a.translation()).norm();
  dr = pin::log3(Eigen::Matrix3d(a.rotation().transpose() * b.rotation())).norm();
}

static pin::SE3 se3_from(const Eigen::Ref<const Vec3> &p, const double *xyzw) {
  Eigen::Quaterniond qt(xyzw[3], xyzw[0], xyzw[1], xyzw[2]);
  return pin::SE3(qt.normalized().toRotationMatrix(), p);
}
static void se3_to(const pin::SE3 &T, double *out16) {  // row-major 4 x 4 homogeneous matrix
  Eigen::Map<Eigen::Matrix<double, 4, 4, Eigen::RowMajor>> M(out16);
  M.setIdentity();
  M.topLeftCorner<3, 3>() = T.rotation();
  M.topRightCorner<3, 1>() = T.translation();
}
static pin::SE3 se3_of(const double *m16) {
  Eigen::Map<const Eigen::Matrix<double, 4, 4, Eigen::RowMajor>> M(m16);
  return pin::SE3(Eigen::Matrix3d(M.topLeftCorner<3, 3>()), Vec3(M.topRightCorner<3, 1>()));
}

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

static double uniform_scale(const VecX &v, const VecX &limit) {
  double k = 1.0;
  for (Eigen::Index i = 0; i < v.size(); ++i) {
    const double a = std::abs(v(i));
    if (a > limit(i)) k = std::min(k, limit(i) / a);
  }
  return k;
}
static double stopping_speed(double d, double a, double dt) {
  const double adt = a * dt;
  return adt * (std::sqrt(2.0 * std::max(d, 0.0) / (adt * dt) + 0.25) - 0.5);
}
constexpr double SINGULAR_SNAP = 0.02;  // teleop.control.safety.SINGULAR_SNAP
static double singularity_scale(double cond, double low, double high) {  // teleop.control.safety's
  if (!std::isfinite(cond) || cond >= high) return 0.0;
  if (cond <= low) return 1.0;
  const double k = (high - cond) / (high - low);
  return k <= SINGULAR_SNAP ? 0.0 : k;
}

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

  // One tick (teleop.control.controller.Controller.tick). ref_kind K_NONE: no reference.
  int tick(CtlState &st, const Eigen::Ref<const VecX> &q, int ref_kind, double age_s, bool new_target,
           const Vec3 &pos, const double *quat, bool relative, bool engaged, bool new_session,
           Eigen::Ref<VecX> q_cmd) {
    int status = OK;
    robot.fk_jacobian(q, T, Jl);
    Jl0 = Jl;
    st.T_ee = T; st.has_T_ee = true;
    st.iterations = 0;
    st.cond = NaN;

    // ---- goal (Controller._goal)
    st.captured = false;
    bool has_goal = false, fresh = false;
    pin::SE3 goal;
    const bool has_ref = ref_kind != K_NONE;
    if (has_ref) {
      if (ref_kind == K_INTERPOLATED) status = INTERPOLATED;
      else if (ref_kind == K_EXTRAPOLATED) status = EXTRAPOLATED;
      fresh = engaged && age_s <= p.hold_after_s && !st.inhibit;
      const pin::SE3 T_op = se3_from(pos, quat);
      if (!relative) {
        st.engaged = engaged; st.has_clutch = false;
        has_goal = engaged;
        if (engaged) goal = T_op;
      } else {
        if (engaged && (!st.engaged || !st.has_clutch || new_session)) {
          st.clutch_ee = T; st.clutch_op = T_op; st.has_clutch = true;
          st.captured = true;
          st.mem.reset();
        }
        st.engaged = engaged;
        if (!engaged || !st.has_clutch) {
          fresh = false;
        } else {
          const Eigen::Matrix3d R = T_op.rotation() * st.clutch_op.rotation().transpose() * st.clutch_ee.rotation();
          const Vec3 pp = st.clutch_ee.translation() + (T_op.translation() - st.clutch_op.translation());
          goal = pin::SE3(R, pp);
          has_goal = true;
        }
      }
    }

    // ---- mode transitions
    const double age = has_ref ? age_s : INF;
    bool rejected = false;
    if (st.mode == HALT) {
      if (st.fault_braking) st.fault_braking = st.v.cwiseAbs().maxCoeff() != 0.0;
      if (!st.fault_braking && fresh && has_goal) {
        double dp, dr;
        distance(T, goal, dp, dr);
        if (st.captured || (dp <= p.resume_distance_m && dr <= p.resume_angle_rad)) st.mode = TRACK;
        else if (new_target) rejected = true;
      }
    } else if (age > p.halt_after_s) {
      st.mode = HALT;
    } else if (!fresh) {
      st.mode = HOLD;
    } else {
      st.mode = TRACK;
    }
    if (st.mode == TRACK && has_goal) {
      st.goal = goal; st.has_goal = true;
      if (new_target && p.method == GD_BB) st.mem.reset();
    }

    // ---- IK toward the goal (or braking)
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

    // ---- safety layer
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
    st.v = v;
    robot.integrate_scaled(q, v, p.dt, q_tmp);
    for (Eigen::Index i = 0; i < q_tmp.size(); ++i) q_cmd(i) = std::min(std::max(q_tmp(i), lower(i)), upper(i));
    return rejected ? (int)REJECTED_INPUT : status;
  }
};

// ------------------------------------------------------------------ the offline solver
// teleop.ik.solve._attempt / run_restarts, for the pose and position tasks.
#include <chrono>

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

// ------------------------------------------------------------------ bindings
static int method_id(const std::string &name) {
  for (int i = 0; i < N_METHODS; ++i) if (name == METHOD_NAMES[i]) return i;
  throw nb::value_error(("unknown IK method '" + name + "'").c_str());
}

// ------------------------------------------------------------------ the simulated arm
// teleop.sim.SimulatedArm.step, operation for operation (its constants are read off the Python object, so
// the two give the same bits; tests/test_kernel_pipeline.py holds them together).
struct SimArm {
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

  // one dt toward q_command (nq, finite); q is the new measured configuration
  void step(const Eigen::Ref<const VecX> &q_command) {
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

// ------------------------------------------------------------------ one log row (teleop.record.schema)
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
  std::vector<uint8_t> row;  // the running row (starts as teleop.record.schema.empty_row)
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
  CtlState st;
  RowWriter rows;
  VecX q_start, q_cmd;
  int last_status = 0;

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
    q_start = sim.q;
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
    sim.step(q_cmd);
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

// Pipeline.run / run_range (bound below)
static int64_t pipeline_run(Pipeline &pl, nb::handle recv_, nb::handle seq_, nb::handle session_, nb::handle mode_,
                     nb::handle engaged_, nb::handle p_, nb::handle q_, nb::handle index_, nb::handle deadline_,
                     nb::handle dli_, nb::handle ticks_, int64_t inhibit_tick, nb::handle rows_, int64_t begin,
                     int64_t end) {
        auto arr = [](nb::handle h, int type, const char *what) {
          if (!PyArray_Check(h.ptr())) throw nb::type_error((std::string(what) + ": expected a numpy array").c_str());
          PyArrayObject *a = (PyArrayObject *)h.ptr();
          if (PyArray_TYPE(a) != type || !PyArray_IS_C_CONTIGUOUS(a))
            throw nb::type_error((std::string(what) + ": wrong dtype or not C-contiguous").c_str());
          return a;
        };
        PyArrayObject *recv = arr(recv_, NPY_DOUBLE, "recv_s"), *seq = arr(seq_, NPY_INT64, "seq"),
                      *ses = arr(session_, NPY_INT32, "session"), *mode = arr(mode_, NPY_UINT8, "mode"),
                      *eng = arr(engaged_, NPY_UINT8, "engaged"), *pp = arr(p_, NPY_DOUBLE, "p"),
                      *qq = arr(q_, NPY_DOUBLE, "q"), *idx = arr(index_, NPY_INT64, "target_index"),
                      *dl = arr(deadline_, NPY_DOUBLE, "deadline_s"), *dli = arr(dli_, NPY_INT64, "deadline_index"),
                      *tk = arr(ticks_, NPY_INT64, "ticks");
        const npy_intp nt = PyArray_SIZE(recv), n = PyArray_SIZE(dl);
        if (PyArray_SIZE(seq) != nt || PyArray_SIZE(ses) != nt || PyArray_SIZE(mode) != nt || PyArray_SIZE(eng) != nt ||
            PyArray_SIZE(pp) != 3 * nt || PyArray_SIZE(qq) != 4 * nt)
          throw nb::value_error("run: the target columns differ in length");
        if (PyArray_SIZE(idx) != n || PyArray_SIZE(dli) != n || PyArray_SIZE(tk) != n)
          throw nb::value_error("run: target_index, deadline_index and ticks must have one entry per deadline");
        if (!PyArray_Check(rows_.ptr())) throw nb::type_error("rows: expected a numpy structured array");
        PyArrayObject *rows = (PyArrayObject *)rows_.ptr();
        const size_t item = pl.rows.row.size();
        if (!item) throw nb::value_error("run: set_rows first");
        if (!PyArray_IS_C_CONTIGUOUS(rows) || PyArray_NDIM(rows) != 1 || PyArray_SIZE(rows) != n ||
            (size_t)PyArray_ITEMSIZE(rows) != item || !PyArray_ISWRITEABLE(rows))
          throw nb::value_error("rows: a writable 1-d array of len(deadlines) rows of the row dtype");
        std::vector<shaping::Target> tg((size_t)nt);
        const double *rv = (const double *)PyArray_DATA(recv), *pv = (const double *)PyArray_DATA(pp),
                     *qv = (const double *)PyArray_DATA(qq);
        const int64_t *sv = (const int64_t *)PyArray_DATA(seq);
        const int32_t *ssv = (const int32_t *)PyArray_DATA(ses);
        const uint8_t *mv = (const uint8_t *)PyArray_DATA(mode), *ev = (const uint8_t *)PyArray_DATA(eng);
        for (npy_intp j = 0; j < nt; ++j) {
          shaping::Target &t = tg[j];
          t.recv_s = rv[j]; t.seq = sv[j]; t.session = ssv[j]; t.frame = 0; t.mode = mv[j]; t.engaged = ev[j] != 0;
          std::copy(pv + 3 * j, pv + 3 * j + 3, t.p); std::copy(qv + 4 * j, qv + 4 * j + 4, t.q);
        }
        const int64_t *iv = (const int64_t *)PyArray_DATA(idx), *dliv = (const int64_t *)PyArray_DATA(dli),
                      *tkv = (const int64_t *)PyArray_DATA(tk);
        const double *dlv = (const double *)PyArray_DATA(dl);
        for (npy_intp j = 0; j < n; ++j)
          if (iv[j] >= nt || iv[j] < -1) throw nb::value_error("run: a target index is out of range (-1: none)");
        if (end < 0) end = n;
        if (begin < 0 || begin > end || end > n) throw nb::value_error("run: begin / end outside the ticks");
        uint8_t *out = (uint8_t *)PyArray_DATA(rows);
        {
          nb::gil_scoped_release unlocked;  // C++ only from here: nothing touches Python objects
          for (npy_intp i = begin; i < end; ++i) {
            const shaping::Target *t = iv[i] >= 0 ? &tg[iv[i]] : nullptr;
            const int code = pl.step(t, dlv[i]);
            pl.rows.fill(i, dliv[i], dlv[i], NaN, NaN, t, pl.shaper.reference(), pl.st, pl.q_start, pl.q_cmd, code);
            std::memcpy(out + i * item, pl.rows.row.data(), item);
            if (inhibit_tick >= 0 && tkv[i] == inhibit_tick && !pl.st.inhibit) pl.st.inhibit = true;
          }
        }
        return (int64_t)(end - begin);
}

void bind_shaping(nb::module_ &m);  // shaping_bind.cpp: the reference shaping (shaping.hpp)
void bind_frames(nb::module_ &m);   // frames.cpp: the MCAP sink's chunk records

NB_MODULE(_kernel, m) {
  if (_import_array() < 0) throw nb::python_error();
  bind_shaping(m);
  bind_frames(m);
  m.doc() = "teleop's compiled tick and IK (C++ on Pinocchio); teleop/ik and teleop/control hold the numpy reference";
  m.attr("METHODS") = std::vector<std::string>(METHOD_NAMES, METHOD_NAMES + N_METHODS);
  // The controller arithmetic's version: bumped by any change that alters a tick's bits; equal to the numpy
  // path's (teleop.control) and recorded in every log's fingerprint (tests check the two agree).
  m.attr("ARITHMETIC_VERSION") = 3;
  m.attr("ERROR_FLOOR") = ERROR_FLOOR;
  m.attr("STATUS_TOL") = STATUS_TOL;
  m.attr("COND_DEADBAND") = COND_DEADBAND;
  m.attr("COND_SINGULAR") = COND_SINGULAR;
  m.attr("SINGULAR_SNAP") = SINGULAR_SNAP;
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

  nb::class_<CtlParams>(m, "ControllerParams")
      .def(nb::init<>())
      .def_rw("dt", &CtlParams::dt).def_rw("method", &CtlParams::method).def_rw("alpha", &CtlParams::alpha)
      .def_rw("steps_per_tick", &CtlParams::steps_per_tick).def_rw("hold_after_s", &CtlParams::hold_after_s)
      .def_rw("halt_after_s", &CtlParams::halt_after_s)
      .def_rw("resume_distance_m", &CtlParams::resume_distance_m)
      .def_rw("resume_angle_rad", &CtlParams::resume_angle_rad)
      .def_rw("max_ee_speed_mps", &CtlParams::max_ee_speed_mps)
      .def_rw("max_ee_angular_speed_radps", &CtlParams::max_ee_angular_speed_radps)
      .def_rw("cond_slowdown", &CtlParams::cond_slowdown).def_rw("cond_halt", &CtlParams::cond_halt)
      .def_rw("max_error_m", &CtlParams::max_error_m).def_rw("length_scale", &CtlParams::length_scale)
      .def_rw("task", &CtlParams::task).def_rw("orientation_weight", &CtlParams::orientation_weight)
      .def_rw("step", &CtlParams::step);

  nb::class_<CtlState>(m, "ControllerState")
      .def("copy", [](const CtlState &s) { return CtlState(s); })
      .def_rw("mode", &CtlState::mode)
      .def_prop_ro("v", [](CtlState &s) {
        return nb::ndarray<nb::numpy, double, nb::ndim<1>>(s.v.data(), {(size_t)s.v.size()}, nb::handle());
      }, nb::rv_policy::reference_internal)
      .def_prop_ro("err", [](CtlState &s) {
        return nb::ndarray<nb::numpy, double, nb::ndim<1>>(s.err.data(), {6}, nb::handle());
      }, nb::rv_policy::reference_internal)
      .def_ro("has_goal", &CtlState::has_goal)
      .def("goal", [](const CtlState &s, Arr2 out) { se3_to(s.goal, mat(out, 4, 4, "out").data()); },
           nb::arg("out").noconvert())
      .def("T_ee", [](const CtlState &s, Arr2 out) { se3_to(s.T_ee, mat(out, 4, 4, "out").data()); },
           nb::arg("out").noconvert())
      .def_ro("has_T_ee", &CtlState::has_T_ee)
      .def("write_poses", [](const CtlState &s, Arr1 out_) {
        // [goal p (3), goal quat xyzw (4), ee p (3), ee quat xyzw (4)] for a log row; returns has_goal
        auto o = vec(out_, 14, "out");
        if (s.has_goal) {
          o.segment<3>(0) = s.goal.translation();
          o.segment<4>(3) = Eigen::Quaterniond(s.goal.rotation()).coeffs();
        }
        o.segment<3>(7) = s.T_ee.translation();
        o.segment<4>(10) = Eigen::Quaterniond(s.T_ee.rotation()).coeffs();
        return s.has_goal;
      }, nb::arg("out").noconvert())
      .def_ro("engaged", &CtlState::engaged).def_ro("has_clutch", &CtlState::has_clutch)
      .def_ro("cond_prev", &CtlState::cond_prev).def_ro("cond", &CtlState::cond)
      .def_ro("cond_bounded", &CtlState::cond_bounded).def_ro("ee_speed_over", &CtlState::ee_speed_over)
      .def_ro("singular_halt", &CtlState::singular_halt)
      .def_ro("err_pos_m", &CtlState::err_pos_m).def_ro("err_rot_rad", &CtlState::err_rot_rad)
      .def_ro("iterations", &CtlState::iterations).def_ro("captured", &CtlState::captured)
      .def_rw("inhibit", &CtlState::inhibit)
      .def_prop_ro("fault", [](const CtlState &s) { return s.has_fault ? nb::cast(s.fault) : nb::none(); })
      .def_ro("faults", &CtlState::faults).def_ro("fault_braking", &CtlState::fault_braking)
      .def_prop_ro("bb_alpha", [](const CtlState &s) { return s.mem.has_alpha ? s.mem.bb_alpha : NaN; });

  nb::class_<Controller>(m, "Controller")
      .def("__init__", [](Controller *c, const std::string &xml, const std::vector<std::string> &lock, In1 q_ref,
                          const std::string &ee, const CtlParams &p, In1 q_rest, In1 v_max, In1 a_max, In1 lower,
                          In1 upper, const std::vector<int> &iq, const std::vector<int> &iv, double margin) {
        auto M = [](const In1 &a) { return VecX(cvec(a, a.shape(0), "array")); };
        new (c) Controller(xml, lock, M(q_ref), ee, p, M(q_rest), M(v_max), M(a_max), M(lower), M(upper), iq, iv,
                           margin);
      })
      .def_prop_ro("nq", [](const Controller &c) { return c.robot.nq; })
      .def_prop_ro("nv", [](const Controller &c) { return c.robot.nv; })
      .def("initial_state", &Controller::initial_state)
      // step(state, q, ref) -> (q_cmd, status code): one tick from the measured q (a float64 array of nq) and a
      // TickReference (a default-constructed one, kind 3: no reference); q_cmd is a new array. Positional
      // arguments only (nanobind's fast call).
      .def("step", [](Controller &c, CtlState &st, nb::handle q_, const TickRef &r) {
        const int nq = c.robot.nq;
        Eigen::Map<const VecX> q(np_vec(q_.ptr(), nq, "q", false), nq);
        PyObject *out = np_new(nq);
        Eigen::Map<VecX> qc((double *)PyArray_DATA((PyArrayObject *)out), nq);
        const bool new_session = r.relative && r.session != st.session;
        if (r.relative) st.session = r.session;
        int code;
        try {
          code = c.tick(st, q, r.kind, r.age_s, r.new_target, Eigen::Map<const Vec3>(r.p), r.q, r.relative, r.engaged,
                        new_session, qc);
        } catch (...) {
          Py_DECREF(out);
          throw;
        }
        PyObject *t = PyTuple_New(2);
        PyTuple_SET_ITEM(t, 0, out);
        PyTuple_SET_ITEM(t, 1, PyLong_FromLong(code));
        return nb::steal(t);
      })
      .def("tick", [](Controller &c, CtlState &st, nb::handle q_, nb::handle qcmd_) {
        const int nq = c.robot.nq;
        Eigen::Map<const VecX> q(np_vec(q_.ptr(), nq, "q", false), nq);
        Eigen::Map<VecX> qc(np_vec(qcmd_.ptr(), nq, "q_cmd", true), nq);
        static const double quat[4] = {0, 0, 0, 1};
        return c.tick(st, q, K_NONE, INF, false, Vec3::Zero(), quat, false, false, false, qc);
      }, nb::arg("state"), nb::arg("q"), nb::arg("q_cmd"), "a tick without a reference, into q_cmd")
      .def("tick_ref", [](Controller &c, CtlState &st, nb::handle q_, nb::handle qcmd_, int kind, double age_s,
                          bool new_target, nb::handle pos_, nb::handle quat_, bool relative, bool engaged,
                          bool new_session) {
        const int nq = c.robot.nq;
        Eigen::Map<const VecX> q(np_vec(q_.ptr(), nq, "q", false), nq);
        Eigen::Map<VecX> qc(np_vec(qcmd_.ptr(), nq, "q_cmd", true), nq);
        Eigen::Map<const Vec3> pos(np_vec(pos_.ptr(), 3, "position", false));
        const double *quat = np_vec(quat_.ptr(), 4, "quaternion", false);
        return c.tick(st, q, kind, age_s, new_target, pos, quat, relative, engaged, new_session, qc);
      }, nb::arg("state"), nb::arg("q"), nb::arg("q_cmd"), nb::arg("kind"), nb::arg("age_s"),
         nb::arg("new_target"), nb::arg("position"), nb::arg("quat_xyzw"), nb::arg("relative"), nb::arg("engaged"),
         nb::arg("new_session"), "a tick with a reference given field by field, into q_cmd");

  nb::class_<TickRef>(m, "TickReference")
      .def(nb::init<>())
      .def("set", [](TickRef &r, int kind, double age_s, bool new_target, nb::handle p_, nb::handle q_, bool relative,
                     bool engaged, int session) {
        if (kind < K_INTERPOLATED || kind > K_NONE) throw nb::value_error("TickReference: kind must be 0..3");
        const double *p = np_vec(p_.ptr(), 3, "position", false), *q = np_vec(q_.ptr(), 4, "quat_xyzw", false);
        r.kind = kind; r.age_s = age_s; r.new_target = new_target;
        std::copy(p, p + 3, r.p); std::copy(q, q + 4, r.q);
        r.relative = relative; r.engaged = engaged; r.session = session;
      }, nb::arg("kind"), nb::arg("age_s"), nb::arg("new_target"), nb::arg("position"), nb::arg("quat_xyzw"),
         nb::arg("relative"), nb::arg("engaged"), nb::arg("session"))
      .def_ro("kind", &TickRef::kind).def_ro("age_s", &TickRef::age_s).def_ro("new_target", &TickRef::new_target)
      .def_ro("relative", &TickRef::relative).def_ro("engaged", &TickRef::engaged)
      .def_ro("session", &TickRef::session)
      .def_prop_ro("position_m", [](const TickRef &r) { return nb::make_tuple(r.p[0], r.p[1], r.p[2]); })
      .def_prop_ro("quat_xyzw", [](const TickRef &r) { return nb::make_tuple(r.q[0], r.q[1], r.q[2], r.q[3]); });

  // gather(buf, offsets, width) -> (n, width) uint8: buf[offsets[i] : offsets[i] + width] side by side (a log
  // reader's fixed-size payloads out of a decompressed chunk; teleop.replay falls back to numpy without it)
  m.def("gather", [](nb::handle buf_, nb::handle off_, int64_t width) {
    if (!PyArray_Check(buf_.ptr()) || !PyArray_Check(off_.ptr())) throw nb::type_error("gather: numpy arrays");
    PyArrayObject *buf = (PyArrayObject *)buf_.ptr(), *off = (PyArrayObject *)off_.ptr();
    if (PyArray_TYPE(buf) != NPY_UINT8 || PyArray_NDIM(buf) != 1 || !PyArray_IS_C_CONTIGUOUS(buf))
      throw nb::type_error("gather: buf must be a 1-d contiguous uint8 array");
    if (PyArray_TYPE(off) != NPY_INT64 || PyArray_NDIM(off) != 1 || !PyArray_IS_C_CONTIGUOUS(off))
      throw nb::type_error("gather: offsets must be a 1-d contiguous int64 array");
    if (width < 0) throw nb::value_error("gather: width < 0");
    const npy_intp n = PyArray_DIM(off, 0), size = PyArray_DIM(buf, 0);
    const int64_t *o = (const int64_t *)PyArray_DATA(off);
    for (npy_intp i = 0; i < n; ++i)
      if (o[i] < 0 || o[i] + width > size) throw nb::value_error("gather: an offset runs outside the buffer");
    npy_intp dims[2] = {n, (npy_intp)width};
    PyObject *out = PyArray_SimpleNew(2, dims, NPY_UINT8);
    if (!out) throw nb::python_error();
    const uint8_t *b = (const uint8_t *)PyArray_DATA(buf);
    uint8_t *d = (uint8_t *)PyArray_DATA((PyArrayObject *)out);
    for (npy_intp i = 0; i < n; ++i) std::memcpy(d + i * width, b + o[i], (size_t)width);
    return nb::steal(out);
  });
  m.attr("ROW_FIELDS") = std::vector<std::string>(ROW_FIELDS, ROW_FIELDS + N_ROW_FIELDS);
  nb::class_<Pipeline>(m, "Pipeline")
      .def("__init__", [](Pipeline *pl, Controller &c, const shaping::Params &sp) { new (pl) Pipeline(c, sp); },
           nb::arg("controller"), nb::arg("shaping"), nb::keep_alive<1, 2>())
      .def("set_sim", [](Pipeline &pl, double dt, double beta, In1 v_max, In1 dv, In1 lower, In1 upper, In1 inv_c,
                         In1 adt, In1 lim_lower, In1 lim_upper, const std::vector<int> &lim_q,
                         const std::vector<int> &lim_v, In1 q, In1 v, In1 q_cmd_prev) {
        // teleop.sim.SimulatedArm's constants and state, read off the Python object
        SimArm &a = pl.sim;
        const int nq = a.robot->nq, nv = a.robot->nv;
        const Eigen::Index m = (Eigen::Index)lim_v.size();
        if ((Eigen::Index)lim_q.size() != m) throw nb::value_error("set_sim: lim_q and lim_v differ in length");
        a.dt = dt; a.beta = beta;
        a.v_max = cvec(v_max, nv, "v_max"); a.dv = cvec(dv, nv, "dv");
        a.lower = cvec(lower, nq, "lower"); a.upper = cvec(upper, nq, "upper");
        a.inv_c = cvec(inv_c, nv + 2 * m, "inv_c"); a.adt = cvec(adt, nv + 2 * m, "adt");
        a.lim_lower = cvec(lim_lower, m, "lim_lower"); a.lim_upper = cvec(lim_upper, m, "lim_upper");
        a.lim_q = lim_q; a.lim_v = lim_v;
        a.size();
        a.q = cvec(q, nq, "q"); a.v = cvec(v, nv, "v"); a.q_cmd_prev = cvec(q_cmd_prev, nq, "q_cmd_prev");
      })
      .def("set_rows", [](Pipeline &pl, const std::vector<size_t> &offsets, nb::bytes empty_row, double t0_mono,
                          int64_t t0_ns) {
        if (offsets.size() != N_ROW_FIELDS) throw nb::value_error("set_rows: one offset per ROW_FIELDS entry");
        {  // every field inside the row: the writer trusts these offsets
          const size_t nq = pl.ctl->robot.nq, nv = pl.ctl->robot.nv;
          const size_t sizes[N_ROW_FIELDS] = {8, 8, 8, 8, 8, 8, 1, 1, 1, 1, 1, 1, 1, 2, SESSION_BYTES, 8, 8, 24, 32,
                                              24, 32, 24, 32, 8 * nq, 8 * nq, 8 * nv, 24, 32, 48, 8, 8};
          for (size_t f = 0; f < N_ROW_FIELDS; ++f)
            if (offsets[f] + sizes[f] > empty_row.size())
              throw nb::value_error((std::string("set_rows: field ") + ROW_FIELDS[f] + " lies outside the " +
                                     std::to_string(empty_row.size()) + "-byte row").c_str());
        }
        pl.rows.off = offsets;
        pl.rows.row.assign((const uint8_t *)empty_row.c_str(), (const uint8_t *)empty_row.c_str() + empty_row.size());
        pl.rows.t0_mono = t0_mono; pl.rows.t0_ns = t0_ns;
      })
      .def("add_session", [](Pipeline &pl, nb::bytes b) {
        pl.rows.sessions.emplace_back(b.c_str(), b.size());
        return (int)pl.rows.sessions.size() - 1;
      }, "register a session's bytes for the rows; returns its id")
      .def_prop_ro("q", [](Pipeline &pl) {  // the arm's measured q (a copy)
        PyObject *o = np_new(pl.sim.q.size());
        std::copy(pl.sim.q.data(), pl.sim.q.data() + pl.sim.q.size(), (double *)PyArray_DATA((PyArrayObject *)o));
        return nb::steal(o);
      })
      .def_prop_ro("v", [](Pipeline &pl) {  // its velocity over the last step (a copy)
        PyObject *o = np_new(pl.sim.v.size());
        std::copy(pl.sim.v.data(), pl.sim.v.data() + pl.sim.v.size(), (double *)PyArray_DATA((PyArrayObject *)o));
        return nb::steal(o);
      })
      .def_prop_ro("state", [](Pipeline &pl) -> CtlState & { return pl.st; }, nb::rv_policy::reference_internal)
      // The live loop, a tick at a time (positional arguments: nanobind's fast call). tick(t): no target;
      // tick_target(t, recv_s, seq, session id, mode, engaged, p (3), q (4)): one. Each returns
      // (q_cmd, status code, the reference's new_target, its receive time (s)).
      .def("tick", [](Pipeline &pl, double t) { return pl.live_step(nullptr, t); })
      .def("tick_target", [](Pipeline &pl, double t, double recv_s, int64_t seq, int session, int mode, bool engaged,
                             nb::handle p_, nb::handle q_) {
        shaping::Target tg;
        tg.recv_s = recv_s; tg.seq = seq; tg.session = session; tg.frame = 0; tg.mode = (uint8_t)mode;
        tg.engaged = engaged;
        const double *p = np_vec(p_.ptr(), 3, "position_m", false), *q = np_vec(q_.ptr(), 4, "quat_xyzw", false);
        std::copy(p, p + 3, tg.p); std::copy(q, q + 4, tg.q);
        return pl.live_step(&tg, t);
      })
      // the last tick's log row into `row` (a 0-d array of the row dtype), as RowFiller.fill
      .def("fill_row", [](Pipeline &pl, nb::handle row_, int64_t tick, int64_t deadline_index, double deadline_s,
                          double lateness_s, double compute_s) {
        if (!PyArray_Check(row_.ptr())) throw nb::type_error("row: expected a numpy structured array");
        PyArrayObject *row = (PyArrayObject *)row_.ptr();
        const size_t item = pl.rows.row.size();
        if (!item) throw nb::value_error("fill_row: set_rows first");
        if (PyArray_NDIM(row) != 0 || (size_t)PyArray_ITEMSIZE(row) != item || !PyArray_ISWRITEABLE(row))
          throw nb::value_error("row: a writable 0-d array of the row dtype");
        pl.rows.fill(tick, deadline_index, deadline_s, lateness_s, compute_s,
                     pl.live_has_target ? &pl.live_target : nullptr, pl.shaper.reference(), pl.st, pl.q_start,
                     pl.q_cmd, pl.last_status);
        std::memcpy(PyArray_DATA(row), pl.rows.row.data(), item);
      })
      .def("set_t0", [](Pipeline &pl, double t0_mono, int64_t t0_ns) { pl.rows.t0_mono = t0_mono; pl.rows.t0_ns = t0_ns; })
      // Every tick of a replay in one call: target_index[i] (-1: none) into the target columns, the deadlines
      // (s) and deadline indexes; rows (a 1-d structured array of len(deadlines), the row dtype) receives
      // each tick's row (lateness and compute time nan). inhibit_tick >= 0: after that tick's row, targets
      // are inhibited (as the live run after a log failure). Returns the rows written.
      .def("run", [](Pipeline &pl, nb::handle recv_, nb::handle seq_, nb::handle session_, nb::handle mode_,
                     nb::handle engaged_, nb::handle p_, nb::handle q_, nb::handle index_, nb::handle deadline_,
                     nb::handle dli_, nb::handle ticks_, int64_t inhibit_tick, nb::handle rows_) {
        return pipeline_run(pl, recv_, seq_, session_, mode_, engaged_, p_, q_, index_, deadline_, dli_, ticks_,
                            inhibit_tick, rows_, 0, -1);
      })
      // run_range(... the same ..., rows, begin, end): ticks begin..end-1 only, continuing the pipeline's state
      // (blocks of a replay, run one after the other, give the rows of one run)
      .def("run_range", &pipeline_run);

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
