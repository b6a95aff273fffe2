// The reference shaping in C++: teleop/control/shaping.py (shape) and its One Euro input filter
// (teleop/control/filters.py, one_euro_step: orders 1-8, filter_lead, filter_lead2), ported operation for operation so that, on identical inputs,
// every Reference field is bit-identical to the Python one (tests/test_kernel_shaping.py holds them together).
//
// Header-only, C++17 and <cmath>: no Pinocchio, no Eigen, no nanobind; no heap allocation per call (the
// filter's stages live in fixed arrays of MAX_ORDER); a Shaper is a plain value (copy it to keep a state).
//
// Bit-identity rests on:
// - the same operation order as the Python code (Python floats and numpy float64 scalars are C doubles;
//   math.sin / cos / atan2 / sqrt / pow are libm's, the same functions std:: calls here);
// - no contraction of a * b + c into fused multiply-adds: compile this header without FMA code generation
//   (the project's build has no -march flag) or with -ffp-contract=off;
// - ``x ** 2`` in _relative is libm's pow(x, 2.0), which is not always x * x (it is off by one ulp for about
//   1 in 1000 values): pow2() calls pow through a volatile exponent so the compiler cannot fold it to x * x;
// - np.linalg.norm of a 3- or 4-vector is sqrt(ddot(x, x)) in numpy's BLAS; OpenBLAS's ddot on FMA hardware
//   accumulates with fused multiply-adds, which norm_blas() reproduces with std::fma (exactly rounded, so
//   the same on every machine). A BLAS that sums without FMA differs from it in the last bit at most
//   (relative 1.2e-16); the test checks which one numpy has here.
#pragma once

#include <charconv>
#include <cmath>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>

#if defined(__FMA__) && !defined(TELEOP_SHAPING_ALLOW_FMA)
#warning "teleop/shaping.hpp compiled with FMA code generation: pass -ffp-contract=off to stay bit-identical with the Python shaping"
#endif

