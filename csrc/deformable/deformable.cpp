#include "deformable/deformable.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <type_traits>
#include <vector>

#include "common/parallel_for.h"
#include "common/reach.h"
#include "common/simd.h"
#include "common/workspace.h"

namespace sspn {
namespace {

// Source chunks of the backward's scatter: a constant, so the summation order never depends on
// the thread count.
constexpr int64_t kChunks = 4;

struct Dims {
  int64_t B, C, H, W, P, n;
  int k, kk, d;
  explicit Dims(const DeformableConfig& c)
      : B(c.batch), C(c.channels), H(c.height), W(c.width), P(c.height * c.width),
        n(c.batch * c.channels * c.height * c.width), k(c.kernel_size), kk(c.kernel_size * c.kernel_size),
        d(c.dilation) {}
};

// Where window position pos of pixel (r, col) of image b samples: its window offset (in int64;
// contract.max_dilation keeps it within int32 for the other backends) plus the learned offset.
template <typename T>
inline void sample_position(const Dims& D, const T* offset, int64_t b, int64_t r, int64_t col, int pos, T& py, T& px) {
  const int64_t o = (b * 2 * D.kk + 2 * pos) * D.P + r * D.W + col;
  py = static_cast<T>(r + static_cast<int64_t>(pos / D.k - D.k / 2) * D.d) + offset[o];
  px = static_cast<T>(col + static_cast<int64_t>(pos % D.k - D.k / 2) * D.d) + offset[o + D.P];
}

// floor(v) as an integer, for a finite v within int64's range: truncation, one less where that
// rounded up (v negative, not whole).
// The same value as std::floor, in fewer instructions than the sequence a baseline x86-64 build
// emits for std::floor (no SSE4.1 rounding instruction there): ~6% of a small call.
template <typename T>
inline int64_t floor_index(T v) {
  const int64_t t = static_cast<int64_t>(v);
  return static_cast<T>(t) > v ? t - 1 : t;
}

// One window position's samples along one image row, vectorised: per column, whether the
// position is finite (`finite`, W), its fractional parts (ly, lx) and the plane indices of its
// four corners (-1 outside; `corners`, 4 rows of W) into row buffers. Columns [0, W) with W at
// least the vector's lanes: a last block overlapping the previous one covers the rest (it
// writes the same values again). A non-finite position is computed as if it were 0 (no integer
// is made from it) and flagged.
template <int Bytes, typename T>
inline __attribute__((always_inline)) void sample_row_blocks(const T* oy, const T* ox, int64_t W, int64_t H, int64_t ry,
                                                             int64_t wx, T* ly, T* lx, int32_t* corners,
                                                             int32_t* finite) {
  using Traits = Vec<T, Bytes>;
  using V = typename Traits::type;
  using I = typename Traits::mask;  // index lanes as wide as T's
  constexpr int L = Traits::lanes;
  const V lo = V{} + T(-2), hi_y = V{} + static_cast<T>(H + 1), hi_x = V{} + static_cast<T>(W + 1);
  const V row = V{} + static_cast<T>(ry);
  const I iota = Traits::iota();
  using U = typename Vec<std::make_unsigned_t<typename Traits::index>, Bytes>::type;
  const I Wv = I{} + static_cast<typename Traits::index>(W);
  const U Hu = reinterpret_cast<U>(I{} + static_cast<typename Traits::index>(H)), Wu = reinterpret_cast<U>(Wv);
  using I32 = typename Vec<int32_t, 4 * L>::type;  // the table's index type, L lanes
  for (int64_t c = 0; c < W; c += L) {
    const int64_t col = std::min<int64_t>(c, W - L);
    const V colv = __builtin_convertvector(iota + static_cast<typename Traits::index>(col + wx), V);
    V py = row + load<V>(oy + col);
    V px = colv + load<V>(ox + col);
    const I none = I{} - 1, zero = I{};
    const I ok = (py - py) == V{} ? ((px - px) == V{} ? none : zero) : zero;  // NaN and +-Inf give NaN
    py = ok != zero ? py : V{};
    px = ok != zero ? px : V{};
    // A finite position far outside reads nothing; clamped to just outside, its floor always
    // converts to an integer (a value beyond the index type's range would not).
    py = py < lo ? lo : (py > hi_y ? hi_y : py);
    px = px < lo ? lo : (px > hi_x ? hi_x : px);
    // floor: truncation, one less where that rounded up.
    I y0 = __builtin_convertvector(py, I), x0 = __builtin_convertvector(px, I);
    y0 = __builtin_convertvector(y0, V) > py ? y0 - 1 : y0;
    x0 = __builtin_convertvector(x0, V) > px ? x0 - 1 : x0;
    const V fy = __builtin_convertvector(y0, V), fx = __builtin_convertvector(x0, V);
    store(ly + col, py - fy);
    store(lx + col, px - fx);
    // 0 <= i < n as one unsigned comparison (a negative i wraps above n).
    const U y0u = reinterpret_cast<U>(y0), x0u = reinterpret_cast<U>(x0);
    const I i00 = y0 * Wv + x0;
    const I in_x0 = x0u < Wu ? none : zero, in_x1 = x0u + 1 < Wu ? none : zero;
    // Narrowed to int32: the indices of a plane of < 2^31 pixels, whatever T's width.
    const I32 c00 = __builtin_convertvector(y0u < Hu ? (in_x0 != zero ? i00 : none) : none, I32);
    const I32 c01 = __builtin_convertvector(y0u < Hu ? (in_x1 != zero ? i00 + 1 : none) : none, I32);
    const I32 c10 = __builtin_convertvector(y0u + 1 < Hu ? (in_x0 != zero ? i00 + Wv : none) : none, I32);
    const I32 c11 = __builtin_convertvector(y0u + 1 < Hu ? (in_x1 != zero ? i00 + Wv + 1 : none) : none, I32);
    const I32 fin = __builtin_convertvector(ok, I32);
    store(corners + col, c00);
    store(corners + W + col, c01);
    store(corners + 2 * W + col, c10);
    store(corners + 3 * W + col, c11);
    store(finite + col, fin);
  }
}

// The table's entries of rows [begin, end) of the flattened (B*H) row index: per row and window
// position, sample_row_blocks into row buffers, then copied into the entries (the table is
// ordered by pixel, then position, as the steps read it). At most 32-byte vectors: in the
// AVX-512 build GCC 12 computes these selects of comparisons lane by lane (k-mask to vector),
// 1.6x slower than the AVX2 build. A row narrower than a vector takes 16-byte ones, one
// narrower than those the scalar loop, with the same operations per sample.
template <int Bytes, typename T>
inline __attribute__((always_inline)) void table_rows(const Dims& D, const T* offset, const int64_t* wy,
                                                      const int64_t* wx, bool for_backward, T* vals, int32_t* idx,
                                                      char* nan_rows, int64_t begin, int64_t end) {
  constexpr int B = Bytes > 32 ? 32 : Bytes;
  constexpr int L = Vec<T, B>::lanes, L16 = Vec<T, 16>::lanes;
  thread_local std::vector<T> fr;
  thread_local std::vector<int32_t> ir;
  if (fr.size() < static_cast<size_t>(2 * D.W)) fr.resize(2 * D.W);
  if (ir.size() < static_cast<size_t>(5 * D.W)) ir.resize(5 * D.W);
  T *ly = fr.data(), *lx = ly + D.W;
  int32_t *corners = ir.data(), *finite = corners + 4 * D.W;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / D.H, r = row % D.H;
    for (int pos = 0; pos < D.kk; ++pos) {
      const T* oy = offset + (b * 2 * D.kk + 2 * pos) * D.P + r * D.W;
      const T* ox = oy + D.P;
      if (D.W >= L) {
        sample_row_blocks<B>(oy, ox, D.W, D.H, r + wy[pos], wx[pos], ly, lx, corners, finite);
      } else if (D.W >= L16) {
        sample_row_blocks<16>(oy, ox, D.W, D.H, r + wy[pos], wx[pos], ly, lx, corners, finite);
      } else {
        for (int64_t col = 0; col < D.W; ++col) {
          T py = static_cast<T>(r + wy[pos]) + oy[col];
          T px = static_cast<T>(col + wx[pos]) + ox[col];
          finite[col] = std::isfinite(py) && std::isfinite(px);
          if (!finite[col]) py = px = T(0);
          py = std::min(std::max(py, T(-2)), static_cast<T>(D.H + 1));
          px = std::min(std::max(px, T(-2)), static_cast<T>(D.W + 1));
          const int64_t y0 = floor_index(py), x0 = floor_index(px);
          ly[col] = py - static_cast<T>(y0);
          lx[col] = px - static_cast<T>(x0);
          for (int a = 0; a < 2; ++a)
            for (int c = 0; c < 2; ++c) {
              const int64_t yy = y0 + a, xx = x0 + c;
              corners[(a * 2 + c) * D.W + col] =
                  (yy >= 0 && yy < D.H && xx >= 0 && xx < D.W) ? static_cast<int32_t>(yy * D.W + xx) : -1;
            }
        }
      }
      for (int64_t col = 0; col < D.W; ++col) {
        const int64_t e = ((b * D.P) + r * D.W + col) * D.kk + pos;
        int32_t* id = idx + 4 * e;
        if (!finite[col]) {
          nan_rows[row] = 1;  // each row is one thread's
          id[0] = for_backward ? -1 : 0;
          id[1] = id[2] = id[3] = -1;
          if (for_backward) {
            vals[2 * e] = vals[2 * e + 1] = T(0);
          } else {
            T* w = vals + 4 * e;
            w[0] = std::numeric_limits<T>::quiet_NaN();
            w[1] = w[2] = w[3] = T(0);
          }
          continue;
        }
        for (int i = 0; i < 4; ++i) id[i] = corners[i * D.W + col];
        const T y = ly[col], x = lx[col];
        if (for_backward) {
          vals[2 * e] = y;
          vals[2 * e + 1] = x;
        } else {
          T* w = vals + 4 * e;
          w[0] = id[0] >= 0 ? (T(1) - y) * (T(1) - x) : T(0);
          w[1] = id[1] >= 0 ? (T(1) - y) * x : T(0);
          w[2] = id[2] >= 0 ? y * (T(1) - x) : T(0);
          w[3] = id[3] >= 0 ? y * x : T(0);
        }
      }
    }
  }
}

SSPN_ISA_CLONES(build_table,
                (const Dims& D, const float* offset, const int64_t* wy, const int64_t* wx, bool for_backward,
                 float* vals, int32_t* idx, char* nan_rows, int64_t begin, int64_t end),
                (D, offset, wy, wx, for_backward, vals, idx, nan_rows, begin, end), table_rows)
SSPN_ISA_CLONES(build_table,
                (const Dims& D, const double* offset, const int64_t* wy, const int64_t* wx, bool for_backward,
                 double* vals, int32_t* idx, char* nan_rows, int64_t begin, int64_t end),
                (D, offset, wy, wx, for_backward, vals, idx, nan_rows, begin, end), table_rows)

// The sample positions do not change from step to step (the offsets are fixed), so they are
// computed once per call: per (pixel, window position) the four corner indices within the
// plane (-1 outside) and, for the backward, the fractional parts, from which the weights and
// their derivatives follow; for the forward, the four weights themselves (zero at a corner
// outside), computed once rather than once per step.
//
// A sample whose position is NaN or +-Inf (a non-finite offset) is NaN, the contract of
// docs/design.md, "The op". It is checked here, once per sample and call, never in the step
// loops, and no index is ever made from it (converting a NaN to an integer is undefined
// behaviour):
// - the forward's table gives it one corner, pixel 0 of the plane, with weight NaN, so the
//   gather computes NaN * plane[0] = NaN with no branch of its own;
// - the backward's table (for_backward) gives it no corner and zero fractions, so the hot loops
//   see a sample that reads nothing (no gradient to the state or the offset, as the reference),
//   and mark_nan_affinity_grads then sets its affinity gradient to NaN (its value is NaN
//   whatever the affinity), once, after the steps.
template <typename T>
struct SampleTable {
  int32_t* idx;  // (B*P*kk, 4)
  T* frac;       // (B*P*kk, 2): ly, lx; the backward's table only
  T* wt;         // (B*P*kk, 4): the corners' weights; the forward's table only
  std::unique_ptr<Workspace> mem;
  std::vector<char> nan_rows;  // per (b, row): whether a sample of that row is NaN

