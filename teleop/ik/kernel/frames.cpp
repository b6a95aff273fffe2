// The MCAP sink's chunk records in C++: teleop.record.mcap_sink's per-tick frame (one Message record per
// channel of a tick, side by side, the absent ones left out) assembled row by row, the bytes the numpy
// encoder (McapSink._encode_numpy) writes. Nothing here knows the message types: the sink compiles each
// channel's CDR layout (teleop.record.cdr) into a byte template and a list of copy operations from the
// row's fields (McapSink._frame_program), so this file only executes that program.
// Its own translation unit (no Pinocchio headers): a change here rebuilds in seconds.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/pair.h>
#include <nanobind/stl/vector.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>

#if defined(__x86_64__)
#include <immintrin.h>
#endif

namespace nb = nanobind;

namespace {

// ------------------------------------------------------------------ CRC-32 (zlib's, IEEE 802.3, reflected)
// MCAP's chunk checksum over the uncompressed records: zlib's crc32_z (no SIMD in the distribution's zlib)
// reads ~2.3 GB/s here; carry-less multiplication folds 64 bytes a step, ~10x faster ("Fast CRC Computation
// for Generic Polynomials Using PCLMULQDQ Instruction", V. Gopal, E. Ozturk et al., Intel, 2009; the
// constants of its bit-reflected form for this polynomial, as in Chromium's zlib crc32_simd.c). Used where
// the CPU has PCLMULQDQ and SSE4.1 (checked at run time; the module is built for baseline x86-64); the tests
// compare it with zlib.crc32 on every length and alignment.
uint32_t CRC_TABLE[256];
bool crc_table_init() {
  for (uint32_t i = 0; i < 256; ++i) {
    uint32_t c = i;
    for (int k = 0; k < 8; ++k) c = c & 1 ? 0xEDB88320u ^ (c >> 1) : c >> 1;
    CRC_TABLE[i] = c;
  }
  return true;
}
const bool CRC_TABLE_READY = crc_table_init();

uint32_t crc32_bytes(const uint8_t *b, size_t n, uint32_t c) {  // c: the inverted running value
  for (size_t i = 0; i < n; ++i) c = CRC_TABLE[(c ^ b[i]) & 0xFF] ^ (c >> 8);
  return c;
}

#if defined(__x86_64__)
// len >= 64 and a multiple of 16; crc: the inverted running value; returns the inverted running value
__attribute__((target("pclmul,sse4.1"))) uint32_t crc32_fold(const uint8_t *buf, size_t len, uint32_t crc) {
  alignas(16) static const uint64_t k1k2[] = {0x0154442bd4, 0x01c6e41596};
  alignas(16) static const uint64_t k3k4[] = {0x01751997d0, 0x00ccaa009e};
  alignas(16) static const uint64_t k5k0[] = {0x0163cd6124, 0x0000000000};
  alignas(16) static const uint64_t poly[] = {0x01db710641, 0x01f7011641};
  __m128i x0, x1, x2, x3, x4, x5, x6, x7, x8, y5, y6, y7, y8;
  x1 = _mm_loadu_si128((const __m128i *)(buf + 0x00));
  x2 = _mm_loadu_si128((const __m128i *)(buf + 0x10));
  x3 = _mm_loadu_si128((const __m128i *)(buf + 0x20));
  x4 = _mm_loadu_si128((const __m128i *)(buf + 0x30));
  x1 = _mm_xor_si128(x1, _mm_cvtsi32_si128((int)crc));
  x0 = _mm_load_si128((const __m128i *)k1k2);
  buf += 64;
  len -= 64;
  while (len >= 64) {  // four 128-bit lanes folded in parallel
    x5 = _mm_clmulepi64_si128(x1, x0, 0x00);
    x6 = _mm_clmulepi64_si128(x2, x0, 0x00);
    x7 = _mm_clmulepi64_si128(x3, x0, 0x00);
    x8 = _mm_clmulepi64_si128(x4, x0, 0x00);
    x1 = _mm_clmulepi64_si128(x1, x0, 0x11);
    x2 = _mm_clmulepi64_si128(x2, x0, 0x11);
    x3 = _mm_clmulepi64_si128(x3, x0, 0x11);
    x4 = _mm_clmulepi64_si128(x4, x0, 0x11);
    y5 = _mm_loadu_si128((const __m128i *)(buf + 0x00));
    y6 = _mm_loadu_si128((const __m128i *)(buf + 0x10));
    y7 = _mm_loadu_si128((const __m128i *)(buf + 0x20));
    y8 = _mm_loadu_si128((const __m128i *)(buf + 0x30));
    x1 = _mm_xor_si128(_mm_xor_si128(x1, x5), y5);
    x2 = _mm_xor_si128(_mm_xor_si128(x2, x6), y6);
    x3 = _mm_xor_si128(_mm_xor_si128(x3, x7), y7);
    x4 = _mm_xor_si128(_mm_xor_si128(x4, x8), y8);
    buf += 64;
    len -= 64;
  }
  x0 = _mm_load_si128((const __m128i *)k3k4);  // the four lanes into one
  x5 = _mm_clmulepi64_si128(x1, x0, 0x00);
  x1 = _mm_clmulepi64_si128(x1, x0, 0x11);
  x1 = _mm_xor_si128(_mm_xor_si128(x1, x2), x5);
  x5 = _mm_clmulepi64_si128(x1, x0, 0x00);
  x1 = _mm_clmulepi64_si128(x1, x0, 0x11);
  x1 = _mm_xor_si128(_mm_xor_si128(x1, x3), x5);
  x5 = _mm_clmulepi64_si128(x1, x0, 0x00);
  x1 = _mm_clmulepi64_si128(x1, x0, 0x11);
  x1 = _mm_xor_si128(_mm_xor_si128(x1, x4), x5);
  while (len >= 16) {  // single 16-byte folds
    x2 = _mm_loadu_si128((const __m128i *)buf);
    x5 = _mm_clmulepi64_si128(x1, x0, 0x00);
    x1 = _mm_clmulepi64_si128(x1, x0, 0x11);
    x1 = _mm_xor_si128(_mm_xor_si128(x1, x2), x5);
    buf += 16;
    len -= 16;
  }
  x2 = _mm_clmulepi64_si128(x1, x0, 0x10);  // 128 -> 64 bits
  x3 = _mm_setr_epi32(~0, 0, ~0, 0);
  x1 = _mm_srli_si128(x1, 8);
  x1 = _mm_xor_si128(x1, x2);
  x0 = _mm_loadl_epi64((const __m128i *)k5k0);
  x2 = _mm_srli_si128(x1, 4);
  x1 = _mm_and_si128(x1, x3);
  x1 = _mm_clmulepi64_si128(x1, x0, 0x00);
  x1 = _mm_xor_si128(x1, x2);
  x0 = _mm_load_si128((const __m128i *)poly);  // Barrett reduction to 32 bits
  x2 = _mm_and_si128(x1, x3);
  x2 = _mm_clmulepi64_si128(x2, x0, 0x10);
  x2 = _mm_and_si128(x2, x3);
  x2 = _mm_clmulepi64_si128(x2, x0, 0x00);
  x1 = _mm_xor_si128(x1, x2);
  return (uint32_t)_mm_extract_epi32(x1, 1);
}
bool has_clmul() { return __builtin_cpu_supports("pclmul") && __builtin_cpu_supports("sse4.1"); }
#else
bool has_clmul() { return false; }
#endif
const bool HAS_CLMUL = has_clmul();

// zlib.crc32(data, value)
uint32_t crc32(const uint8_t *b, size_t n, uint32_t value) {
  uint32_t c = ~value;
#if defined(__x86_64__)
  if (HAS_CLMUL && n >= 64) {
    const size_t k = n & ~(size_t)15;
    c = crc32_fold(b, k, c);
    b += k;
    n -= k;
  }
#endif
  return ~crc32_bytes(b, n, c);
}

// one operation of a payload program: bytes of the payload at `dst` from the row (or the side row) at `src`
enum OpKind : int32_t {
  OP_COPY = 0,     // n bytes row[src:] -> payload[dst:]
  OP_STAMP = 1,    // the int64 ns at row[src] -> int32 sec, uint32 nanosec at payload[dst], [dst + 4] (floor)
  OP_NONZERO = 2,  // payload[dst] = row[src] != 0 (a CDR bool)
  OP_SIDE = 3,     // n bytes side[src:] -> payload[dst:] (the side row: this message's precomputed values)
  OP_EXTRA = 4,    // n bytes extra[src:] -> payload[dst:] (the extra row: this row's precomputed values,
                   // e.g. a continuous joint's angle: numpy's arctan2 is not libm's, bit for bit)
  OP_SESSION = 5,  // the row's session bytes (their length selects the variant) -> payload[dst:]
};
// when a slot has a message at a row
enum When : int32_t { ALWAYS = 0, IF_TARGET = 1, IF_TF = 2 };
constexpr int MSG_HEADER = 31;  // op u8, length u64, channel u16, sequence u32, log time u64, publish time u64
constexpr uint8_t OP_MESSAGE = 0x05;

struct Op {
  int32_t kind, src, dst, n;
};
struct Variant {
  std::vector<uint8_t> tmpl;  // the payload with its constant bytes (encapsulation, lengths, strings)
  std::vector<Op> ops;
};
struct Slot {
  int32_t when = ALWAYS;
  uint16_t channel = 0;
  bool by_session = false;        // variant = the session's length in bytes (teleop_msgs/Input)
  std::vector<Variant> variants;  // one, or one per session length 0 .. SESSION_BYTES
};

// Strict UTF-8 (as Python's bytes.decode("utf-8")): no overlong forms, no surrogates, nothing above U+10FFFF.
bool valid_utf8(const uint8_t *s, size_t n) {
  size_t i = 0;
  while (i < n) {
    const uint8_t c = s[i];
    if (c < 0x80) { ++i; continue; }
    size_t k;
    uint8_t lo = 0x80, hi = 0xBF;  // the allowed range of the second byte
    if (c >= 0xC2 && c <= 0xDF) k = 1;
    else if (c == 0xE0) { k = 2; lo = 0xA0; }
    else if (c >= 0xE1 && c <= 0xEC) k = 2;
    else if (c == 0xED) { k = 2; hi = 0x9F; }
    else if (c >= 0xEE && c <= 0xEF) k = 2;
    else if (c == 0xF0) { k = 3; lo = 0x90; }
    else if (c >= 0xF1 && c <= 0xF3) k = 3;
    else if (c == 0xF4) { k = 3; hi = 0x8F; }
    else return false;
    if (i + k >= n) return false;  // a sequence cut short
    if (s[i + 1] < lo || s[i + 1] > hi) return false;
    for (size_t j = 2; j <= k; ++j)
      if (s[i + j] < 0x80 || s[i + j] > 0xBF) return false;
    i += k + 1;
  }
  return true;
}

using Bytes = nb::ndarray<uint8_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using CBytes = nb::ndarray<const uint8_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;
using Side = nb::ndarray<const double, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using Starts = nb::ndarray<int64_t, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using Seq = nb::ndarray<uint64_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

class FrameEncoder {
 public:
  // row_size: the row dtype's itemsize; stamp/tick/has_target/session: those fields' offsets in the row;
  // session_bytes: the session field's size; tf_every: IF_TF slots have a message where tick % tf_every == 0
  FrameEncoder(int64_t row_size, int64_t stamp_off, int64_t tick_off, int64_t has_target_off, int64_t session_off,
               int64_t session_bytes, int64_t tf_every)
      : row_size_(row_size), stamp_(stamp_off), tick_(tick_off), has_target_(has_target_off), session_(session_off),
        session_bytes_(session_bytes), tf_every_(tf_every) {
    if (row_size <= 0 || tf_every < 1 || session_bytes < 0) throw nb::value_error("FrameEncoder: bad layout");
    for (int64_t o : {stamp_off, tick_off}) check_field(o, 8);
    check_field(has_target_off, 1);
    check_field(session_off, session_bytes);
  }