namespace teleop {
namespace shaping {

constexpr int MAX_ORDER = 8;  // filter_order's upper bound (ShapingConfig: an integer in [1, 8])
constexpr int FILTER_NONE = 0;
constexpr int FILTER_ONE_EURO = 1;

struct Params {
  double max_extrapolation_s = 0.05, max_extrapolation_m = 0.03, max_extrapolation_rad = 0.2,
         min_period_s = 0.002, max_period_s = 0.2, default_period_s = 1.0 / 60.0, period_smoothing = 0.1;
  int filter = 0;  // 0 none, 1 one-euro
  double min_cutoff_hz = 4.0, min_cutoff_rot_hz = 4.0, beta = 20.0, beta_rot = 2.0, d_cutoff_hz = 1.0;
  int filter_order = 1;
  double filter_lead = 0.0;
  double filter_lead2 = 0.0;  // the second-order lead term's weight (filters.py; none for one stage)
};

struct Target {
  double recv_s;     // receive time (s, the loop's clock)
  int64_t seq;       // the sender's sequence number within the session
  int32_t session;   // session id (the caller maps session strings to ids: only equality matters)
  int32_t frame;     // frame id (likewise)
  uint8_t mode;      // 0 absolute, 1 relative (any id: only equality matters)
  bool engaged;
  double p[3];       // position (m)
  double q[4];       // quaternion x, y, z, w
};

enum Kind { INTERPOLATED = 0, EXTRAPOLATED = 1, HELD = 2, NONE = 3 };

struct Reference {
  int kind;
  double t, u, age_s, recv_s;
  bool new_target;
  int64_t seq;
  int32_t session, frame;  // -1 with kind NONE
  uint8_t mode;            // 255 with kind NONE
  bool engaged;
  double p[3], q[4];       // the (filtered) pose; NaN with kind NONE
};

namespace detail {

constexpr double NaN = std::numeric_limits<double>::quiet_NaN();
constexpr double TWO_PI = 2.0 * 3.141592653589793;  // filters.TWO_PI = 2.0 * math.pi

// Python's repr() of a float (shortest round trip; exponent below 1e-4 and from 1e16), for error messages.
inline std::string py_repr(double v) {
  if (std::isnan(v)) return "nan";
  if (std::isinf(v)) return v > 0 ? "inf" : "-inf";
  if (v == 0.0) return std::signbit(v) ? "-0.0" : "0.0";
  char buf[64];
  auto res = std::to_chars(buf, buf + sizeof buf, v, std::chars_format::scientific);
  std::string s(buf, res.ptr), out;
  if (s[0] == '-') { out = "-"; s.erase(0, 1); }
  const size_t e = s.find('e');
  const int exp = std::stoi(s.substr(e + 1));
  std::string digits;
  for (size_t i = 0; i < e; ++i) if (s[i] != '.') digits += s[i];
  if (exp < -4 || exp >= 16) {
    out += digits.substr(0, 1);
    if (digits.size() > 1) out += "." + digits.substr(1);
    const int a = exp < 0 ? -exp : exp;
    out += std::string("e") + (exp < 0 ? "-" : "+") + (a < 10 ? "0" : "") + std::to_string(a);
  } else if (exp < 0) {
    out += "0." + std::string(static_cast<size_t>(-exp - 1), '0') + digits;
  } else {
    const size_t ip = static_cast<size_t>(exp) + 1;
    if (digits.size() <= ip) out += digits + std::string(ip - digits.size(), '0') + ".0";
    else out += digits.substr(0, ip) + "." + digits.substr(ip);
  }
  return out;
}

// libm's pow(x, 2.0) (Python's x ** 2 on a float or a numpy float64), not folded into x * x.
inline double pow2(double x) {
  static volatile double two = 2.0;
  return std::pow(x, static_cast<double>(two));
}

// np.linalg.norm of an n-vector: sqrt of OpenBLAS's ddot (fused multiply-adds, in order).
template <int N>
inline double norm_blas(const double *x) {
  double s = x[0] * x[0];
  for (int i = 1; i < N; ++i) s = std::fma(x[i], x[i], s);
  return std::sqrt(s);
}

// teleop.pose.quat_mul: a ⊗ b (x, y, z, w), left to right as numpy evaluates it.
inline void quat_mul(const double *a, const double *b, double *o) {
  const double ax = a[0], ay = a[1], az = a[2], aw = a[3], bx = b[0], by = b[1], bz = b[2], bw = b[3];
  o[0] = aw * bx + ax * bw + ay * bz - az * by;
  o[1] = aw * by - ax * bz + ay * bw + az * bx;
  o[2] = aw * bz + ax * by - ay * bx + az * bw;
  o[3] = aw * bw - ax * bx - ay * by - az * bz;
}

inline void copy3(const double *a, double *o) { o[0] = a[0]; o[1] = a[1]; o[2] = a[2]; }
inline void copy4(const double *a, double *o) { o[0] = a[0]; o[1] = a[1]; o[2] = a[2]; o[3] = a[3]; }

// shaping._unit: q normalised, or as is when its norm is within 1e-12 of 1.
inline void unit(const double *q, double *o) {
  const double n = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  if (std::fabs(n - 1.0) <= 1e-12) { copy4(q, o); return; }
  o[0] = q[0] / n; o[1] = q[1] / n; o[2] = q[2] / n; o[3] = q[3] / n;
}

// shaping._relative: q1 sign-aligned with q0 (in place), the unit axis and the angle of q0^-1 q1.
inline void relative(const double *q0, double *q1, double *axis, double &angle) {
  const double conj[4] = {-q0[0], -q0[1], -q0[2], q0[3]};
  double rel[4];
  quat_mul(conj, q1, rel);
  if (rel[3] < 0) {
    for (int i = 0; i < 4; ++i) { rel[i] = -rel[i]; q1[i] = -q1[i]; }
  }
  const double s = std::sqrt(pow2(rel[0]) + pow2(rel[1]) + pow2(rel[2]));
  if (s == 0.0) { axis[0] = axis[1] = axis[2] = 0.0; angle = 0.0; return; }
  axis[0] = rel[0] / s; axis[1] = rel[1] / s; axis[2] = rel[2] / s;
  angle = 2.0 * std::atan2(s, rel[3]);
}

// shaping._rot_step: base ⊗ (rotation of `angle` about `axis`).
inline void rot_step(const double *base, const double *axis, double angle, double *o) {
  const double h = 0.5 * angle;
  const double s = std::sin(h);
  const double r[4] = {axis[0] * s, axis[1] * s, axis[2] * s, std::cos(h)};
  quat_mul(base, r, o);
}

// shaping._orientation: slerp from the nearer end.
inline void orientation(const double *q_a, const double *q_b, const double *axis, double angle, double u,
                        double *o) {
  if (u == 0.0) { copy4(q_a, o); return; }
  if (u == 1.0) { copy4(q_b, o); return; }
  if (u <= 0.5) { rot_step(q_a, axis, u * angle, o); return; }
  rot_step(q_b, axis, (u - 1.0) * angle, o);
}

// ---------------------------------------------------------------- the One Euro filter (filters.py)
inline double alpha(double cutoff_hz, double dt) {
  const double r = TWO_PI * cutoff_hz * dt;
  return r / (1.0 + r);
}

// filters._log_rel: the rotation vector of a^-1 ⊗ b, shortest way round.
inline void log_rel(const double *a, const double *b, double *r) {
  const double ax = a[0], ay = a[1], az = a[2], aw = a[3], bx = b[0], by = b[1], bz = b[2], bw = b[3];
  double x = (aw * bx - ax * bw) + (az * by - ay * bz);
  double y = (aw * by - ay * bw) + (ax * bz - az * bx);
  double z = (aw * bz - az * bw) + (ay * bx - ax * by);
  double w = aw * bw + ax * bx + ay * by + az * bz;
  if (w < 0.0) { x = -x; y = -y; z = -z; w = -w; }
  const double s = std::sqrt(x * x + y * y + z * z);
  if (s == 0.0) { r[0] = r[1] = r[2] = 0.0; return; }
  const double k = 2.0 * std::atan2(s, w) / s;
  r[0] = x * k; r[1] = y * k; r[2] = z * k;
}

// filters._rotate_by: q ⊗ exp(r), renormalised; q as is for r = 0. o may alias q.
inline void rotate_by(const double *q, double rx, double ry, double rz, double *o) {
  const double angle = std::sqrt(rx * rx + ry * ry + rz * rz);
  if (angle == 0.0) { if (o != q) copy4(q, o); return; }
  const double s = std::sin(0.5 * angle) / angle;
  const double bx = rx * s, by = ry * s, bz = rz * s, bw = std::cos(0.5 * angle);
  const double ax = q[0], ay = q[1], az = q[2], aw = q[3];
  const double x = aw * bx + ax * bw + ay * bz - az * by;
  const double y = aw * by - ax * bz + ay * bw + az * bx;
  const double z = aw * bz + ax * by - ay * bx + az * bw;
  const double w = aw * bw - ax * bx - ay * by - az * bz;
  const double n = std::sqrt(x * x + y * y + z * z + w * w);
  o[0] = x / n; o[1] = y / n; o[2] = z / n; o[3] = w / n;
}

}  // namespace detail

// filters.OneEuroState, mutable: started = false is Python's None (not started).
struct OneEuroState {
  bool started = false;
  int order = 0;  // len(p_st)
  double t_s = 0.0;
  double p_in[3] = {0, 0, 0}, q_in[4] = {0, 0, 0, 1};
  double p_st[MAX_ORDER][3] = {}, q_st[MAX_ORDER][4] = {};
  double v_hat[3] = {0, 0, 0}, w_hat[3] = {0, 0, 0};
  double p_out[3] = {0, 0, 0}, q_out[4] = {0, 0, 0, 1};

