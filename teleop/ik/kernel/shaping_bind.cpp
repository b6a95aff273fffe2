// Bindings of the compiled reference shaping (shaping.hpp), for the tests and teleop.control.shaping_kernel.
// Its own translation unit (no Pinocchio headers): a change here rebuilds in seconds.
#include <nanobind/nanobind.h>
#include <nanobind/stl/array.h>
#include <nanobind/stl/string.h>

#include <array>

#include "shaping.hpp"

namespace nb = nanobind;
namespace sh = teleop::shaping;

namespace {

nb::tuple tup3(const double *v) { return nb::make_tuple(v[0], v[1], v[2]); }
nb::tuple tup4(const double *v) { return nb::make_tuple(v[0], v[1], v[2], v[3]); }

sh::Target make_target(double recv_s, int64_t seq, int32_t session, int32_t frame, int mode, bool engaged,
                       const std::array<double, 3> &p, const std::array<double, 4> &q) {
  if (mode < 0 || mode > 255) throw nb::value_error("ShapingTarget: mode must be in [0, 255]");
  sh::Target t{};
  t.recv_s = recv_s; t.seq = seq; t.session = session; t.frame = frame;
  t.mode = static_cast<uint8_t>(mode); t.engaged = engaged;
  for (int i = 0; i < 3; ++i) t.p[i] = p[i];
  for (int i = 0; i < 4; ++i) t.q[i] = q[i];
  return t;
}

}  // namespace

void bind_shaping(nb::module_ &m) {
  m.attr("SHAPING_KINDS") = nb::make_tuple("interpolated", "extrapolated", "held", "none");
  m.attr("SHAPING_FILTERS") = nb::make_tuple("none", "one-euro");
  m.attr("SHAPING_MAX_ORDER") = sh::MAX_ORDER;

  nb::class_<sh::Params>(m, "ShapingParams")
      .def(nb::init<>())
      .def_rw("max_extrapolation_s", &sh::Params::max_extrapolation_s)
      .def_rw("max_extrapolation_m", &sh::Params::max_extrapolation_m)
      .def_rw("max_extrapolation_rad", &sh::Params::max_extrapolation_rad)
      .def_rw("min_period_s", &sh::Params::min_period_s)
      .def_rw("max_period_s", &sh::Params::max_period_s)
      .def_rw("default_period_s", &sh::Params::default_period_s)
      .def_rw("period_smoothing", &sh::Params::period_smoothing)
      .def_rw("filter", &sh::Params::filter)
      .def_rw("min_cutoff_hz", &sh::Params::min_cutoff_hz)
      .def_rw("min_cutoff_rot_hz", &sh::Params::min_cutoff_rot_hz)
      .def_rw("beta", &sh::Params::beta)
      .def_rw("beta_rot", &sh::Params::beta_rot)
      .def_rw("d_cutoff_hz", &sh::Params::d_cutoff_hz)
      .def_rw("filter_order", &sh::Params::filter_order)
      .def_rw("filter_lead", &sh::Params::filter_lead)
      .def_rw("filter_lead2", &sh::Params::filter_lead2);

  nb::class_<sh::Target>(m, "ShapingTarget")
      .def("__init__",
           [](sh::Target *t, double recv_s, int64_t seq, int32_t session, int32_t frame, int mode, bool engaged,
              const std::array<double, 3> &p, const std::array<double, 4> &q) {
             new (t) sh::Target(make_target(recv_s, seq, session, frame, mode, engaged, p, q));
           },
           nb::arg("recv_s"), nb::arg("seq"), nb::arg("session"), nb::arg("frame"), nb::arg("mode"),
           nb::arg("engaged"), nb::arg("p"), nb::arg("q"))
      .def_ro("recv_s", &sh::Target::recv_s).def_ro("seq", &sh::Target::seq)
      .def_ro("session", &sh::Target::session).def_ro("frame", &sh::Target::frame)
      .def_prop_ro("mode", [](const sh::Target &t) { return int(t.mode); })
      .def_ro("engaged", &sh::Target::engaged)
      .def_prop_ro("p", [](const sh::Target &t) { return tup3(t.p); })
      .def_prop_ro("q", [](const sh::Target &t) { return tup4(t.q); });

  nb::class_<sh::Reference>(m, "ShapingReference")
      .def_ro("kind", &sh::Reference::kind).def_ro("t", &sh::Reference::t).def_ro("u", &sh::Reference::u)
      .def_ro("age_s", &sh::Reference::age_s).def_ro("recv_s", &sh::Reference::recv_s)
      .def_ro("new_target", &sh::Reference::new_target).def_ro("seq", &sh::Reference::seq)
      .def_ro("session", &sh::Reference::session).def_ro("frame", &sh::Reference::frame)
      .def_prop_ro("mode", [](const sh::Reference &r) { return int(r.mode); })
      .def_ro("engaged", &sh::Reference::engaged)
      .def_prop_ro("p", [](const sh::Reference &r) { return tup3(r.p); })
      .def_prop_ro("q", [](const sh::Reference &r) { return tup4(r.q); });

  nb::class_<sh::Shaper>(m, "Shaper")
      .def(nb::init<const sh::Params &>(), nb::arg("params"))
      .def("reset", &sh::Shaper::reset)
      .def("set_params", &sh::Shaper::set_params, nb::arg("params"))
      .def("copy", [](const sh::Shaper &s) { return sh::Shaper(s); })
      // one tick; returns a copy of the reference (the Shaper's own is overwritten by the next call)
      .def("shape", [](sh::Shaper &s, const sh::Target *target, double t) { return s.shape(target, t); },
           nb::arg("target").none(), nb::arg("t"))
      .def("shape_none", [](sh::Shaper &s, double t) { return s.shape(nullptr, t); }, nb::arg("t"))
      .def_prop_ro("ignored", &sh::Shaper::ignored)
      .def_prop_ro("accepted", &sh::Shaper::accepted)
      .def_prop_ro("has_newest", &sh::Shaper::has_newest)
      .def_prop_ro("newest", [](const sh::Shaper &s) -> nb::object {
        return s.has_newest() ? nb::cast(s.newest()) : nb::none();
      })
      .def_prop_ro("t_last", &sh::Shaper::t_last)
      // the segment, for tests: (t_start_s, period_s, period_estimate_s, u_max, angle_rad, still) or None
      .def_prop_ro("segment", [](const sh::Shaper &s) -> nb::object {
        if (!s.has_segment()) return nb::none();
        const sh::Segment &g = s.segment();
        return nb::make_tuple(g.t_start_s, g.period_s, g.period_estimate_s, g.u_max, g.angle_rad, g.still);
      });

  // the helpers whose arithmetic the bit-identity rests on, for the tests
  m.def("shaping_norm3", [](const std::array<double, 3> &v) { return sh::detail::norm_blas<3>(v.data()); });
  m.def("shaping_norm4", [](const std::array<double, 4> &v) { return sh::detail::norm_blas<4>(v.data()); });
  m.def("shaping_pow2", [](double x) { return sh::detail::pow2(x); });
  // shaping._relative(q0, q1) -> (q1 sign-aligned, axis, angle)
  m.def("shaping_relative", [](const std::array<double, 4> &q0, std::array<double, 4> q1) {
    double axis[3], angle;
    sh::detail::relative(q0.data(), q1.data(), axis, angle);
    return nb::make_tuple(tup4(q1.data()), tup3(axis), angle);
  });
  m.def("shaping_repr", [](double x) { return sh::detail::py_repr(x); });
}