  SampleTable(const Dims& D, const T* offset, int num_threads, bool for_backward) : nan_rows(D.B * D.H, 0) {
    const int64_t count = D.B * D.P * D.kk;
    const int per_entry = for_backward ? 2 : 4;
    mem = std::make_unique<Workspace>(count * (4 * sizeof(int32_t) + per_entry * sizeof(T)) + 64);
    T* vals = static_cast<T*>(mem->data());
    frac = for_backward ? vals : nullptr;
    wt = for_backward ? nullptr : vals;
    idx = reinterpret_cast<int32_t*>(vals + per_entry * count);
    // The window offsets once per call, not per sample: pos / k and pos % k are divisions by a
    // runtime k, which cost more than the rest of an entry on a small image.
    std::vector<int64_t> wy(D.kk), wx(D.kk);
    for (int pos = 0; pos < D.kk; ++pos) {
      wy[pos] = static_cast<int64_t>(pos / D.k - D.k / 2) * D.d;
      wx[pos] = static_cast<int64_t>(pos % D.k - D.k / 2) * D.d;
    }
    parallel_for(D.B * D.H, num_threads, [&](int64_t begin, int64_t end) {
      build_table(D, offset, wy.data(), wx.data(), for_backward, vals, idx, nan_rows.data(), begin, end);
    });
  }

