// The native loop (teleop.control.native_loop.NativeLoop): one C++ thread owns the whole cycle of the live run and
// never takes the GIL. Each deadline it waits (clock_nanosleep to an absolute time, then a spin), takes the newest
// target from a lock-free single-producer/single-consumer queue, steps the compiled chain (Pipeline: shaping,
// controller tick, simulated arm), writes the log row into the recorder's shared-memory ring (teleop.record.ring's
// protocol) and updates its statistics. Python builds it, feeds the queue (the receivers' one admission path stays
// Python: teleop.stream.admit_payload), supervises it and joins it.
//
// The schedule is teleop.control.loop.FixedRateLoop's, operation for operation: deadline k = t0 + k*period, a
// deadline passed before its wait began (or woken for after the next one) is missed and skipped, the invariant
// executed + missed == deadline_index + 1. Times are CLOCK_MONOTONIC seconds (Python's time.monotonic).
//
// The arm: the Pipeline's SimArm (sim_arm.hpp), called through two members only: `q` (the measured configuration
// at the start of a tick) and `step(q_cmd)`. A physics arm (MuJoCo's mj_step, through its C API, no GIL) plugs in
// by providing the same two members to the Pipeline (docs/ARCHITECTURE.md, "The native loop"). Anything that needs
// Python each tick (the numpy controller, a Python source polled per tick) runs on the Python loop instead.
#pragma once

#include "pipeline.hpp"

#include <atomic>
#include <cerrno>
#include <chrono>
#include <cstdint>
#include <thread>

#include <pthread.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

// ------------------------------------------------------------------ the target queue (SPSC, lock-free)
// One accepted target as the producer (a Python receiver thread) hands it over: the target, its session's bytes
// (the loop registers a new session id with the rows when it first takes one) and, for scripted tests, the first
// deadline index at which it may be taken (0: at once).
struct QueuedTarget {
  shaping::Target t;
  int64_t release_k = 0;
  int32_t session_len = 0;
  char session[SESSION_BYTES];
};

struct TargetQueue {
  std::vector<QueuedTarget> buf;
  uint64_t mask = 0;
  alignas(64) std::atomic<uint64_t> head{0};  // written by the producer only
  alignas(64) std::atomic<uint64_t> tail{0};  // written by the consumer only
  alignas(64) uint64_t full = 0;              // pushes refused (the queue full: the loop is not taking them)

  void size(size_t capacity) {  // a power of two
    size_t c = 1;
    while (c < capacity) c <<= 1;
    buf.assign(c, QueuedTarget());
    mask = c - 1;
  }
  bool push(const QueuedTarget &x) {
    const uint64_t h = head.load(std::memory_order_relaxed);
    if (h - tail.load(std::memory_order_acquire) >= buf.size()) { ++full; return false; }
    buf[h & mask] = x;
    head.store(h + 1, std::memory_order_release);  // publishes the element
    return true;
  }
  const QueuedTarget *front() const {
    const uint64_t t = tail.load(std::memory_order_relaxed);
    return t == head.load(std::memory_order_acquire) ? nullptr : &buf[t & mask];
  }
  void pop() { tail.store(tail.load(std::memory_order_relaxed) + 1, std::memory_order_release); }
  uint64_t queued() const { return head.load(std::memory_order_acquire) - tail.load(std::memory_order_acquire); }
};

// ------------------------------------------------------------------ the recorder's ring, producer side
// teleop.record.recorder.Recorder.put in C++ (the protocol of teleop/record/recorder.py): copy the row into slot
// head % cap, THEN publish seq = head + 1, THEN HEAD; never overwrite a slot the writer has not consumed (a full
// ring counts a drop). Release stores make the order hold on any CPU, not only on x86-64's.
struct RowRing {
  int64_t *hdr = nullptr, *seq = nullptr;
  uint8_t *slots = nullptr;
  int64_t cap = 0, head = 0;
  size_t item = 0;
  int i_head = 0, i_tail = 1, i_drops = 2;  // header indexes (teleop.record.ring: HEAD, TAIL, DROPS)