  // a slot (in frame order); variants: [(template bytes, [(kind, src, dst, n), ...]), ...]
  void add_slot(int32_t when, int32_t channel, bool by_session,
                const std::vector<std::pair<nb::bytes, std::vector<std::vector<int32_t>>>> &variants) {
    if (when < ALWAYS || when > IF_TF) throw nb::value_error("FrameEncoder.add_slot: bad condition");
    if (channel < 0 || channel > 0xFFFF) throw nb::value_error("FrameEncoder.add_slot: bad channel id");
    if (variants.empty() || (by_session && (int64_t)variants.size() != session_bytes_ + 1))
      throw nb::value_error("FrameEncoder.add_slot: one variant, or one per session length 0..session_bytes");
    Slot s;
    s.when = when;
    s.channel = (uint16_t)channel;
    s.by_session = by_session;
    for (size_t v = 0; v < variants.size(); ++v) {
      Variant var;
      const auto &t = variants[v].first;
      var.tmpl.assign((const uint8_t *)t.c_str(), (const uint8_t *)t.c_str() + t.size());
      const int64_t w = (int64_t)var.tmpl.size();
      for (const auto &o : variants[v].second) {
        if (o.size() != 4) throw nb::value_error("FrameEncoder.add_slot: an operation is (kind, src, dst, n)");
        Op op{o[0], o[1], o[2], o[3]};
        int64_t nd = op.n, ns = op.n;  // bytes written at dst, read at src
        switch (op.kind) {
          case OP_COPY: case OP_SIDE: break;
          case OP_STAMP: nd = 8; ns = 8; break;
          case OP_NONZERO: nd = 1; ns = 1; break;
          case OP_EXTRA: break;
          case OP_SESSION:
            if (!by_session || op.n != (int32_t)v) throw nb::value_error("FrameEncoder: a session copy of the wrong length");
            ns = 0;  // read at the encoder's session field
            break;
          default: throw nb::value_error("FrameEncoder.add_slot: unknown operation");
        }
        if (op.n < 0 || op.dst < 0 || op.dst + nd > w || op.src < 0)
          throw nb::value_error("FrameEncoder.add_slot: an operation writes outside its payload");
        if (op.kind == OP_SIDE) side_width_ = std::max<int64_t>(side_width_, op.src + ns);
        else if (op.kind == OP_EXTRA) extra_width_ = std::max<int64_t>(extra_width_, op.src + ns);
        else if (op.kind != OP_SESSION) check_field(op.src, ns);
        var.ops.push_back(op);
      }
      s.variants.push_back(std::move(var));
    }
    if (s.when != IF_TF)
      for (const auto &var : s.variants)
        for (const auto &op : var.ops)
          if (op.kind == OP_SIDE) throw nb::value_error("FrameEncoder: side values exist for IF_TF slots only");
    int64_t wmax = 0;
    for (const auto &var : s.variants) wmax = std::max<int64_t>(wmax, (int64_t)var.tmpl.size());
    frame_max_ += MSG_HEADER + wmax;
    slots_.push_back(std::move(s));
  }

