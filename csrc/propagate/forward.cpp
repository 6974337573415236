// Forward of dilated propagation. The maths is in docs/design.md, "The op"; the notation here
// and in backward.cpp:
//
//   S_t      the state step t reads (S_0 = x, or blend(x) with inject=before)
//   w_n(i)   affinity_n(i) * q(nb_n(i)), the weight pixel i takes from neighbour n
//   w_c(i)   1 - sum_n w_n(i) (derived centre) or affinity_centre(i)
//   x'_t(i)  w_c(i) * Y(i) + sum_n w_n(i) * S_t(nb_n(i)),   Y = S_t (current) or x (initial)
//   S_{t+1}  blend(x'_t) = sw*s + (1-sw)*x'_t when step t blends, else x'_t
//
// Every pass is a loop over image rows (b, r); a row of output is written by one thread only,
// in a fixed order, so results are bit-identical for any thread count.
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
#include "propagate/padded_forward.h"
#include "propagate/schedule.h"
#include "propagate/scratch.h"

namespace sspn {
namespace {

// The forward's weighted sums over the neighbours: interior_impl (interior.h) compiled per
// instruction set, at most 32 bytes wide: each neighbour's row is shifted by its dx, so nearly
// every 64-byte load splits two cache lines, and the AVX-512 build of 64-byte vectors was
// 8-20% slower than 32-byte ones on an Ice Lake Xeon (1 thread, every scale of the SSPN
// schedule); at 32 bytes both builds time the same.
// The backward's passes keep 64 bytes: 5-8% faster there with them.
template <int Bytes, typename T>
inline __attribute__((always_inline)) void interior_any(int nb, const T* const* a, const T* const* q, const T* const* s,
                                                        int64_t c0, int64_t c1, T* wsum, T* acc, bool sum) {
  constexpr int B = Bytes > 32 ? 32 : Bytes;
  if (q) {
    if (sum) interior_impl<B, T, true, true>(nb, a, q, s, c0, c1, wsum, acc);
    else interior_impl<B, T, true, false>(nb, a, q, s, c0, c1, wsum, acc);
  } else {
    if (sum) interior_impl<B, T, false, true>(nb, a, q, s, c0, c1, wsum, acc);
    else interior_impl<B, T, false, false>(nb, a, q, s, c0, c1, wsum, acc);
  }
}
SSPN_ISA_CLONES(interior,
                (int nb, const float* const* a, const float* const* q, const float* const* s, int64_t c0, int64_t c1,
                 float* wsum, float* acc, bool sum),
                (nb, a, q, s, c0, c1, wsum, acc, sum), interior_any)
SSPN_ISA_CLONES(interior,
                (int nb, const double* const* a, const double* const* q, const double* const* s, int64_t c0, int64_t c1,
                 double* wsum, double* acc, bool sum),
                (nb, a, q, s, c0, c1, wsum, acc, sum), interior_any)

// Forward row: out row r of x'_t (blended if `blend`) from the rows of S_t in `S`.
template <typename T>
void forward_row(const Geometry& g, const ForwardBuffers<T>& buf, int64_t b, int64_t r, const RowSource<T>& S, T* out,
                 int64_t out_stride, bool blend) {
  const int64_t W = g.W, C = g.C, P = g.P, H = g.H;
  std::vector<T>& tmp = scratch<T, kRow>(static_cast<size_t>(W * (C + 1)));
  T* wsum = tmp.data();
  T* acc = wsum + W;
  std::fill(wsum, wsum + W, T(0));
  std::fill(acc, acc + C * W, T(0));
  const T* aff = buf.affinity + b * g.K * P;
  const T* conf = buf.confidence ? buf.confidence + b * P : nullptr;
  // Neighbours whose row is usable (inside, or clamped with replicate padding).
  const T* an[kMaxNb];
  const T* qn[kMaxNb];
  const T* sn[kMaxNb];
  // Row 0 of each usable neighbour's state row, found once per row (a ring row costs a
  // division), and the channel stride that reaches the others.
  const T* s0[kMaxNb];
  const int64_t cs_stride = S.channel_stride();
  int64_t rs_of[kMaxNb];
  int dx_of[kMaxNb];
  int nb = 0;
  int64_t lo_all = 0, hi_all = W;
  for (int n = 0; n < g.neighbours; ++n) {
    const T* a = aff + g.channel[n] * P + r * W;
    const int64_t rr = r + g.dy[n];
    if ((rr < 0 || rr >= H) && g.zeros) {
      // Outside: no value, but the weight stays unless the confidence (zero outside) drops it.
      if (!conf)
        for (int64_t col = 0; col < W; ++col) wsum[col] += a[col];
      continue;
    }
    const int64_t rs = clamp_index(rr, H);
    const int dx = g.dx[n];
    int64_t lo, hi;
    inside_columns(W, dx, lo, hi);
    lo_all = std::max(lo_all, lo);
    hi_all = std::min(hi_all, hi);
    an[nb] = a;
    qn[nb] = conf ? conf + rs * W + dx : nullptr;
    s0[nb] = S.row(0, rs);
    rs_of[nb] = rs;
    dx_of[nb] = dx;
    ++nb;
  }
  if (hi_all < lo_all) hi_all = lo_all;
  for (int64_t ch = 0; ch < C; ++ch) {
    for (int i = 0; i < nb; ++i) sn[i] = s0[i] + ch * cs_stride + dx_of[i];
    interior(nb, an, conf ? qn : nullptr, sn, lo_all, hi_all, wsum, acc + ch * W, ch == 0);
  }
  // Columns near the left and right edges, where some neighbour falls outside.
  auto edge = [&](int64_t col) {
    for (int i = 0; i < nb; ++i) {
      const int64_t cc = col + dx_of[i];
      const bool inside = cc >= 0 && cc < W;
      const T* q = conf ? conf + rs_of[i] * W : nullptr;
      if (!inside && g.zeros) {
        if (!q) wsum[col] += an[i][col];
        continue;
      }
      const int64_t cs = clamp_index(cc, W);
      const T w = an[i][col] * (q ? q[cs] : T(1));
      wsum[col] += w;
      for (int64_t ch = 0; ch < C; ++ch) acc[ch * W + col] += w * s0[i][ch * cs_stride + cs];
    }
  };
  for (int64_t col = 0; col < lo_all; ++col) edge(col);
  for (int64_t col = hi_all; col < W; ++col) edge(col);

  const T* ac = g.derived_centre ? nullptr : aff + g.centre_channel * P + r * W;
  const T* sw = blend ? buf.sparse_weight + b * P + r * W : nullptr;
  for (int64_t ch = 0; ch < C; ++ch) {
    const T* y = g.current ? S.row(ch, r) : buf.x + (b * C + ch) * P + r * W;
    const T* a = acc + ch * W;
    T* dst = out + ch * out_stride;
    if (ac) {
      for (int64_t col = 0; col < W; ++col) dst[col] = ac[col] * y[col] + a[col];
    } else {
      for (int64_t col = 0; col < W; ++col) dst[col] = (T(1) - wsum[col]) * y[col] + a[col];
    }
    if (sw) {
      const T* s = buf.sparse + (b * C + ch) * P + r * W;
      for (int64_t col = 0; col < W; ++col) dst[col] = sw[col] * s[col] + (T(1) - sw[col]) * dst[col];
    }
  }
}

template <typename T>
void blend_rows(const Geometry& g, const T* x, const T* sparse, const T* sw, T* out, int64_t begin, int64_t end) {
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / g.H, r = row % g.H;
    const T* w = sw + b * g.P + r * g.W;
    for (int64_t ch = 0; ch < g.C; ++ch) {
      const int64_t o = (b * g.C + ch) * g.P + r * g.W;
      for (int64_t col = 0; col < g.W; ++col) out[o + col] = w[col] * sparse[o + col] + (T(1) - w[col]) * x[o + col];
    }
  }
}

}  // namespace