  bool put(const uint8_t *row) {
    if (head - __atomic_load_n(&hdr[i_tail], __ATOMIC_ACQUIRE) >= cap) {
      __atomic_store_n(&hdr[i_drops], hdr[i_drops] + 1, __ATOMIC_RELAXED);  // one writing thread: no RMW race
      return false;
    }
    const int64_t i = head % cap;
    std::memcpy(slots + i * item, row, item);
    ++head;
    __atomic_store_n(&seq[i], head, __ATOMIC_RELEASE);
    __atomic_store_n(&hdr[i_head], head, __ATOMIC_RELEASE);
    return true;
  }
};

// ------------------------------------------------------------------ the loop
static inline double mono_now() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}
static inline double wall_now() {  // Python's time.time()
  timespec ts;
  clock_gettime(CLOCK_REALTIME, &ts);
  return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

struct NativeLoop {
  Pipeline *pl = nullptr;  // nullptr: the floor (a no-op tick: the wait and the statistics only)
  double period = 1e-3, spin_s = 2e-4;
  int64_t limit = INT64_MAX, max_ticks = INT64_MAX;  // the first deadline index not run; ticks to run at most
  double duration_s = 0.0;                          // > 0: limit from t0 + duration_s (FixedRateLoop.run)
  bool virtual_clock = false;  // tests: time jumps to each deadline (lateness 0, compute 0), t0 and t0_wall given
  double v_now = 0.0;
  int64_t inhibit_at = -1;  // tests: inhibit targets after this tick's row (as the live run on a log failure)
  TargetQueue queue;
  RowRing ring;
  bool has_ring = false;

  // statistics (FixedRateLoop's): rings of the last `history` samples, maxima over the run
  std::vector<double> late, comp;
  int64_t n_late = 0, n_comp = 0;
  double late_max = -INF, comp_max = -INF;
  int64_t executed = 0, deadline_index = 0, missed = 0;
  double t0 = NaN, t0_wall = NaN, wake = NaN, last_late = NaN, last_comp = NaN;
  // the run summary's per-deadline arrays (index k < n_max) and counts
  std::vector<double> err_p, err_r, delay;
  int64_t status_counts[16] = {0};
  int64_t ev_hold = 0, ev_halt = 0, ev_resume = 0, returned = 0, superseded = 0;
  int64_t fault_tick = -1, log_failed_tick = -1;
  int last_mode = HALT;
  std::string error;  // an exception that ended the thread (never expected)

  // supervision (atomics: read by Python's thread while this one runs)
  std::atomic<bool> stop_req{false}, inhibit_req{false}, go{false}, done{false};
  std::atomic<int64_t> ticks_pub{0}, faults_pub{0};
  std::atomic<long> tid{0};
  std::thread th;

  void prepare(int64_t history, int64_t n_max) {
    late.assign((size_t)history, 0.0);
    comp.assign((size_t)history, 0.0);
    err_p.assign((size_t)n_max, NaN);
    err_r.assign((size_t)n_max, NaN);
    delay.assign((size_t)n_max, NaN);
  }

  double clock() const { return virtual_clock ? v_now : mono_now(); }
  void sleep_until(double t) {
    if (virtual_clock) { v_now = std::max(v_now, t); return; }
    timespec ts;
    const double s = std::floor(t);
    ts.tv_sec = (time_t)s;
    ts.tv_nsec = (long)((t - s) * 1e9);
    if (ts.tv_nsec >= 1000000000L) { ts.tv_sec += 1; ts.tv_nsec -= 1000000000L; }
    while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == EINTR) {}
  }

  int64_t index_after(double t) const {  // FixedRateLoop._index_after: smallest k >= 0 with t0 + k*period > t
    int64_t k = std::max<int64_t>(0, (int64_t)std::floor((t - t0) / period) + 1);
    while (t0 + k * period <= t) ++k;
    while (k > 0 && t0 + (k - 1) * period > t) --k;
    return k;
  }

  bool wait(double now) {  // FixedRateLoop._wait (no gc step: there is no interpreter here)
    int64_t k = deadline_index + 1;
    double d = t0 + k * period;
    for (;;) {
      if (now > d) {
        const int64_t after = index_after(now);
        missed += std::min(after, limit) - k;
        k = after;
        d = t0 + k * period;
      }
      if (k >= limit) { deadline_index = limit - 1; return false; }
      if (d - now - spin_s > 0) sleep_until(d - spin_s);
      now = clock();
      while (now < d) {
        if (virtual_clock) v_now = d;
        now = clock();
      }
      if (now <= t0 + (k + 1) * period) break;
    }
    deadline_index = k;
    ++executed;
    const double x = now - d;
    last_late = x;
    late[(size_t)(n_late % (int64_t)late.size())] = x;
    ++n_late;
    late_max = std::max(late_max, x);
    wake = now;
    return true;
  }

  void record_compute(double now) {
    const double x = now - wake;
    last_comp = x;
    comp[(size_t)(n_comp % (int64_t)comp.size())] = x;
    ++n_comp;
    comp_max = std::max(comp_max, x);
  }

  // the newest target released by deadline k, or nullptr; every one taken registers its session with the rows
  QueuedTarget taken;
  const shaping::Target *take(int64_t k) {
    int n = 0;
    for (const QueuedTarget *x; (x = queue.front()) && x->release_k <= k; queue.pop(), ++n) {
      const int32_t s = x->t.session;
      if (s >= 0 && (size_t)s >= pl->rows.sessions.size()) pl->rows.sessions.resize((size_t)s + 1);
      if (s >= 0 && pl->rows.sessions[(size_t)s].empty() && x->session_len > 0)
        pl->rows.sessions[(size_t)s].assign(x->session, (size_t)x->session_len);
      taken = *x;
    }
    if (!n) return nullptr;
    ++returned;
    superseded += n - 1;
    return &taken.t;
  }

  void tick(int64_t n, int64_t k, double t) {
    if (!pl) return;  // the floor
    const double poll_s = clock();
    const shaping::Target *tg = take(k);
    const int code = pl->step(tg, t);
    const shaping::Reference &ref = pl->shaper.reference();
    if (has_ring) {
      if (n == 0) { pl->rows.t0_mono = t0; pl->rows.t0_ns = (int64_t)std::nearbyint(t0_wall * 1e9); }
      pl->rows.fill(n, k, t, last_late, last_comp, tg, ref, pl->st, pl->q_start, pl->q_cmd, code);
      ring.put(pl->rows.row.data());
    }
    status_counts[code & 15] += 1;
    if (pl->st.faults && fault_tick < 0) fault_tick = n;
    faults_pub.store(pl->st.faults, std::memory_order_release);  // after the first fault's text (never rewritten)
    if ((inhibit_req.load(std::memory_order_relaxed) || n == inhibit_at) && !pl->st.inhibit) {
      pl->st.inhibit = true;  // the log is failing: nothing new is applied, the arm holds (then halts)
      log_failed_tick = n;
    }
    if (k < (int64_t)err_p.size()) {
      err_p[(size_t)k] = pl->st.err_pos_m;
      err_r[(size_t)k] = pl->st.err_rot_rad;
      if (ref.new_target) delay[(size_t)k] = poll_s - ref.recv_s;
    }
    if (pl->st.mode != last_mode) {
      (pl->st.mode == HOLD ? ev_hold : pl->st.mode == HALT ? ev_halt : ev_resume) += 1;
      last_mode = pl->st.mode;
    }
  }

  void body() {  // the thread: FixedRateLoop.run's loop
    pthread_setname_np(pthread_self(), "teleop-loop");  // /proc/PID/task/TID/comm: how tools find it
    tid.store((long)syscall(SYS_gettid));
    while (!go.load(std::memory_order_acquire) && !stop_req.load(std::memory_order_relaxed))
      std::this_thread::sleep_for(std::chrono::microseconds(50));
    try {
      if (!stop_req.load()) {
        if (!virtual_clock) { t0 = mono_now(); t0_wall = wall_now(); }
        v_now = t0;
        wake = t0;
        executed = 1;
        deadline_index = 0;
        if (duration_s > 0) {
          const double t_end = t0 + duration_s;
          limit = index_after(t_end);
          if (limit > 1 && t0 + (limit - 1) * period >= t_end) --limit;
        }
        for (;;) {
          const int64_t k = deadline_index;
          tick(executed - 1, k, t0 + k * period);
          record_compute(clock());
          ticks_pub.store(executed, std::memory_order_release);
          if (executed >= max_ticks || stop_req.load(std::memory_order_relaxed)) break;
          if (!wait(clock())) break;
        }
      }
    } catch (const std::exception &ex) {
      error = ex.what();
    }
    done.store(true, std::memory_order_release);
  }

  void start() { th = std::thread([this] { body(); }); }
  void join() {
    if (th.joinable()) th.join();
  }
  ~NativeLoop() {
    stop_req.store(true);
    join();
  }
};