  // grad_affinity (B,kk,H,W) = NaN at every NaN sample: a pass over the rows that have one.
  void mark_nan_affinity_grads(const Dims& D, const T* offset, T* grad_affinity) const {
    for (int64_t row = 0; row < D.B * D.H; ++row) {
      if (!nan_rows[row]) continue;
      const int64_t b = row / D.H, r = row % D.H;
      for (int64_t col = 0; col < D.W; ++col)
        for (int pos = 0; pos < D.kk; ++pos) {
          T py, px;
          sample_position(D, offset, b, r, col, pos, py, px);
          if (!(std::isfinite(py) && std::isfinite(px)))
            grad_affinity[(b * D.kk + pos) * D.P + r * D.W + col] = std::numeric_limits<T>::quiet_NaN();
        }
    }
  }

  // Weights of the four corners of sample e of the backward's table (zero where the corner is
  // outside), by the same expressions as the forward's table's.
  void weights(int64_t e, T w[4]) const {
    const T ly = frac[2 * e], lx = frac[2 * e + 1];
    const int32_t* id = idx + 4 * e;
    w[0] = id[0] >= 0 ? (T(1) - ly) * (T(1) - lx) : T(0);
    w[1] = id[1] >= 0 ? (T(1) - ly) * lx : T(0);
    w[2] = id[2] >= 0 ? ly * (T(1) - lx) : T(0);
    w[3] = id[3] >= 0 ? ly * lx : T(0);
  }
};

template <typename T>
inline T gather4(const T* plane, const int32_t* id, const T w[4]) {
  T v = 0;
  for (int i = 0; i < 4; ++i)
    if (id[i] >= 0) v += w[i] * plane[id[i]];
  return v;
}

// y = step(S): rows [begin, end) of the flattened (B*H) row index.
template <typename T>
void step_rows(const Dims& D, const SampleTable<T>& tab, const T* aff, const T* S, T* y, int64_t begin, int64_t end) {
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / D.H, r = row % D.H;
    for (int64_t col = 0; col < D.W; ++col) {
      const int64_t pix = r * D.W + col;
      for (int64_t ch = 0; ch < D.C; ++ch) {
        const T* plane = S + (b * D.C + ch) * D.P;
        T acc = 0;
        for (int pos = 0; pos < D.kk; ++pos) {
          const int64_t e = (b * D.P + pix) * D.kk + pos;
          acc += aff[(b * D.kk + pos) * D.P + pix] * gather4(plane, tab.idx + 4 * e, tab.wt + 4 * e);
        }
        y[(b * D.C + ch) * D.P + pix] = acc;
      }
    }
  }
}

