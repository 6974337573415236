// Backward of dilated propagation, in the notation of forward.cpp (docs/design.md, "The op").
// Like the forward, every pass is a loop over image rows (b, r), a row of output written by one
// thread only, in a fixed order, so results are bit-identical for any thread count. The backward
// is in gather form: pixel j collects from the pixels i that read it, instead of i scattering
// into j, so it needs no atomics.
#include "propagate/propagate.h"

#include <algorithm>
#include <cstring>
#include <memory>
#include <vector>

#include "common/parallel_for.h"
#include "common/reach.h"
#include "common/simd.h"
#include "common/workspace.h"
#include "propagate/geometry.h"
#include "propagate/interior.h"
#include "propagate/schedule.h"
#include "propagate/scratch.h"

namespace sspn {
namespace {

// The source indices i in [0, N) whose neighbour at offset `off` is j: i + off == j with zero
// padding; clamp(i + off) == j with replicate padding, where border pixels are read by a range
// of sources. Returns an empty range (lo > hi) when there is none.
inline void sources_of(int64_t j, int off, int64_t N, bool zeros, int64_t& lo, int64_t& hi) {
  lo = hi = j - off;
  if (!zeros) {
    if (j == 0) lo = 0;
    if (j == N - 1) hi = N - 1;
  }
  lo = std::max<int64_t>(lo, 0);
  hi = std::min<int64_t>(hi, N - 1);
}

// The weights of row r: w_n = a_n * q(nb_n) for every neighbour into wn (NB rows of W), and
// w_c into wc. Iteration-independent, so the backward's final pass computes them once per row.
template <typename T>
inline __attribute__((always_inline)) void weights_row(const Geometry& g, const T* aff, const T* conf, int64_t r, T* wn,
                                                       T* wc) {
  const int64_t W = g.W, P = g.P, H = g.H;
  std::fill(wc, wc + W, T(0));
  for (int n = 0; n < g.neighbours; ++n) {
    const T* a = aff + g.channel[n] * P + r * W;
    T* w = wn + n * W;
    const int64_t rr = r + g.dy[n];
    const int dx = g.dx[n];
    if ((rr < 0 || rr >= H) && g.zeros) {
      for (int64_t col = 0; col < W; ++col) w[col] = conf ? T(0) : a[col];
    } else {
      const T* q = conf ? conf + clamp_index(rr, H) * W : nullptr;
      int64_t lo, hi;
      inside_columns(W, dx, lo, hi);
      if (q) {
        for (int64_t col = lo; col < hi; ++col) w[col] = a[col] * q[col + dx];
      } else {
        std::copy(a + lo, a + hi, w + lo);
      }
      for (int64_t col = 0; col < lo; ++col)
        w[col] = g.zeros ? (q ? T(0) : a[col]) : a[col] * (q ? q[clamp_index(col + dx, W)] : T(1));
      for (int64_t col = hi; col < W; ++col)
        w[col] = g.zeros ? (q ? T(0) : a[col]) : a[col] * (q ? q[clamp_index(col + dx, W)] : T(1));
    }
    for (int64_t col = 0; col < W; ++col) wc[col] += w[col];
  }
  if (g.derived_centre) {
    for (int64_t col = 0; col < W; ++col) wc[col] = T(1) - wc[col];
  } else {
    const T* ac = aff + g.centre_channel * P + r * W;
    std::copy(ac, ac + W, wc);
  }
}

// dst = q * gs + [current] wc * ((1 - w) * gi or gi): the last stage of a gather row.
template <bool kConf, bool kCurrent, bool kBlend, typename T>
inline __attribute__((always_inline)) void finish_gather(int64_t W, const T* gs, const T* gi, const T* q, const T* wc,
                                                         const T* w, T* dst) {
  for (int64_t col = 0; col < W; ++col) {
    T v = kConf ? q[col] * gs[col] : gs[col];
    if (kCurrent) v += wc[col] * (kBlend ? (T(1) - w[col]) * gi[col] : gi[col]);
    dst[col] = v;
  }
}

// Backward sweep of step t at row r: dL/dS_t row r from the rows of dL/dS_{t+1} in `gin`,
//   dL/dS_t(j) = q(j) * sum_n sum_{i reads j via n} a_n(i) h(i) + [current] w_c(j) h(j),
// h = (1-sw) dL/dS_{t+1} when step t blends. Only this chain runs in the sweep; what the
// gradients of the weights need is summed afterwards in one pass (accumulate_rows).
template <int Bytes, typename T>
inline __attribute__((always_inline)) void backward_gather_row(const Geometry& g, const BackwardBuffers<T>& buf,
                                                               const T* wc_plane, int64_t b, int64_t r,
                                                               const RowSource<T>& gin, T* gout, int64_t out_stride,
                                                               bool blend) {
  const int64_t W = g.W, C = g.C, P = g.P, H = g.H;
  const int NB = g.neighbours;
  std::vector<T>& tmp = scratch<T, kBackwardRow>(static_cast<size_t>(W * C));
  T* gsum = tmp.data();  // C*W
  const T* wc = wc_plane + b * P + r * W;
  const T* aff = buf.affinity + b * g.K * P;
  const T* conf = buf.confidence ? buf.confidence + b * P : nullptr;
  const T* sw = g.sparse ? buf.sparse_weight + b * P : nullptr;
  // Gather part: dL/dS_t(j) = q(j) * sum_n sum_{i reads j via n} a_n(i) h(i) + [current] w_c h.
  std::fill(gsum, gsum + C * W, T(0));
  if (g.zeros) {
    // One source pixel i = j - off_n per neighbour. h at the source rows is (1-sw)*g when the
    // step blends: computed once per distinct source row, not once per neighbour.
    const int k = g.kernel_size;
    std::vector<T>& hb = scratch<T, kGatherRows>(static_cast<size_t>(k * C * W));
    int64_t src_row[kMaxKernel];
    for (int u = 0; u < k; ++u) {
      const int64_t ri = r - (u - k / 2) * static_cast<int64_t>(g.dilation);
      src_row[u] = ri;
      if (!blend || ri < 0 || ri >= H) continue;
      const T* w = sw + ri * W;
      for (int64_t ch = 0; ch < C; ++ch) {
        const T* gi = gin.row(ch, ri);
        T* dst = hb.data() + (u * C + ch) * W;
        for (int64_t col = 0; col < W; ++col) dst[col] = (T(1) - w[col]) * gi[col];
      }
    }
    const T* ap[kMaxNb];
    const T* hp[kMaxNb];
    int64_t ri_of[kMaxNb];
    int u_of[kMaxNb];
    int dx_of[kMaxNb];
    int nb = 0;
    int64_t c_lo = 0, c_hi = W;
    for (int n = 0; n < NB; ++n) {
      const int u = g.dy[n] / g.dilation + k / 2;
      const int64_t ri = src_row[u];
      if (ri < 0 || ri >= H) continue;
      const int dx = g.dx[n];
      c_lo = std::max<int64_t>(c_lo, dx);
      c_hi = std::min<int64_t>(c_hi, W + dx);
      ap[nb] = aff + g.channel[n] * P + ri * W - dx;
      ri_of[nb] = ri;
      u_of[nb] = u;
      dx_of[nb] = dx;
      ++nb;
    }
    c_lo = std::min<int64_t>(c_lo, W);
    c_hi = std::max<int64_t>(c_hi, c_lo);
    for (int64_t ch = 0; ch < C; ++ch) {
      for (int i = 0; i < nb; ++i)
        hp[i] = (blend ? hb.data() + (u_of[i] * C + ch) * W : gin.row(ch, ri_of[i])) - dx_of[i];
      T* out = gsum + ch * W;
      // out += sum_n a[n] * h[n] over the columns where every source is inside.
      interior_impl<Bytes, T, true, true, false>(nb, ap, hp, nullptr, c_lo, c_hi, out, nullptr);
      auto edge = [&](int64_t col) {
        for (int i = 0; i < nb; ++i) {
          const int64_t ci = col - dx_of[i];
          if (ci >= 0 && ci < W) out[col] += ap[i][col] * hp[i][col];
        }
      };
      for (int64_t col = 0; col < c_lo; ++col) edge(col);
      for (int64_t col = c_hi; col < W; ++col) edge(col);
    }
  } else {
    for (int n = 0; n < NB; ++n) {
      int64_t r_lo, r_hi;
      sources_of(r, g.dy[n], H, g.zeros, r_lo, r_hi);
      const int dx = g.dx[n];
      const T* an = aff + g.channel[n] * P;
      // Columns with exactly one source column ci = col - dx (all with zero padding; all but
      // the two border columns with replicate padding).
      const int64_t c_lo = std::max<int64_t>(std::max<int64_t>(0, dx), g.zeros ? 0 : 1);
      const int64_t c_hi = std::min<int64_t>(std::min<int64_t>(W, W + dx), g.zeros ? W : W - 1);
      for (int64_t ri = r_lo; ri <= r_hi; ++ri) {
        const T* a_row = an + ri * W;
        const T* w_row = blend ? sw + ri * W : nullptr;
        for (int64_t ch = 0; ch < C; ++ch) {
          const T* g_row = gin.row(ch, ri);
          T* out = gsum + ch * W;
          if (w_row) {
            for (int64_t col = c_lo; col < c_hi; ++col) {
              const int64_t ci = col - dx;
              out[col] += a_row[ci] * (T(1) - w_row[ci]) * g_row[ci];
            }
          } else {
            for (int64_t col = c_lo; col < c_hi; ++col) out[col] += a_row[col - dx] * g_row[col - dx];
          }
          if (!g.zeros) {
            // Border columns are read by a range of sources with replicate padding.
            auto border = [&](int64_t col) {
              int64_t lo, hi;
              sources_of(col, dx, W, false, lo, hi);
              T acc_b = 0;
              for (int64_t ci = lo; ci <= hi; ++ci)
                acc_b += a_row[ci] * (w_row ? (T(1) - w_row[ci]) : T(1)) * g_row[ci];
              out[col] += acc_b;
            };
            border(0);
            if (W > 1) border(W - 1);
          }
        }
      }
    }
  }
  const T* q = conf ? conf + r * W : nullptr;
  const T* w = blend ? sw + r * W : nullptr;
  for (int64_t ch = 0; ch < C; ++ch) {
    const T* gs = gsum + ch * W;
    const T* gi = gin.row(ch, r);
    T* dst = gout + ch * out_stride;
    // One loop per case, so that each vectorises (a test inside the loop kept it scalar).
    if (q && g.current && w) finish_gather<true, true, true>(W, gs, gi, q, wc, w, dst);
    else if (q && g.current) finish_gather<true, true, false>(W, gs, gi, q, wc, w, dst);
    else if (q) finish_gather<true, false, false>(W, gs, gi, q, wc, w, dst);
    else if (g.current && w) finish_gather<false, true, true>(W, gs, gi, q, wc, w, dst);
    else if (g.current) finish_gather<false, true, false>(W, gs, gi, q, wc, w, dst);
    else finish_gather<false, false, false>(W, gs, gi, q, wc, w, dst);
  }
}

// The final pass of the backward, for rows [begin, end): with dL/dS_{t+1} of every step at
// hand (gS(t+1)), sums over steps, per pixel i,
//   G_n(i) = sum_t sum_ch h_t(i) S_t(nb_n(i)),   G_c(i) = sum_t sum_ch h_t(i) Y_t(i),
// and grad_sparse, grad_sparse_weight (recomputing x'_t from S_t), the initial-centre and
// pre-blend terms of grad_x; then writes grad_affinity and, for grad_confidence, E_n.
constexpr int kMaxBlockChannels = 4;

template <typename T>
struct BlockArgs {
  const Geometry& g;
  const PropagateConfig& cfg;
  const BackwardBuffers<T>& buf;
  const T* const* gS;
  int64_t b, r;
  int nb;
  const int* act_n;       // neighbour index of each usable neighbour
  const int64_t* soff;    // offset of its row (clamped) plus dx within a plane
  const T* wn;            // NB rows of w_n
  const T* wc;            // w_c row
  T *G, *gsr, *gw, *gx0;  // scratch rows the block results go to
};

constexpr int64_t kAhead = 64;  // elements a prefetch runs ahead (4 cache lines of floats)

// Sums over all steps for columns [c0, c1) in blocks of one vector; returns the first column
// it did not do (the tail is left to the generic path). The blocks store, never add, so the
// last one may end at c1 and overlap the one before: at small widths that replaces a scalar
// tail as long as the rest of the row.
// kNb > 0: exactly kNb usable neighbours, known at compile time, so that a block's sums can
// stay in registers (the 3x3 window's 8: with a run-time count they lived on the stack).
template <int Bytes, int kNb, typename T>
inline __attribute__((always_inline)) int64_t accumulate_blocks(const BlockArgs<T>& A, int64_t c0, int64_t c1) {
  using V = typename Vec<T, Bytes>::type;
  constexpr int L = Vec<T, Bytes>::lanes;
  const Geometry& g = A.g;
  const int64_t W = g.W, C = g.C, P = g.P, n_all = g.B * C * P;
  const int NB = g.neighbours, T_ = g.iterations;
  const int nb = kNb ? kNb : A.nb;
  const int64_t row0 = A.b * C * P + A.r * W;  // offset of (b, ch=0, r, 0)
  const T* swb = g.sparse ? A.buf.sparse_weight + A.b * P + A.r * W : nullptr;
  auto block = [&](int64_t col) __attribute__((always_inline)) {
    V Gv[kNb ? kNb : kMaxNb], wv[kNb ? kNb : kMaxNb];
    for (int i = 0; i < nb; ++i) {
      Gv[i] = V{};
      wv[i] = load<V>(A.wn + A.act_n[i] * W + col);
    }
    V Gc = {}, gw = {}, gs[kMaxBlockChannels] = {}, g0[kMaxBlockChannels] = {};
    const V wc = load<V>(A.wc + col);
    const V sw = swb ? load<V>(swb + col) : V{};
    const V one = V{} + T(1);
    const int64_t lead = nb > 0 ? A.soff[nb - 1] : 0;  // the last neighbour's row is the lowest
    for (int t = 0; t < T_; ++t) {
      const bool blend = g.blends(t, A.cfg.inject);
      const T* St = A.buf.states + t * n_all;
      for (int64_t ch = 0; ch < C; ++ch) {
        const int64_t o = row0 + ch * P + col;
        // Ahead of the block along the row: dL/dS_{t+1} and the state's leading row are the
        // streams this row reads first (the others were read by earlier rows); with ~20 of them
        // the hardware prefetcher fell behind (-10% of the backward at 960x640, 2-core EPYC).
        __builtin_prefetch(A.gS[t + 1] + o + kAhead);
        __builtin_prefetch(St + A.b * C * P + ch * P + lead + col + kAhead);
        const V gv = load<V>(A.gS[t + 1] + o);
        const V h = blend ? (one - sw) * gv : gv;
        const T* Sp = St + A.b * C * P + ch * P;
        const V y = g.current ? load<V>(St + o) : load<V>(A.buf.x + o);
        V xp = wc * y;
        for (int i = 0; i < nb; ++i) {
          const V sv = load<V>(Sp + A.soff[i] + col);
          Gv[i] += h * sv;
          xp += wv[i] * sv;
        }
        Gc += h * y;
        if (blend) {
          gs[ch] += sw * gv;
          gw += (load<V>(A.buf.sparse + o) - xp) * gv;
        }
        if (!g.current) g0[ch] += wc * h;
      }
    }
    for (int i = 0; i < nb; ++i) store(A.G + A.act_n[i] * W + col, Gv[i]);
    store(A.G + NB * W + col, Gc);
    store(A.gw + col, gw);
    for (int64_t ch = 0; ch < C; ++ch) {
      store(A.gsr + ch * W + col, gs[ch]);
      store(A.gx0 + ch * W + col, g0[ch]);
    }
  };
  int64_t col = c0;
  for (; col + L <= c1; col += L) block(col);
  if (col < c1 && c1 - c0 >= L) {
    block(c1 - L);
    col = c1;
  }
  return col;
}

template <int Bytes, typename T>
inline __attribute__((always_inline)) void accumulate_rows(const Geometry& g, const PropagateConfig& cfg,
                                                           const BackwardBuffers<T>& buf, const T* const* gS, T* E,
                                                           int64_t begin, int64_t end) {
  const int64_t W = g.W, C = g.C, P = g.P, H = g.H, n_all = g.B * C * P;
  const int NB = g.neighbours;
  const int T_ = g.iterations;
  std::vector<T>& tmp = scratch<T, kRow>(static_cast<size_t>(W * (2 * NB + 6 + 2 * C)));
  T* wn = tmp.data();        // NB*W
  T* G = wn + NB * W;        // (NB+1)*W, last row = centre
  T* wc = G + (NB + 1) * W;  // W
  T* h = wc + W;             // W
  T* xp = h + W;             // W
  T* v = xp + W;             // W
  T* gx0 = v + W;            // C*W
  T* gw = gx0 + C * W;       // W  grad_sparse_weight row
  T* gsr = gw + W;           // C*W grad_sparse row
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / H, r = row % H;
    const T* aff = buf.affinity + b * g.K * P;
    const T* conf = buf.confidence ? buf.confidence + b * P : nullptr;
    const T* swb = g.sparse ? buf.sparse_weight + b * P + r * W : nullptr;
    weights_row(g, aff, conf, r, wn, wc);
    std::fill(G, G + (NB + 1) * W, T(0));
    std::fill(gx0, gx0 + C * W, T(0));
    std::fill(gw, gw + W, T(0));
    std::fill(gsr, gsr + C * W, T(0));
    // Columns [cb, ce), one step and channel at a time through rows of scratch: used for the
    // edge columns, where neighbours fall outside, and for whatever the block path leaves.
    auto generic = [&](int64_t cb, int64_t ce) {
      if (cb >= ce) return;
      for (int t = 0; t < T_; ++t) {
        const bool blend = g.blends(t, cfg.inject);
        const T* S = buf.states + t * n_all + b * C * P;
        for (int64_t ch = 0; ch < C; ++ch) {
          const int64_t o = (b * C + ch) * P + r * W;
          const T* gi = gS[t + 1] + o;
          for (int64_t col = cb; col < ce; ++col) h[col] = blend ? (T(1) - swb[col]) * gi[col] : gi[col];
          const T* y = g.current ? S + ch * P + r * W : buf.x + o;
          for (int64_t col = cb; col < ce; ++col) xp[col] = wc[col] * y[col];
          for (int n = 0; n < NB; ++n) {
            const int64_t rr = r + g.dy[n];
            if ((rr < 0 || rr >= H) && g.zeros) continue;
            const T* srow = S + ch * P + clamp_index(rr, H) * W;
            const int dx = g.dx[n];
            const T* w = wn + n * W;
            T* Gn = G + n * W;
            for (int64_t col = cb; col < ce; ++col) {
              const int64_t cc = col + dx;
              if ((cc < 0 || cc >= W) && g.zeros) continue;
              const T sv = srow[clamp_index(cc, W)];
              Gn[col] += h[col] * sv;
              xp[col] += w[col] * sv;
            }
          }
          T* Gc = G + NB * W;
          for (int64_t col = cb; col < ce; ++col) Gc[col] += h[col] * y[col];
          if (blend) {
            const T* sp = buf.sparse + o;
            T* gs = gsr + ch * W;
            for (int64_t col = cb; col < ce; ++col) {
              gs[col] += swb[col] * gi[col];
              gw[col] += (sp[col] - xp[col]) * gi[col];
            }
          }
          if (!g.current) {
            T* g0 = gx0 + ch * W;
            for (int64_t col = cb; col < ce; ++col) g0[col] += wc[col] * h[col];
          }
        }
      }
    };
    // Interior columns: every usable neighbour lies inside the row. The block path keeps a
    // block's sums over all steps in registers (G_n, G_c, ...), reading each state once.
    int act_n[kMaxNb];
    int64_t soff[kMaxNb];
    int nb = 0;
    int64_t lo_all = 0, hi_all = W;
    for (int n = 0; n < NB; ++n) {
      const int64_t rr = r + g.dy[n];
      if ((rr < 0 || rr >= H) && g.zeros) continue;
      int64_t lo, hi;
      inside_columns(W, g.dx[n], lo, hi);
      lo_all = std::max(lo_all, lo);
      hi_all = std::min(hi_all, hi);
      act_n[nb] = n;
      soff[nb] = clamp_index(rr, H) * W + g.dx[n];
      ++nb;
    }
    if (hi_all < lo_all) hi_all = lo_all;
    int64_t done_to = lo_all;
    if (C <= kMaxBlockChannels) {
      BlockArgs<T> ba{g, cfg, buf, gS, b, r, nb, act_n, soff, wn, wc, G, gsr, gw, gx0};
      done_to =
          nb == 8 ? accumulate_blocks<Bytes, 8>(ba, lo_all, hi_all) : accumulate_blocks<Bytes, 0>(ba, lo_all, hi_all);
    }
    generic(0, lo_all);
    generic(done_to, W);
    // grad_x from dL/dS_0 (already in grad_x): through S_0 = blend(x), plus the centre terms.
    const bool pre_blend = g.sparse && cfg.inject == Inject::Before;
    for (int64_t ch = 0; ch < C; ++ch) {
      const int64_t o = (b * C + ch) * P + r * W;
      T* gx = buf.grad_x + o;
      if (pre_blend) {
        const T* s = buf.sparse + o;
        const T* x = buf.x + o;
        T* gs = gsr + ch * W;
        for (int64_t col = 0; col < W; ++col) {
          const T gS0 = gx[col];
          gs[col] += swb[col] * gS0;
          gw[col] += (s[col] - x[col]) * gS0;
          gx[col] = (T(1) - swb[col]) * gS0;
        }
      }
      if (!g.current) {
        const T* g0 = gx0 + ch * W;
        for (int64_t col = 0; col < W; ++col) gx[col] += g0[col];
      }
      if (g.sparse) std::copy(gsr + ch * W, gsr + (ch + 1) * W, buf.grad_sparse + o);
    }
    if (g.sparse) std::copy(gw, gw + W, buf.grad_sparse_weight + b * P + r * W);
    // grad_affinity: E_n = dL/dw_n (minus dL/dw_c when the centre is derived), times q_n.
    T* ga = buf.grad_affinity + b * g.K * P;
    const T* Gc = G + NB * W;
    for (int n = 0; n < NB; ++n) {
      const T* Gn = G + n * W;
      T* dst = ga + g.channel[n] * P + r * W;
      T* e = E ? E + (b * NB + n) * P + r * W : nullptr;
      // Separate loops: a conditional store in one became a masked store, microcoded on AMD
      // (15% of the backward at 960x640 on a 2-core EPYC).
      if (g.derived_centre) {
        for (int64_t col = 0; col < W; ++col) dst[col] = Gn[col] - Gc[col];
      } else {
        std::copy(Gn, Gn + W, dst);
      }
      if (e) std::copy(dst, dst + W, e);
    }
    if (!g.derived_centre) std::copy(Gc, Gc + W, ga + g.centre_channel * P + r * W);
    if (conf) {
      // Multiply by q_n (zero outside with zero padding, clamped with replicate).
      for (int n = 0; n < NB; ++n) {
        T* dst = ga + g.channel[n] * P + r * W;
        const int64_t rr = r + g.dy[n];
        if ((rr < 0 || rr >= H) && g.zeros) {
          std::fill(dst, dst + W, T(0));
          continue;
        }
        const T* q = conf + clamp_index(rr, H) * W;
        const int dx = g.dx[n];
        int64_t lo, hi;
        inside_columns(W, dx, lo, hi);
        for (int64_t col = lo; col < hi; ++col) dst[col] *= q[col + dx];
        for (int64_t col = 0; col < lo; ++col) dst[col] = g.zeros ? T(0) : dst[col] * q[clamp_index(col + dx, W)];
        for (int64_t col = hi; col < W; ++col) dst[col] = g.zeros ? T(0) : dst[col] * q[clamp_index(col + dx, W)];
      }
    }
  }
}

// grad_confidence(j) = sum_n sum_{i: nb_n(i) = j} a_n(i) E_n(i), rows [begin, end).
template <int Bytes, typename T>
inline __attribute__((always_inline)) void confidence_grad_rows(const Geometry& g, const BackwardBuffers<T>& buf,
                                                                const T* E, int64_t begin, int64_t end) {
  const int64_t W = g.W, P = g.P, H = g.H;
  const int NB = g.neighbours;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / H, r = row % H;
    const T* aff = buf.affinity + b * g.K * P;
    T* gq = buf.grad_confidence + b * P + r * W;
    std::fill(gq, gq + W, T(0));
    for (int n = 0; n < NB; ++n) {
      int64_t r_lo, r_hi;
      sources_of(r, g.dy[n], H, g.zeros, r_lo, r_hi);
      const int dx = g.dx[n];
      const T* an = aff + g.channel[n] * P;
      const T* En = E + (b * NB + n) * P;
      for (int64_t ri = r_lo; ri <= r_hi; ++ri) {
        const T* a_row = an + ri * W;
        const T* e_row = En + ri * W;
        // One source column ci = col - dx, except at replicate-padded borders.
        const int64_t c_lo = std::max<int64_t>(std::max<int64_t>(0, dx), g.zeros ? 0 : 1);
        const int64_t c_hi = std::min<int64_t>(std::min<int64_t>(W, W + dx), g.zeros ? W : W - 1);
        for (int64_t col = c_lo; col < c_hi; ++col) gq[col] += a_row[col - dx] * e_row[col - dx];
        if (!g.zeros) {
          auto border = [&](int64_t col) {
            int64_t lo, hi;
            sources_of(col, dx, W, false, lo, hi);
            T acc = 0;
            for (int64_t ci = lo; ci <= hi; ++ci) acc += a_row[ci] * e_row[ci];
            gq[col] += acc;
          };
          border(0);
          if (W > 1) border(W - 1);
        }
      }
    }
  }
}

