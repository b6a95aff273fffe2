// Bindings of the whole chain (pipeline.hpp): the Pipeline (the live loop a tick at a time, a replay's ticks in
// one call), its log rows (ROW_FIELDS), and gather, a log reader's copy loop.
#include "common.hpp"
#include "pipeline.hpp"

#include <cstdint>

// Pipeline.run / run_range (bound below)
static int64_t pipeline_run(Pipeline &pl, nb::handle recv_, nb::handle seq_, nb::handle session_, nb::handle mode_,
                            nb::handle engaged_, nb::handle p_, nb::handle q_, nb::handle index_,
                            nb::handle deadline_, nb::handle dli_, nb::handle ticks_, int64_t inhibit_tick,
                            nb::handle rows_, int64_t begin, int64_t end) {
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

void bind_pipeline(nb::module_ &m) {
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
      // set_physics(libmujoco path, model address, data address, qpos, ctrl (MuJoCo's arrays), qadr, th_ref, q,
      // lower, upper, follow, ff_dt, substeps, owner): teleop.physics.MujocoArm's state and constants; the chain
      // then steps MuJoCo (physics_arm.hpp) instead of the kinematic arm
      .def("set_physics", [](Pipeline &pl, const std::string &lib, uintptr_t model, uintptr_t data, nb::handle qpos_,
                             nb::handle ctrl_, const std::vector<int> &qadr, In1 th_ref, In1 q, In1 lower, In1 upper,
                             In1 follow, In1 ff_dt, int substeps, nb::object owner) {
        const int nq = pl.ctl->robot.nq;
        if (pl.ctl->robot.nv != nq || (int)qadr.size() != nq) throw nb::value_error("set_physics: one coordinate a joint");
        if (substeps < 1 || !model || !data) throw nb::value_error("set_physics: substeps >= 1, a model and data");
        auto arr = [](nb::handle h, const char *what, npy_intp &n) {
          if (!PyArray_Check(h.ptr())) throw nb::type_error((std::string(what) + ": a numpy array").c_str());
          PyArrayObject *a = (PyArrayObject *)h.ptr();
          if (PyArray_TYPE(a) != NPY_DOUBLE || !PyArray_IS_C_CONTIGUOUS(a) || !PyArray_ISWRITEABLE(a))
            throw nb::type_error((std::string(what) + ": float64, contiguous, writable").c_str());
          n = PyArray_SIZE(a);
          return (double *)PyArray_DATA(a);
        };
        npy_intp n_qpos, n_ctrl;
        auto a = std::make_unique<PhysicsArm>();
        a->qpos = arr(qpos_, "qpos", n_qpos);
        a->ctrl = arr(ctrl_, "ctrl", n_ctrl);
        for (int i : qadr)
          if (i < 0 || i >= n_qpos) throw nb::value_error("set_physics: a qpos address outside qpos");
        if (n_ctrl != nq) throw nb::value_error("set_physics: one actuator a joint");
        a->mj_step = PhysicsArm::find_step(lib);
        a->model = (const void *)model; a->data = (void *)data; a->qadr = qadr; a->robot = &pl.ctl->robot;
        a->substeps = substeps;
        a->th_ref = cvec(th_ref, nq, "th_ref"); a->q = cvec(q, nq, "q");
        a->lower = cvec(lower, nq, "lower"); a->upper = cvec(upper, nq, "upper");
        a->follow = cvec(follow, nq, "follow"); a->ff_dt = cvec(ff_dt, nq, "ff_dt");
        a->qc.resize(nq); a->inc.resize(nq); a->th.resize(nq); a->dth.resize(nq); a->lo.resize(nq); a->hi.resize(nq);
        a->keep = owner;
        pl.physics = std::move(a);
        pl.arm = pl.physics.get();
      })
      .def_prop_ro("q", [](Pipeline &pl) {  // the arm's measured q (a copy)
        const VecX &q = pl.arm->measured_q();
        PyObject *o = np_new(q.size());
        std::copy(q.data(), q.data() + q.size(), (double *)PyArray_DATA((PyArrayObject *)o));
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
}