template <typename T>
void blend(const Dims& D, const T* v, const T* sparse, const T* sw, T* out, int num_threads) {
  parallel_for(D.B * D.C, num_threads, [&](int64_t begin, int64_t end) {
    for (int64_t bc = begin; bc < end; ++bc) {
      const int64_t b = bc / D.C;
      for (int64_t p = 0; p < D.P; ++p) {
        const T w = sw[b * D.P + p];
        out[bc * D.P + p] = w * sparse[bc * D.P + p] + (T(1) - w) * v[bc * D.P + p];
      }
    }
  });
}

}  // namespace

std::string validate(const DeformableConfig& cfg) {
  if (cfg.batch < 0 || cfg.channels < 0 || cfg.height < 0 || cfg.width < 0) return "shape must be non-negative";
  if (cfg.kernel_size < 1 || cfg.kernel_size % 2 == 0)
    return "kernel_size must be a positive odd number, got " + std::to_string(cfg.kernel_size);
  if (cfg.dilation < 1) return "dilation must be >= 1, got " + std::to_string(cfg.dilation);
  if (cfg.iterations < 0) return "iterations must be >= 0, got " + std::to_string(cfg.iterations);
  return validate_reach(cfg.kernel_size, cfg.dilation, cfg.height, cfg.width);
}