  int64_t frame_max() const { return frame_max_; }
  int64_t nslots() const { return (int64_t)slots_.size(); }
  int64_t side_width() const { return side_width_; }    // bytes of a side row the ops read (at least)
  int64_t extra_width() const { return extra_width_; }  // bytes of an extra row the ops read (at least)

  // True when every row with a target has a session that is valid UTF-8 (else the numpy encoder, which
  // sanitizes it, must write the chunk)
  bool sessions_valid(const CBytes &rows) const {
    const int64_t n = nrows(rows);
    const uint8_t *r = rows.data();
    for (int64_t i = 0; i < n; ++i, r += row_size_)
      if (r[has_target_] && !valid_utf8(r + session_, session_len(r))) return false;
    return true;
  }

  // Rows (their bytes) -> the Message records from out[pos:]; returns the end position. seq: each slot's
  // next sequence number (advanced); starts[i, s] = base + the position of row i's record of slot s, or -1;
  // side: one row per IF_TF message (in row order) of side_width bytes at least; extra: one row per row of
  // extra_width bytes at least (any (0, k) array when extra_width is 0).
  int64_t encode(const CBytes &rows, const Side &side, const Side &extra, Seq seq, Bytes out, int64_t pos,
                 Starts starts, int64_t base) const {
    const int64_t n = nrows(rows);
    const int64_t ns = (int64_t)slots_.size();
    if ((int64_t)seq.shape(0) != ns) throw nb::value_error("FrameEncoder.encode: seq needs one entry per slot");
    if ((int64_t)starts.shape(0) != n || (int64_t)starts.shape(1) != ns)
      throw nb::value_error("FrameEncoder.encode: starts must be (rows, slots)");
    if (pos < 0 || pos + n * frame_max_ > (int64_t)out.shape(0))
      throw nb::value_error("FrameEncoder.encode: out is too small (rows x frame_max after pos)");
    if ((int64_t)side.shape(1) * 8 < side_width_) throw nb::value_error("FrameEncoder.encode: side rows too short");
    if (extra_width_ && ((int64_t)extra.shape(0) != n || (int64_t)extra.shape(1) * 8 < extra_width_))
      throw nb::value_error("FrameEncoder.encode: extra needs one row per row, of extra_width bytes");
    // count the IF_TF rows first: the side array must hold exactly one row for each
    int64_t ntf = 0;
    const uint8_t *r = rows.data();
    for (int64_t i = 0; i < n; ++i) ntf += is_tf(r + i * row_size_);
    if ((int64_t)side.shape(0) != ntf) throw nb::value_error("FrameEncoder.encode: side needs one row per tf tick");

    uint8_t *o = out.data() + pos;
    uint64_t *sq = seq.data();
    int64_t *st = starts.data();
    const double *sd = side.data();
    const int64_t side_stride = (int64_t)side.shape(1) * 8, extra_stride = (int64_t)extra.shape(1) * 8;
    int64_t k_tf = 0;
    for (int64_t i = 0; i < n; ++i) {
      const uint8_t *row = r + i * row_size_;
      const bool tgt = row[has_target_] != 0, tf = is_tf(row);
      const uint8_t *side_row = tf ? (const uint8_t *)sd + k_tf * side_stride : nullptr;
      const uint8_t *extra_row = extra_width_ ? (const uint8_t *)extra.data() + i * extra_stride : nullptr;
      k_tf += tf;
      uint64_t stamp;
      std::memcpy(&stamp, row + stamp_, 8);
      for (int64_t s = 0; s < ns; ++s) {
        const Slot &sl = slots_[s];
        if ((sl.when == IF_TARGET && !tgt) || (sl.when == IF_TF && !tf)) {
          st[i * ns + s] = -1;
          continue;
        }
        const Variant &v = sl.variants[sl.by_session ? session_len(row) : 0];
        const uint64_t w = v.tmpl.size();
        st[i * ns + s] = base + (o - out.data());
        o[0] = OP_MESSAGE;
        put(o + 1, (uint64_t)(MSG_HEADER - 9) + w);
        put(o + 9, sl.channel);
        put(o + 11, (uint32_t)(sq[s]++ & 0xFFFFFFFFu));
        put(o + 15, stamp);
        put(o + 23, stamp);
        uint8_t *p = o + MSG_HEADER;
        std::memcpy(p, v.tmpl.data(), w);
        for (const Op &op : v.ops) {
          switch (op.kind) {
            case OP_COPY: std::memcpy(p + op.dst, row + op.src, (size_t)op.n); break;
            case OP_SIDE: std::memcpy(p + op.dst, side_row + op.src, (size_t)op.n); break;
            case OP_STAMP: {
              int64_t t;
              std::memcpy(&t, row + op.src, 8);
              int64_t sec = t / 1000000000, nsec = t % 1000000000;
              if (nsec < 0) { nsec += 1000000000; sec -= 1; }  // floor, as numpy's divmod
              put(p + op.dst, (uint32_t)(int32_t)sec);       // astype(int32): modulo 2^32
              put(p + op.dst + 4, (uint32_t)nsec);
              break;
            }
            case OP_NONZERO: p[op.dst] = row[op.src] != 0; break;
            case OP_EXTRA: std::memcpy(p + op.dst, extra_row + op.src, (size_t)op.n); break;
            case OP_SESSION: std::memcpy(p + op.dst, row + session_, (size_t)op.n); break;
          }
        }
        o = p + w;
      }
    }
    return o - out.data();
  }