  // filters.one_euro_start
  void start(const double *p, const double *q, double t, int n) {
    started = true; order = n; t_s = t;
    detail::copy3(p, p_in); detail::copy4(q, q_in);
    for (int k = 0; k < n; ++k) { detail::copy3(p, p_st[k]); detail::copy4(q, q_st[k]); }
    v_hat[0] = v_hat[1] = v_hat[2] = 0.0; w_hat[0] = w_hat[1] = w_hat[2] = 0.0;
    detail::copy3(p, p_out); detail::copy4(q, q_out);
  }

  // filters.one_euro_step, in place: afterwards p_out / q_out are the filtered pose.
  void step(const double *pos, const double *quat, double t, const Params &prm) {
    using namespace detail;
    const int n = prm.filter_order;
    if (!started || order != n) { start(pos, quat, t, n); return; }
    const double dt = t - t_s;
    if (!(dt > 0.0)) return;
    const double px = pos[0], py = pos[1], pz = pos[2];
    const double q[4] = {quat[0], quat[1], quat[2], quat[3]};
    const double a_d = alpha(prm.d_cutoff_hz, dt);
    const double c = prm.filter_lead * n;
    const double c2 = n > 1 ? prm.filter_lead2 * (0.5 * n * (n - 1)) : 0.0;

    // position
    const double ix = p_in[0], iy = p_in[1], iz = p_in[2];
    double vx = v_hat[0], vy = v_hat[1], vz = v_hat[2];
    vx += a_d * ((px - ix) / dt - vx);
    vy += a_d * ((py - iy) / dt - vy);
    vz += a_d * ((pz - iz) / dt - vz);
    const double a = alpha(prm.min_cutoff_hz + prm.beta * std::sqrt(vx * vx + vy * vy + vz * vz), dt);
    double ux = px, uy = py, uz = pz, prev[3] = {px, py, pz}, prev2[3] = {px, py, pz};
    for (int k = 0; k < n; ++k) {
      double hx = p_st[k][0], hy = p_st[k][1], hz = p_st[k][2];
      hx += a * (ux - hx);
      hy += a * (uy - hy);
      hz += a * (uz - hz);
      p_st[k][0] = hx; p_st[k][1] = hy; p_st[k][2] = hz;
      copy3(prev, prev2);
      prev[0] = ux; prev[1] = uy; prev[2] = uz;
      ux = hx; uy = hy; uz = hz;
    }
    double p_hat[3];
    if (c2 == 0.0) {
      if (c == 0.0) { p_hat[0] = ux; p_hat[1] = uy; p_hat[2] = uz; }
      else { p_hat[0] = ux + c * (prev[0] - ux); p_hat[1] = uy + c * (prev[1] - uy); p_hat[2] = uz + c * (prev[2] - uz); }
    } else {  // second-order lead: d1 = s_(n-1) - s_n, (s_(n-2) - s_(n-1)) - d1
      const double d1x = prev[0] - ux, d1y = prev[1] - uy, d1z = prev[2] - uz;
      p_hat[0] = ux + (c * d1x + c2 * ((prev2[0] - prev[0]) - d1x));
      p_hat[1] = uy + (c * d1y + c2 * ((prev2[1] - prev[1]) - d1y));
      p_hat[2] = uz + (c * d1z + c2 * ((prev2[2] - prev[2]) - d1z));
    }

    // orientation, on the manifold
    double r[3];
    log_rel(q_in, q, r);
    double wx = w_hat[0], wy = w_hat[1], wz = w_hat[2];
    wx += a_d * (r[0] / dt - wx);
    wy += a_d * (r[1] / dt - wy);
    wz += a_d * (r[2] / dt - wz);
    const double a_r = alpha(prm.min_cutoff_rot_hz + prm.beta_rot * std::sqrt(wx * wx + wy * wy + wz * wz), dt);
    double u[4] = {q[0], q[1], q[2], q[3]}, prev_q[4] = {q[0], q[1], q[2], q[3]}, prev2_q[4] = {q[0], q[1], q[2], q[3]};
    for (int k = 0; k < n; ++k) {
      double e[3];
      log_rel(q_st[k], u, e);
      copy4(prev_q, prev2_q);
      copy4(u, prev_q);
      rotate_by(q_st[k], a_r * e[0], a_r * e[1], a_r * e[2], q_st[k]);
      copy4(q_st[k], u);
    }
    double q_hat[4];
    if (c2 == 0.0) {
      if (c == 0.0) copy4(u, q_hat);
      else {
        double e[3];
        log_rel(u, prev_q, e);
        rotate_by(u, c * e[0], c * e[1], c * e[2], q_hat);
      }
    } else {  // in the tangent spaces: e = log(s_n^-1 s_(n-1)), f = log(s_(n-1)^-1 s_(n-2))
      double e[3], f[3];
      log_rel(u, prev_q, e);
      log_rel(prev_q, prev2_q, f);
      rotate_by(u, c * e[0] + c2 * (f[0] - e[0]), c * e[1] + c2 * (f[1] - e[1]), c * e[2] + c2 * (f[2] - e[2]), q_hat);
    }

    // unchanged outputs are kept (Python hands the old array out again: == keeps 0.0 over -0.0)
    if (!(p_hat[0] == p_out[0] && p_hat[1] == p_out[1] && p_hat[2] == p_out[2])) copy3(p_hat, p_out);
    if (!(q_hat[0] == q_out[0] && q_hat[1] == q_out[1] && q_hat[2] == q_out[2] && q_hat[3] == q_out[3]))
      copy4(q_hat, q_out);
    t_s = t;
    p_in[0] = px; p_in[1] = py; p_in[2] = pz;
    copy4(q, q_in);
    v_hat[0] = vx; v_hat[1] = vy; v_hat[2] = vz;
    w_hat[0] = wx; w_hat[1] = wy; w_hat[2] = wz;
  }
};

// ShapingConfig.__post_init__: the same checks in the same order, the same messages.
inline void validate(const Params &c) {
  using detail::py_repr;
  auto fail = [](const std::string &m) { throw std::invalid_argument(m); };
  const char *ext[3] = {"max_extrapolation_s", "max_extrapolation_m", "max_extrapolation_rad"};
  const double extv[3] = {c.max_extrapolation_s, c.max_extrapolation_m, c.max_extrapolation_rad};
  for (int i = 0; i < 3; ++i)
    if (!(std::isfinite(extv[i]) && extv[i] >= 0))
      fail(std::string("ShapingConfig.") + ext[i] + " must be a finite number >= 0, got " + py_repr(extv[i]));
  const double lo = c.min_period_s, hi = c.max_period_s, d = c.default_period_s;
  if (!(std::isfinite(lo) && std::isfinite(hi) && 0 < lo && lo <= hi))
    fail("ShapingConfig needs 0 < min_period_s <= max_period_s, got " + py_repr(lo) + ", " + py_repr(hi));
  if (!(lo <= d && d <= hi))
    fail("ShapingConfig.default_period_s must be in [" + py_repr(lo) + ", " + py_repr(hi) + "] s, got " + py_repr(d));
  if (!(0 < c.period_smoothing && c.period_smoothing <= 1))
    fail("ShapingConfig.period_smoothing must be in (0, 1], got " + py_repr(c.period_smoothing));
  if (!(c.filter == FILTER_NONE || c.filter == FILTER_ONE_EURO))
    fail("ShapingConfig.filter must be one of none, one-euro, got " + std::to_string(c.filter));
  const char *cut[3] = {"min_cutoff_hz", "min_cutoff_rot_hz", "d_cutoff_hz"};
  const double cutv[3] = {c.min_cutoff_hz, c.min_cutoff_rot_hz, c.d_cutoff_hz};
  for (int i = 0; i < 3; ++i)
    if (!(std::isfinite(cutv[i]) && cutv[i] > 0))
      fail(std::string("ShapingConfig.") + cut[i] + " must be a finite number > 0, got " + py_repr(cutv[i]));
  if (!(1 <= c.filter_order && c.filter_order <= MAX_ORDER))
    fail("ShapingConfig.filter_order must be an integer in [1, 8], got " + std::to_string(c.filter_order));
  if (!(std::isfinite(c.filter_lead) && 0 <= c.filter_lead && c.filter_lead <= 1))
    fail("ShapingConfig.filter_lead must be in [0, 1], got " + py_repr(c.filter_lead));
  if (!(std::isfinite(c.filter_lead2) && 0 <= c.filter_lead2 && c.filter_lead2 <= 1))
    fail("ShapingConfig.filter_lead2 must be in [0, 1], got " + py_repr(c.filter_lead2));
  const char *bn[2] = {"beta", "beta_rot"};
  const double bv[2] = {c.beta, c.beta_rot};
  for (int i = 0; i < 2; ++i)
    if (!(std::isfinite(bv[i]) && bv[i] >= 0))
      fail(std::string("ShapingConfig.") + bn[i] + " must be a finite number >= 0, got " + py_repr(bv[i]));
}

// shaping.Segment
struct Segment {
  Target newest;
  bool moving;
  double t_start_s, period_s, period_estimate_s;
  double p_a[3], q_a[4], p_b[3], q_b[4], axis[3];
  double angle_rad, u_max;
  int64_t accepted;
  bool still;
};

// shaping.ShapingState plus shape(): one tick per call, the state kept in place.
class Shaper {
 public:
  explicit Shaper(const Params &params) : prm_(params) { validate(prm_); reset(); }