template <typename T>
void deformable_forward(const DeformableConfig& cfg, const DeformableForward<T>& buf, int num_threads) {
  const Dims D(cfg);
  const int T_ = cfg.iterations;
  if (D.n == 0) return;
  if (T_ == 0) {
    std::memcpy(buf.out, buf.x, sizeof(T) * D.n);
    return;
  }
  // Without saved states, S_t and y_t live in scratch; the blended output of an after-blend
  // step needs its own buffer either way. One plane copy per step keeps the bookkeeping plain.
  Workspace scratch(sizeof(T) * 3 * D.n);
  T* bufS = static_cast<T*>(scratch.data());
  T* bufY = bufS + D.n;
  T* bufP = bufY + D.n;
  const bool before = cfg.has_sparse && cfg.inject_before, after = cfg.has_sparse && !cfg.inject_before;
  const SampleTable<T> tab(D, buf.offset, num_threads, false);
  const T* prev = buf.x;  // what step t reads before its own blend: x, or step t-1's output
  for (int t = 0; t < T_; ++t) {
    T* S = buf.states ? buf.states + t * D.n : bufS;
    T* y = buf.states ? buf.states + (T_ + t) * D.n : bufY;
    if (before) blend(D, prev, buf.sparse, buf.sparse_weight, S, num_threads);
    else std::memcpy(S, prev, sizeof(T) * D.n);
    parallel_for(D.B * D.H, num_threads, [&](int64_t b, int64_t e) { step_rows(D, tab, buf.affinity, S, y, b, e); });
    if (after) {
      blend(D, y, buf.sparse, buf.sparse_weight, bufP, num_threads);
      prev = bufP;
    } else {
      prev = y;
    }
  }
  std::memcpy(buf.out, prev, sizeof(T) * D.n);
}

