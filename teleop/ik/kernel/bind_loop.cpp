// Bindings of the native loop (loop.hpp): built, fed, started, watched and joined by
// teleop.control.native_loop.NativeLoop. Every call that waits releases the GIL; the loop thread never takes it.
#include "common.hpp"
#include "loop.hpp"

#include <cstdint>

namespace {

template <class T> T *array_data(nb::handle h, int type, const char *what, npy_intp *size = nullptr) {
  if (!PyArray_Check(h.ptr())) throw nb::type_error((std::string(what) + ": expected a numpy array").c_str());
  PyArrayObject *a = (PyArrayObject *)h.ptr();
  if (PyArray_TYPE(a) != type || !PyArray_IS_C_CONTIGUOUS(a) || !PyArray_ISWRITEABLE(a))
    throw nb::type_error((std::string(what) + ": wrong dtype, not C-contiguous or read-only").c_str());
  if (size) *size = PyArray_SIZE(a);
  return (T *)PyArray_DATA(a);
}

nb::object copy_out(const std::vector<double> &v, size_t n) {
  PyObject *o = np_new((Eigen::Index)n);
  std::copy(v.data(), v.data() + n, (double *)PyArray_DATA((PyArrayObject *)o));
  return nb::steal(o);
}

struct Loop {  // the Python object: the loop and what keeps its buffers alive
  NativeLoop loop;
  nb::object pipeline, ring_owner;
};

void check_idle(Loop &L, const char *what) {
  if (L.loop.th.joinable() && !L.loop.done.load())
    throw nb::value_error((std::string(what) + ": the loop is running").c_str());
}

}  // namespace