 private:
  template <class T> static void put(uint8_t *d, T v) { std::memcpy(d, &v, sizeof(T)); }  // little-endian hosts
  void check_field(int64_t off, int64_t n) const {
    if (off < 0 || n < 0 || off + n > row_size_) throw nb::value_error("FrameEncoder: a field outside the row");
  }
  int64_t nrows(const CBytes &rows) const {
    if ((int64_t)rows.shape(0) % row_size_) throw nb::value_error("FrameEncoder: rows are not whole rows");
    return (int64_t)rows.shape(0) / row_size_;
  }
  bool is_tf(const uint8_t *row) const {
    int64_t t;
    std::memcpy(&t, row + tick_, 8);
    return t % tf_every_ == 0;
  }
  // numpy's length of an S field: up to its last non-NUL byte
  size_t session_len(const uint8_t *row) const {
    size_t k = (size_t)session_bytes_;
    while (k && row[session_ + k - 1] == 0) --k;
    return k;
  }

  int64_t row_size_, stamp_, tick_, has_target_, session_, session_bytes_, tf_every_;
  int64_t frame_max_ = 0, side_width_ = 0, extra_width_ = 0;
  std::vector<Slot> slots_;
};

}  // namespace

void bind_frames(nb::module_ &m) {
  m.attr("FRAME_OPS") = nb::make_tuple("copy", "stamp", "nonzero", "side", "extra", "session");
  m.attr("FRAME_WHEN") = nb::make_tuple("always", "target", "tf");
  m.def("valid_utf8", [](nb::bytes b) { return valid_utf8((const uint8_t *)b.c_str(), b.size()); });
  m.attr("CRC32_CLMUL") = HAS_CLMUL;
  // crc32(data, value=0): zlib.crc32 of any contiguous buffer (bytes, memoryview, numpy), the GIL released
  m.def("crc32", [](nb::handle data, uint32_t value) {
    Py_buffer view;
    if (PyObject_GetBuffer(data.ptr(), &view, PyBUF_C_CONTIGUOUS) != 0) throw nb::python_error();
    uint32_t out;
    {
      nb::gil_scoped_release release;
      out = crc32((const uint8_t *)view.buf, (size_t)view.len, value);
    }
    PyBuffer_Release(&view);
    return out;
  }, nb::arg("data"), nb::arg("value") = 0);
  nb::class_<FrameEncoder>(m, "FrameEncoder")
      .def(nb::init<int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t>(), nb::arg("row_size"),
           nb::arg("stamp_off"), nb::arg("tick_off"), nb::arg("has_target_off"), nb::arg("session_off"),
           nb::arg("session_bytes"), nb::arg("tf_every"))
      .def("add_slot", &FrameEncoder::add_slot, nb::arg("when"), nb::arg("channel"), nb::arg("by_session"),
           nb::arg("variants"))
      .def_prop_ro("frame_max", &FrameEncoder::frame_max)
      .def_prop_ro("nslots", &FrameEncoder::nslots)
      .def_prop_ro("side_width", &FrameEncoder::side_width)
      .def_prop_ro("extra_width", &FrameEncoder::extra_width)
      .def("sessions_valid", &FrameEncoder::sessions_valid, nb::arg("rows").noconvert())
      .def("encode", &FrameEncoder::encode, nb::arg("rows").noconvert(), nb::arg("side").noconvert(),
           nb::arg("extra").noconvert(),
           nb::arg("seq").noconvert(), nb::arg("out").noconvert(), nb::arg("pos"), nb::arg("starts").noconvert(),
           nb::arg("base"), nb::call_guard<nb::gil_scoped_release>());
}