template <typename T>
void deformable_backward(const DeformableConfig& cfg, const DeformableBackward<T>& buf, int num_threads) {
  const Dims D(cfg);
  const int T_ = cfg.iterations;
  const int64_t na = D.B * D.kk * D.P, no = 2 * na;
  std::fill(buf.grad_affinity, buf.grad_affinity + na, T(0));
  std::fill(buf.grad_offset, buf.grad_offset + no, T(0));
  if (cfg.has_sparse) {
    std::fill(buf.grad_sparse, buf.grad_sparse + D.n, T(0));
    std::fill(buf.grad_sparse_weight, buf.grad_sparse_weight + D.B * D.P, T(0));
  }
  if (D.n == 0) return;
  if (T_ == 0) {
    std::memcpy(buf.grad_x, buf.grad_out, sizeof(T) * D.n);
    return;
  }
  Workspace scratch(sizeof(T) * (2 + kChunks) * D.n);
  T* g = static_cast<T*>(scratch.data());  // dL/d(output of step t, blended when inject=after)
  T* gS = g + D.n;                         // dL/dS_t
  T* part = gS + D.n;                      // kChunks partial scatters per plane
  std::memcpy(g, buf.grad_out, sizeof(T) * D.n);
  const T* sw = buf.sparse_weight;
  const SampleTable<T> tab(D, buf.offset, num_threads, true);
  for (int t = T_ - 1; t >= 0; --t) {
    const T* S = buf.states + t * D.n;
    const T* y = buf.states + (T_ + t) * D.n;
    // h = dL/dy_t: through the after-blend when there is one (its weight gradient first, from
    // the gradient before the blend).
    if (cfg.has_sparse && !cfg.inject_before) {
      parallel_for(D.B, num_threads, [&](int64_t begin, int64_t end) {
        for (int64_t b = begin; b < end; ++b)
          for (int64_t p = 0; p < D.P; ++p)
            for (int64_t ch = 0; ch < D.C; ++ch) {
              const int64_t i = (b * D.C + ch) * D.P + p;
              buf.grad_sparse_weight[b * D.P + p] += (buf.sparse[i] - y[i]) * g[i];
            }
      });
      parallel_for(D.B * D.C, num_threads, [&](int64_t begin, int64_t end) {
        for (int64_t bc = begin; bc < end; ++bc) {
          const int64_t b = bc / D.C;
          for (int64_t p = 0; p < D.P; ++p) {
            const int64_t i = bc * D.P + p;
            const T w = sw[b * D.P + p];
            buf.grad_sparse[i] += w * g[i];
            g[i] = (T(1) - w) * g[i];
          }
        }
      });
    }
    const T* h = g;
    // Own-pixel gradients: affinity and offset.
    parallel_for(D.B * D.H, num_threads, [&](int64_t begin, int64_t end) {
      for (int64_t row = begin; row < end; ++row) {
        const int64_t b = row / D.H, r = row % D.H;
        for (int64_t col = 0; col < D.W; ++col) {
          const int64_t pix = r * D.W + col;
          for (int pos = 0; pos < D.kk; ++pos) {
            const int64_t e = (b * D.P + pix) * D.kk + pos;
            const int32_t* id = tab.idx + 4 * e;
            const T ly = tab.frac[2 * e], lx = tab.frac[2 * e + 1];
            T w[4];
            tab.weights(e, w);
            // d(weight)/dy and d(weight)/dx of the corners (00, 01, 10, 11), zero outside.
            // clang-format off: one row of corners (00, 01 / 10, 11) per line
            const T dwy[4] = {id[0] >= 0 ? lx - T(1) : T(0), id[1] >= 0 ? -lx : T(0),
                              id[2] >= 0 ? T(1) - lx : T(0), id[3] >= 0 ? lx : T(0)};
            const T dwx[4] = {id[0] >= 0 ? ly - T(1) : T(0), id[1] >= 0 ? T(1) - ly : T(0),
                              id[2] >= 0 ? -ly : T(0), id[3] >= 0 ? ly : T(0)};
            // clang-format on
            const T a = buf.affinity[(b * D.kk + pos) * D.P + pix];
            T ga = 0, gy = 0, gx = 0;
            for (int64_t ch = 0; ch < D.C; ++ch) {
              const T* plane = S + (b * D.C + ch) * D.P;
              const T hv = h[(b * D.C + ch) * D.P + pix];
              T v = 0, vy = 0, vx = 0;
              for (int i = 0; i < 4; ++i)
                if (id[i] >= 0) {
                  const T c = plane[id[i]];
                  v += w[i] * c;
                  vy += dwy[i] * c;
                  vx += dwx[i] * c;
                }
              ga += hv * v;
              gy += hv * a * vy;
              gx += hv * a * vx;
            }
            buf.grad_affinity[(b * D.kk + pos) * D.P + pix] += ga;
            buf.grad_offset[(b * 2 * D.kk + 2 * pos) * D.P + pix] += gy;
            buf.grad_offset[(b * 2 * D.kk + 2 * pos + 1) * D.P + pix] += gx;
          }
        }
      }
    });
    // dL/dS_t: scatter to the bilinear corners. Sources are split into a fixed number of row
    // chunks per plane, each scattering into a private buffer, and the buffers are summed in
    // chunk order: parallel, and independent of the thread count.
    parallel_for(D.B * D.C * kChunks, num_threads, [&](int64_t begin, int64_t end) {
      for (int64_t item = begin; item < end; ++item) {
        const int64_t bc = item / kChunks, chunk = item % kChunks;
        const int64_t b = bc / D.C;
        T* dst = part + item * D.P;
        std::fill(dst, dst + D.P, T(0));
        const int64_t rows = (D.H + kChunks - 1) / kChunks;
        const int64_t r0 = chunk * rows, r1 = std::min<int64_t>(D.H, r0 + rows);
        for (int64_t r = r0; r < r1; ++r)
          for (int64_t col = 0; col < D.W; ++col) {
            const T hv = h[bc * D.P + r * D.W + col];
            if (hv == T(0)) continue;
            for (int pos = 0; pos < D.kk; ++pos) {
              const int64_t e = (b * D.P + r * D.W + col) * D.kk + pos;
              T w[4];
              tab.weights(e, w);
              const T a = buf.affinity[(b * D.kk + pos) * D.P + r * D.W + col] * hv;
              const int32_t* id = tab.idx + 4 * e;
              for (int i = 0; i < 4; ++i)
                if (id[i] >= 0) dst[id[i]] += a * w[i];
            }
          }
      }
    });
    parallel_for(D.B * D.C, num_threads, [&](int64_t begin, int64_t end) {
      for (int64_t bc = begin; bc < end; ++bc) {
        T* out = gS + bc * D.P;
        const T* src = part + bc * kChunks * D.P;
        for (int64_t p = 0; p < D.P; ++p) {
          T v = src[p];
          for (int c = 1; c < kChunks; ++c) v += src[c * D.P + p];
          out[p] = v;
        }
      }
    });
    // Through S_t = blend(x_t) (inject=before) or S_t = x_t; x_t is y_{t-1} (blended after, if
    // inject=after) or x for t = 0.
    const T* xt = t == 0 ? buf.x : buf.states + (T_ + t - 1) * D.n;  // y_{t-1}, unblended
    T* next = t == 0 ? buf.grad_x : g;
    parallel_for(D.B * D.C, num_threads, [&](int64_t begin, int64_t end) {
      for (int64_t bc = begin; bc < end; ++bc) {
        const int64_t b = bc / D.C;
        for (int64_t p = 0; p < D.P; ++p) {
          const int64_t i = bc * D.P + p;
          if (cfg.has_sparse && cfg.inject_before) {
            const T w = sw[b * D.P + p];
            buf.grad_sparse[i] += w * gS[i];
            next[i] = (T(1) - w) * gS[i];
          } else {
            next[i] = gS[i];
          }
        }
      }
    });
    if (cfg.has_sparse && cfg.inject_before) {
      parallel_for(D.B, num_threads, [&](int64_t begin, int64_t end) {
        for (int64_t b = begin; b < end; ++b)
          for (int64_t p = 0; p < D.P; ++p)
            for (int64_t ch = 0; ch < D.C; ++ch) {
              const int64_t i = (b * D.C + ch) * D.P + p;
              buf.grad_sparse_weight[b * D.P + p] += (buf.sparse[i] - xt[i]) * gS[i];
            }
      });
    }
  }
  tab.mark_nan_affinity_grads(D, buf.offset, buf.grad_affinity);
}

template void deformable_forward<float>(const DeformableConfig&, const DeformableForward<float>&, int);
template void deformable_forward<double>(const DeformableConfig&, const DeformableForward<double>&, int);
template void deformable_backward<float>(const DeformableConfig&, const DeformableBackward<float>&, int);
template void deformable_backward<double>(const DeformableConfig&, const DeformableBackward<double>&, int);

}  // namespace sspn