  // = a fresh ShapingState()
  void reset() {
    has_seg_ = false;
    t_last_ = -std::numeric_limits<double>::infinity();
    ignored_ = 0;
    filt_.started = false;
    set_none(ref_, 0.0);
  }

  // Other parameters from the next call on, the state kept (Python passes its config at every call; a new
  // filter_order restarts the filter at its input, as one_euro_step does).
  void set_params(const Params &params) { validate(params); prm_ = params; }
  const Params &params() const { return prm_; }

  // One tick: the newest polled target (or nullptr) and the tick time t (s, non-decreasing).
  const Reference &shape(const Target *target, double t) {
    using namespace detail;
    if (!std::isfinite(t))
      throw std::invalid_argument("shape(): t must be a finite time in seconds, got " + py_repr(t));
    bool fresh = false;
    if (target != nullptr) {
      double p_b[3], q_b[4];
      if (!valid(*target, p_b, q_b) ||
          (has_seg_ && target->session == seg_.newest.session && target->seq <= seg_.newest.seq)) {
        ++ignored_;
      } else {
        accept(*target, p_b, q_b, t);
        fresh = true;
      }
    }
    if (!has_seg_) {
      t_last_ = t;
      filt_.started = false;
      set_none(ref_, t);
      return ref_;
    }
    int kind;
    const double u = u_of(seg_, t, kind);
    double p[3], q[4];
    pose(seg_, u, p, q);
    if (prm_.filter == FILTER_ONE_EURO) {
      filt_.step(p, q, t, prm_);
      copy3(filt_.p_out, p);
      copy4(filt_.q_out, q);
    }
    t_last_ = t;
    const Target &b = seg_.newest;
    ref_.kind = kind; ref_.t = t; ref_.u = u; ref_.age_s = t - b.recv_s; ref_.recv_s = b.recv_s;
    ref_.new_target = fresh; ref_.seq = b.seq; ref_.session = b.session; ref_.frame = b.frame;
    ref_.mode = b.mode; ref_.engaged = b.engaged;
    copy3(p, ref_.p); copy4(q, ref_.q);
    return ref_;
  }