// w_c of rows [begin, end) into wc (B,H,W): the sweep's current-centre term.
template <int Bytes, typename T>
inline __attribute__((always_inline)) void centre_weight_rows(const Geometry& g, const BackwardBuffers<T>& buf, T* wc,
                                                              int64_t begin, int64_t end) {
  std::vector<T>& wn = scratch<T, kRow>(static_cast<size_t>(g.W * g.neighbours));
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / g.H, r = row % g.H;
    weights_row(g, buf.affinity + b * g.K * g.P, buf.confidence ? buf.confidence + b * g.P : nullptr, r, wn.data(),
                wc + b * g.P + r * g.W);
  }
}

// The backward's row loops, compiled per instruction set (SSPN_ISA_CLONES, common/simd.h), like
// `interior` in forward.cpp: those with explicit vectors at the set's width, the others so that
// their loops are auto-vectorised for it (at the baseline they were a tenth of the backward).
#define SSPN_BACKWARD_CLONES(T)                                                                                      \
  SSPN_ISA_CLONES(gather_row,                                                                                        \
                  (const Geometry& g, const BackwardBuffers<T>& buf, const T* wc, int64_t b, int64_t r,              \
                   const RowSource<T>& gin, T* gout, int64_t stride, bool blend),                                    \
                  (g, buf, wc, b, r, gin, gout, stride, blend), backward_gather_row)                                 \
  SSPN_ISA_CLONES(accumulate,                                                                                        \
                  (const Geometry& g, const PropagateConfig& cfg, const BackwardBuffers<T>& buf, const T* const* gS, \
                   T* E, int64_t begin, int64_t end),                                                                \
                  (g, cfg, buf, gS, E, begin, end), accumulate_rows)                                                 \
  SSPN_ISA_CLONES(centre_weights,                                                                                    \
                  (const Geometry& g, const BackwardBuffers<T>& buf, T* wc, int64_t begin, int64_t end),             \
                  (g, buf, wc, begin, end), centre_weight_rows)                                                      \
  SSPN_ISA_CLONES(confidence_grad,                                                                                   \
                  (const Geometry& g, const BackwardBuffers<T>& buf, const T* E, int64_t begin, int64_t end),        \
                  (g, buf, E, begin, end), confidence_grad_rows)