template <typename T>
void propagate_forward(const PropagateConfig& cfg, const ForwardBuffers<T>& buf, int num_threads) {
  const Geometry g(cfg);
  const int64_t n = g.B * g.C * g.P, rows = g.B * g.H;
  if (n == 0) return;
  const int T_ = g.iterations;
  if (T_ == 0) {
    std::memcpy(buf.out, buf.x, sizeof(T) * n);
    return;
  }
  if (padded_forward_fits(cfg)) return padded_forward(cfg, buf, num_threads);
  const int64_t dd = window_reach(cfg.kernel_size, cfg.dilation);
  // S_0 is x, or blend(x) with inject=before (then it needs a buffer of its own).
  std::unique_ptr<Workspace> s0;
  const T* S0 = buf.x;
  if (g.sparse && cfg.inject == Inject::Before) {
    T* dst = buf.states;
    if (!dst) {
      s0 = std::make_unique<Workspace>(sizeof(T) * n);
      dst = static_cast<T*>(s0->data());
    }
    parallel_for(rows, num_threads,
                 [&](int64_t b, int64_t e) { blend_rows(g, buf.x, buf.sparse, buf.sparse_weight, dst, b, e); });
    S0 = dst;
  } else if (buf.states) {
    std::memcpy(buf.states, buf.x, sizeof(T) * n);
    S0 = buf.states;
  }
  // Group boundaries: each group reads the state at its first step and writes the state after
  // its last: into states[] when saving, else alternately into `out` and `spare`, arranged so
  // that the last group writes `out` and no group writes the buffer it reads.
  const int64_t bpi = bands_per_image(g.B, g.H, num_threads);
  const int64_t band_rows = (g.H + bpi - 1) / bpi;
  const std::vector<int> groups = plan_groups(g, dd, band_rows, T_, sizeof(T), g.K + 4 + 2 * static_cast<int>(g.C));
  std::unique_ptr<Workspace> spare;
  if (!buf.states && groups.size() > 1) spare = std::make_unique<Workspace>(sizeof(T) * n);
  const T* S = S0;
  int done = 0;
  for (size_t gi = 0; gi < groups.size(); ++gi) {
    const int m = groups[gi];
    const int t_end = done + m;
    T* dst;
    if (t_end == T_) dst = buf.out;
    else if (buf.states) dst = buf.states + t_end * n;
    else dst = ((groups.size() - 1 - gi) % 2 == 0) ? buf.out : static_cast<T*>(spare->data());
    const int t0 = done;
    for_each_band(g, bpi, band_rows, num_threads, [&](const Band& band) {
      const int64_t bo = band.b * g.C * g.P;
      sweep_band<T>(g, band, m, dd, S + bo, dst + bo,
                    [&](int j, int64_t r, const RowSource<T>& in, T* out, int64_t stride, bool own) {
                      const int t = t0 + j;
                      forward_row(g, buf, band.b, r, in, out, stride, g.blends(t, cfg.inject));
                      // Intermediate states the backward needs: own rows only.
                      if (buf.states && own && j + 1 < m) {
                        for (int64_t ch = 0; ch < g.C; ++ch)
                          std::copy(out + ch * stride, out + ch * stride + g.W,
                                    buf.states + (t + 1) * n + bo + ch * g.P + r * g.W);
                      }
                    });
    });
    S = dst;
    done = t_end;
  }
}

template void propagate_forward<float>(const PropagateConfig&, const ForwardBuffers<float>&, int);
template void propagate_forward<double>(const PropagateConfig&, const ForwardBuffers<double>&, int);

}  // namespace sspn