  const Reference &reference() const { return ref_; }  // the last shape()'s
  int64_t ignored() const { return ignored_; }
  bool has_newest() const { return has_seg_; }
  const Target &newest() const { return seg_.newest; }  // only with has_newest()
  int64_t accepted() const { return has_seg_ ? seg_.accepted : 0; }
  bool has_segment() const { return has_seg_; }
  const Segment &segment() const { return seg_; }       // only with has_segment()
  double t_last() const { return t_last_; }
  const OneEuroState &filter_state() const { return filt_; }

 private:
  static void set_none(Reference &r, double t) {
    const double nan = detail::NaN;
    r.kind = NONE; r.t = t; r.u = nan; r.age_s = nan; r.recv_s = nan; r.new_target = false; r.seq = -1;
    r.session = -1; r.frame = -1; r.mode = 255; r.engaged = false;
    r.p[0] = r.p[1] = r.p[2] = nan; r.q[0] = r.q[1] = r.q[2] = r.q[3] = nan;
  }

  // shaping._valid: finite position, |q| > 0.5 and finite, finite receive time; q_b = _unit(q).
  static bool valid(const Target &tg, double *p, double *q) {
    const double n = detail::norm_blas<4>(tg.q);
    if (!(std::isfinite(tg.p[0]) && std::isfinite(tg.p[1]) && std::isfinite(tg.p[2]) && std::isfinite(n) &&
          n > 0.5 && std::isfinite(tg.recv_s)))
      return false;
    detail::copy3(tg.p, p);
    detail::unit(tg.q, q);
    return true;
  }