SSPN_BACKWARD_CLONES(float)
SSPN_BACKWARD_CLONES(double)
#undef SSPN_BACKWARD_CLONES

// Buffers the kernels fill completely before reading: cached, not zero-initialised.
template <typename T>
std::unique_ptr<Workspace> uninitialized(int64_t n) {
  return std::make_unique<Workspace>(sizeof(T) * static_cast<size_t>(std::max<int64_t>(n, 1)));
}

}  // namespace

template <typename T>
void propagate_backward(const PropagateConfig& cfg, const BackwardBuffers<T>& buf, int num_threads) {
  const Geometry g(cfg);
  const int64_t n = g.B * g.C * g.P, rows = g.B * g.H;
  if (g.B * g.P == 0) return;
  const int T_ = g.iterations;
  if (n == 0 || T_ == 0) {
    // Nothing propagates: the weights and the sparse input have no influence.
    std::fill(buf.grad_affinity, buf.grad_affinity + g.B * g.K * g.P, T(0));
    if (buf.grad_confidence) std::fill(buf.grad_confidence, buf.grad_confidence + g.B * g.P, T(0));
    if (g.sparse) {
      std::fill(buf.grad_sparse, buf.grad_sparse + n, T(0));
      std::fill(buf.grad_sparse_weight, buf.grad_sparse_weight + g.B * g.P, T(0));
    }
    if (n > 0) std::memcpy(buf.grad_x, buf.grad_out, sizeof(T) * n);
    return;
  }
  // dL/dS_t for t = 1..T-1 is kept (T-1 planes, like the states) for the final pass.
  const auto hist = uninitialized<T>((T_ - 1) * n);
  std::vector<T*> gS_table(T_ + 1);
  for (int t = 0; t <= T_; ++t)
    gS_table[t] =
        t == T_ ? const_cast<T*>(buf.grad_out) : (t == 0 ? buf.grad_x : static_cast<T*>(hist->data()) + (t - 1) * n);
  auto gS = [&](int t) -> T* { return gS_table[t]; };
  // w_c per pixel, for the current-centre term of the sweep (iteration-independent).
  const auto wc_plane = uninitialized<T>(g.current ? g.B * g.P : 0);
  if (g.current) {
    T* wc = static_cast<T*>(wc_plane->data());
    parallel_for(rows, num_threads, [&](int64_t begin, int64_t end) { centre_weights(g, buf, wc, begin, end); });
  }
  // The sweep: steps T-1 .. 0 in fused groups (sweep_band); level j of a group is step
  // t_hi - j, reading dL/dS_{t+1} and writing dL/dS_t, own rows also into the history.
  const int64_t dd = window_reach(cfg.kernel_size, cfg.dilation);
  const int64_t bpi = bands_per_image(g.B, g.H, num_threads);
  const int64_t band_rows = (g.H + bpi - 1) / bpi;
  const std::vector<int> groups = plan_groups(g, dd, band_rows, T_, sizeof(T), g.K + 4 + 2 * static_cast<int>(g.C));
  int done = 0;
  for (const int m : groups) {
    const int t_hi = T_ - 1 - done;
    const T* gin = gS(t_hi + 1);
    T* gout = gS(t_hi - m + 1);
    for_each_band(g, bpi, band_rows, num_threads, [&](const Band& band) {
      const int64_t bo = band.b * g.C * g.P;
      sweep_band<T>(g, band, m, dd, gin + bo, gout + bo,
                    [&](int j, int64_t r, const RowSource<T>& in, T* out, int64_t stride, bool own) {
                      const int t = t_hi - j;
                      gather_row(g, buf, static_cast<T*>(wc_plane->data()), band.b, r, in, out, stride,
                                 g.blends(t, cfg.inject));
                      if (own && j + 1 < m) {
                        T* keep = gS(t) + bo;
                        for (int64_t ch = 0; ch < g.C; ++ch)
                          std::copy(out + ch * stride, out + ch * stride + g.W, keep + ch * g.P + r * g.W);
                      }
                    });
    });
    done += m;
  }
  const auto E = uninitialized<T>(buf.grad_confidence ? g.B * g.neighbours * g.P : 0);
  T* Ep = buf.grad_confidence ? static_cast<T*>(E->data()) : nullptr;
  const T* const* table = gS_table.data();
  parallel_for(rows, num_threads, [&](int64_t b, int64_t e) { accumulate(g, cfg, buf, table, Ep, b, e); });
  if (Ep) parallel_for(rows, num_threads, [&](int64_t b, int64_t e) { confidence_grad(g, buf, Ep, b, e); });
}

template void propagate_backward<float>(const PropagateConfig&, const BackwardBuffers<float>&, int);
template void propagate_backward<double>(const PropagateConfig&, const BackwardBuffers<double>&, int);

}  // namespace sspn