void bind_loop(nb::module_ &m) {
  nb::class_<Loop>(m, "NativeLoop")
      // NativeLoop(pipeline or None (the floor: a no-op tick), period_s, spin_s, history, n_max, queue_capacity)
      .def("__init__", [](Loop *L, nb::object pipeline, double period, double spin_s, int64_t history, int64_t n_max,
                          int64_t queue_capacity) {
        if (!(period > 0) || !(spin_s >= 0) || history < 1 || n_max < 0 || queue_capacity < 1)
          throw nb::value_error("NativeLoop: period > 0, spin_s >= 0, history >= 1, n_max >= 0, capacity >= 1");
        new (L) Loop();
        L->pipeline = pipeline;
        if (!pipeline.is_none()) L->loop.pl = &nb::cast<Pipeline &>(pipeline);
        L->loop.period = period;
        L->loop.spin_s = spin_s;
        L->loop.prepare(history, n_max);
        L->loop.queue.size((size_t)queue_capacity);
      }, nb::arg("pipeline").none(), nb::arg("period_s"), nb::arg("spin_s"), nb::arg("history"), nb::arg("n_max"),
         nb::arg("queue_capacity"))
      // set_ring(header int64, seq int64, slots uint8 (cap x itemsize), i_head, i_tail, i_drops, head, owner):
      // the recorder's segment (teleop.record.ring); `owner` is kept alive while the loop holds the pointers
      .def("set_ring", [](Loop &L, nb::handle hdr, nb::handle seq, nb::handle slots, int i_head, int i_tail,
                          int i_drops, int64_t head, nb::object owner) {
        check_idle(L, "set_ring");
        if (!L.loop.pl) throw nb::value_error("set_ring: the floor writes no rows");
        npy_intp nh, ns, nb_;
        RowRing &r = L.loop.ring;
        r.hdr = array_data<int64_t>(hdr, NPY_INT64, "header", &nh);
        r.seq = array_data<int64_t>(seq, NPY_INT64, "seq", &ns);
        r.slots = array_data<uint8_t>(slots, NPY_UINT8, "slots", &nb_);
        r.item = L.loop.pl->rows.row.size();
        if (!r.item || ns < 1 || (size_t)nb_ != (size_t)ns * r.item)
          throw nb::value_error("set_ring: slots must hold len(seq) rows of the pipeline's row size");
        if (i_head < 0 || i_tail < 0 || i_drops < 0 || i_head >= nh || i_tail >= nh || i_drops >= nh)
          throw nb::value_error("set_ring: a header index outside the header");
        r.cap = ns; r.head = head; r.i_head = i_head; r.i_tail = i_tail; r.i_drops = i_drops;
        L.loop.has_ring = true;
        L.ring_owner = owner;
      }, nb::arg("header"), nb::arg("seq"), nb::arg("slots"), nb::arg("i_head"), nb::arg("i_tail"), nb::arg("i_drops"),
         nb::arg("head"), nb::arg("owner").none())
      // the test clock: time jumps to each deadline (lateness and compute 0), from t0 (monotonic s) and t0_wall
      .def("set_virtual_clock", [](Loop &L, double t0, double t0_wall, int64_t inhibit_at) {
        check_idle(L, "set_virtual_clock");
        L.loop.virtual_clock = true; L.loop.t0 = t0; L.loop.t0_wall = t0_wall; L.loop.inhibit_at = inhibit_at;
      })
      // push(recv_s, seq, session id, session bytes, mode, engaged, p (3), q (4), release_k) -> bool (False: full).
      // From one producer thread at a time (the feeder); wait-free.
      .def("push", [](Loop &L, double recv_s, int64_t seq, int session, nb::bytes sb, int mode, bool engaged,
                      nb::handle p_, nb::handle q_, int64_t release_k) {
        QueuedTarget x;
        x.t.recv_s = recv_s; x.t.seq = seq; x.t.session = session; x.t.frame = 0; x.t.mode = (uint8_t)mode;
        x.t.engaged = engaged;
        const double *p = np_vec(p_.ptr(), 3, "position_m", false), *q = np_vec(q_.ptr(), 4, "quat_xyzw", false);
        std::copy(p, p + 3, x.t.p); std::copy(q, q + 4, x.t.q);
        x.release_k = release_k;
        x.session_len = (int32_t)std::min<size_t>(sb.size(), SESSION_BYTES);
        std::memcpy(x.session, sb.c_str(), (size_t)x.session_len);
        return L.loop.queue.push(x);
      })
      // start(duration_s (0: none), max_ticks (0: none)): the thread starts and publishes its id (tid), then
      // waits for go() (the caller sets its scheduling between the two)
      .def("start", [](Loop &L, double duration_s, int64_t max_ticks) {
        if (L.loop.th.joinable()) throw nb::value_error("start: a NativeLoop runs once");
        L.loop.duration_s = duration_s;
        if (max_ticks > 0) L.loop.max_ticks = max_ticks;
        L.loop.start();
        nb::gil_scoped_release unlocked;
        while (!L.loop.tid.load()) std::this_thread::sleep_for(std::chrono::microseconds(20));
      })
      .def_prop_rw("spin_s", [](Loop &L) { return L.loop.spin_s; }, [](Loop &L, double s) {
        if (L.loop.go.load() && !L.loop.done.load()) throw nb::value_error("spin_s: the loop is running");
        if (!(s >= 0)) throw nb::value_error("spin_s >= 0");
        L.loop.spin_s = s;
      })
      .def_prop_ro("tid", [](Loop &L) { return L.loop.tid.load(); })
      .def("go", [](Loop &L) { L.loop.go.store(true, std::memory_order_release); })
      .def("request_stop", [](Loop &L) { L.loop.stop_req.store(true); })
      .def("inhibit", [](Loop &L) { L.loop.inhibit_req.store(true); })
      // wait(timeout_s) -> done: sleeps (GIL released) until the thread ends or the timeout passes
      .def("wait", [](Loop &L, double timeout_s) {
        nb::gil_scoped_release unlocked;
        const double end = mono_now() + std::max(timeout_s, 0.0);
        while (!L.loop.done.load(std::memory_order_acquire)) {
          const double left = end - mono_now();
          if (left <= 0) return false;
          std::this_thread::sleep_for(std::chrono::microseconds((int64_t)(std::min(left, 1e-3) * 1e6) + 1));
        }
        return true;
      })
      .def("join", [](Loop &L) {
        L.loop.stop_req.store(true);
        nb::gil_scoped_release unlocked;
        L.loop.join();
      })
      .def_prop_ro("ticks", [](Loop &L) { return L.loop.ticks_pub.load(std::memory_order_acquire); })
      .def_prop_ro("faults", [](Loop &L) { return L.loop.faults_pub.load(std::memory_order_acquire); })
      .def_prop_ro("done", [](Loop &L) { return L.loop.done.load(); })
      .def_prop_ro("queued", [](Loop &L) { return L.loop.queue.queued(); })
      .def_prop_ro("queue_full", [](Loop &L) { return L.loop.queue.full; })
      // after join(): what the run measured (FixedRateLoop's counters and rings, the summary's arrays and counts)
      .def("results", [](Loop &L) {
        check_idle(L, "results");
        NativeLoop &l = L.loop;
        nb::dict d;
        d["executed"] = l.executed; d["deadline_index"] = l.deadline_index; d["missed"] = l.missed;
        d["t0"] = l.t0; d["t0_wall"] = l.t0_wall;
        d["n_late"] = l.n_late; d["n_comp"] = l.n_comp; d["late_max"] = l.late_max; d["comp_max"] = l.comp_max;
        d["late"] = copy_out(l.late, (size_t)std::min<int64_t>(l.n_late, (int64_t)l.late.size()));
        d["comp"] = copy_out(l.comp, (size_t)std::min<int64_t>(l.n_comp, (int64_t)l.comp.size()));
        d["err_p"] = copy_out(l.err_p, l.err_p.size());
        d["err_r"] = copy_out(l.err_r, l.err_r.size());
        d["delay"] = copy_out(l.delay, l.delay.size());
        d["status_counts"] = std::vector<int64_t>(l.status_counts, l.status_counts + 16);
        d["events"] = std::vector<int64_t>{l.ev_hold, l.ev_halt, l.ev_resume};
        d["returned"] = l.returned; d["superseded"] = l.superseded;
        d["left_queued"] = (int64_t)l.queue.queued();
        d["queue_full"] = (int64_t)l.queue.full;
        d["fault_tick"] = l.fault_tick; d["log_failed_tick"] = l.log_failed_tick;
        d["ring_head"] = l.ring.head;
        d["error"] = l.error;
        return d;
      });
}