  // shaping._u
  static double u_of(const Segment &s, double t, int &kind) {
    if (!s.moving) { kind = HELD; return 0.0; }
    const double u = (t - s.t_start_s) / s.period_s;
    if (u <= 1.0) { kind = INTERPOLATED; return 0.0 > u ? 0.0 : u; }
    if (u <= s.u_max) { kind = EXTRAPOLATED; return u; }
    kind = HELD;
    return s.u_max;
  }

  // shaping._pose
  static void pose(const Segment &s, double u, double *p, double *q) {
    using namespace detail;
    if (!s.moving || u == 0.0) { copy3(s.p_a, p); copy4(s.q_a, q); return; }
    if (s.still) copy3(s.p_a, p);
    else for (int i = 0; i < 3; ++i) p[i] = (1.0 - u) * s.p_a[i] + u * s.p_b[i];
    orientation(s.q_a, s.q_b, s.axis, s.angle_rad, u, q);
  }

  // shaping._accept: the new segment from the current reference to the target.
  void accept(const Target &tg, const double *p_b, const double *q_b_in, double t) {
    using namespace detail;
    Segment n;
    n.newest = tg;
    if (!has_seg_) {
      n.moving = false;
      n.t_start_s = n.period_s = n.period_estimate_s = NaN;
      copy3(p_b, n.p_a); copy4(q_b_in, n.q_a); copy3(p_b, n.p_b); copy4(q_b_in, n.q_b);
      n.axis[0] = n.axis[1] = n.axis[2] = 0.0;
      n.angle_rad = 0.0; n.u_max = 1.0; n.accepted = 1; n.still = false;
      seg_ = n;
      has_seg_ = true;
      return;
    }
    const Segment &s = seg_;
    const Target &old = s.newest;
    double t_start = t_last_ > tg.recv_s ? t_last_ : tg.recv_s;  // min(max(recv, t_last), t)
    if (t < t_start) t_start = t;
    int kind;
    double q_a[4];
    pose(s, u_of(s, t_start, kind), n.p_a, q_a);
    unit(q_a, n.q_a);
    double est = s.period_estimate_s;
    const bool restart = tg.session != old.session || tg.mode != old.mode;
    double interval = tg.recv_s - old.recv_s;
    if (!restart && interval <= prm_.max_period_s) {
      if (prm_.min_period_s > interval) interval = prm_.min_period_s;
      est = std::isnan(est) ? interval : est + prm_.period_smoothing * (interval - est);
    }
    const double period = std::isnan(est) ? prm_.default_period_s : est;
    copy4(q_b_in, n.q_b);
    relative(n.q_a, n.q_b, n.axis, n.angle_rad);
    copy3(p_b, n.p_b);
    const double d[3] = {p_b[0] - n.p_a[0], p_b[1] - n.p_a[1], p_b[2] - n.p_a[2]};
    const double dist = norm_blas<3>(d);
    double du = prm_.max_extrapolation_s / period;
    if (dist > 0) { const double v = prm_.max_extrapolation_m / dist; if (v < du) du = v; }
    if (n.angle_rad > 0) { const double v = prm_.max_extrapolation_rad / n.angle_rad; if (v < du) du = v; }
    n.moving = true;
    n.t_start_s = t_start;
    n.period_s = period;
    n.period_estimate_s = est;
    n.u_max = 1.0 + du;
    n.accepted = s.accepted + 1;
    n.still = n.p_a[0] == n.p_b[0] && n.p_a[1] == n.p_b[1] && n.p_a[2] == n.p_b[2];
    seg_ = n;
  }

  Params prm_;
  bool has_seg_ = false;
  Segment seg_{};
  double t_last_ = -std::numeric_limits<double>::infinity();
  int64_t ignored_ = 0;
  OneEuroState filt_;
  Reference ref_{};
};

}  // namespace shaping
}  // namespace teleop
