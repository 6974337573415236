// Forward and backward of dilated propagation. The maths is in DESIGN.md; the notation here:
//
//   S_t      the state step t reads (S_0 = x, or blend(x) with inject=before)
//   w_n(i)   affinity_n(i) * q(nb_n(i)), the weight pixel i takes from neighbour n
//   w_c(i)   1 - sum_n w_n(i) (derived centre) or affinity_centre(i)
//   x'_t(i)  w_c(i) * Y(i) + sum_n w_n(i) * S_t(nb_n(i)),   Y = S_t (current) or x (initial)
//   S_{t+1}  blend(x'_t) = sw*s + (1-sw)*x'_t when step t blends, else x'_t
//
// Every pass is a loop over image rows (b, r); a row of output is written by one thread only,
// in a fixed order, so results are bit-identical for any thread count. The backward is in
// gather form: pixel j collects from the pixels i that read it, instead of i scattering into j,
// so it needs no atomics.
#include "propagate.h"

#include <algorithm>
#include <cstring>
#include <vector>

#include "parallel_for.h"

namespace sspn {
namespace {

struct Geometry {
  int64_t B, C, H, W, P;  // P = H*W
  int K;                  // affinity channels
  int neighbours;         // k*k-1
  bool derived_centre;
  int centre_channel;     // valid when !derived_centre
  std::vector<int> dy, dx, channel;  // per neighbour
  bool zeros, current, confidence, sparse;
  int iterations;

  explicit Geometry(const PropagateConfig& cfg)
      : B(cfg.batch), C(cfg.channels), H(cfg.height), W(cfg.width), P(cfg.height * cfg.width),
        K(cfg.affinity_channels), iterations(cfg.iterations) {
    const int k = cfg.kernel_size, d = cfg.dilation, kk = k * k, c = kk / 2;
    neighbours = kk - 1;
    derived_centre = (K == kk - 1);
    centre_channel = c;
    for (int n = 0; n < neighbours; ++n) {
      const int p = n < c ? n : n + 1;  // window position, row-major, centre skipped
      dy.push_back((p / k - k / 2) * d);
      dx.push_back((p % k - k / 2) * d);
      channel.push_back(derived_centre ? n : p);
    }
    zeros = cfg.padding == Padding::Zeros;
    current = cfg.center == Center::Current;
    confidence = cfg.has_confidence;
    sparse = cfg.has_sparse;
  }

  // Does step t blend its output with the sparse input?
  bool blends(int t, Inject inject) const {
    return sparse && (inject == Inject::After || t + 1 < iterations);
  }
};

inline int64_t clamp_index(int64_t v, int64_t n) { return v < 0 ? 0 : (v >= n ? n - 1 : v); }

// Columns [lo, hi) are those whose neighbour col+dx lies inside [0, W).
inline void inside_columns(int64_t W, int dx, int64_t& lo, int64_t& hi) {
  lo = std::min<int64_t>(std::max<int64_t>(0, -dx), W);
  hi = std::max<int64_t>(std::min<int64_t>(W, W - dx), lo);
}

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

template <typename T>
std::vector<T>& scratch(size_t n) {
  thread_local std::vector<T> buf;
  if (buf.size() < n) buf.resize(n);
  return buf;
}

// Accumulates, for one output row (b, r): wsum += w_n over all neighbours and
// acc[ch] += w_n * S(nb_n) per channel, and, when `wn_out` is given, stores each w_n row and
// each neighbour value row (zero outside with zero padding) for the backward's own part.
template <typename T>
struct RowGather {
  const Geometry& g;
  const T* aff;   // batch b slice, (K,H,W)
  const T* conf;  // batch b slice, (H,W) or null
  const T* S;     // batch b slice, (C,H,W)

  // visit(n, w_row, value_rows_or_null, lo, hi) is called per neighbour with the weights for
  // the whole row in w_row[0..W) and the neighbour values for columns valid for reading.
  template <typename Visit>
  void run(int64_t r, T* wrow, T* vrow, Visit&& visit) const {
    const int64_t W = g.W, H = g.H;
    for (int n = 0; n < g.neighbours; ++n) {
      const T* a = aff + g.channel[n] * g.P + r * W;
      const int64_t rr = r + g.dy[n];
      const bool row_inside = rr >= 0 && rr < H;
      if (!row_inside && g.zeros) {
        // The neighbour is outside: it contributes no value but keeps its weight, unless the
        // confidence map (zero outside) removes it.
        for (int64_t col = 0; col < W; ++col) wrow[col] = conf ? T(0) : a[col];
        visit(n, wrow, static_cast<const T*>(nullptr));
        continue;
      }
      const int64_t rs = clamp_index(rr, H);
      const T* q = conf ? conf + rs * W : nullptr;
      int64_t lo, hi;
      inside_columns(W, g.dx[n], lo, hi);
      const int dx = g.dx[n];
      if (q) {
        for (int64_t col = lo; col < hi; ++col) wrow[col] = a[col] * q[col + dx];
      } else {
        for (int64_t col = lo; col < hi; ++col) wrow[col] = a[col];
      }
      for (int64_t col = 0; col < lo; ++col)
        wrow[col] = g.zeros ? (q ? T(0) : a[col]) : a[col] * (q ? q[clamp_index(col + dx, W)] : T(1));
      for (int64_t col = hi; col < W; ++col)
        wrow[col] = g.zeros ? (q ? T(0) : a[col]) : a[col] * (q ? q[clamp_index(col + dx, W)] : T(1));
      // Neighbour values per channel, gathered into vrow (C rows of W).
      for (int64_t ch = 0; ch < g.C; ++ch) {
        const T* s = S + ch * g.P + rs * W;
        T* v = vrow + ch * W;
        for (int64_t col = lo; col < hi; ++col) v[col] = s[col + dx];
        for (int64_t col = 0; col < lo; ++col) v[col] = g.zeros ? T(0) : s[clamp_index(col + dx, W)];
        for (int64_t col = hi; col < W; ++col) v[col] = g.zeros ? T(0) : s[clamp_index(col + dx, W)];
      }
      visit(n, wrow, static_cast<const T*>(vrow));
    }
  }
};

// One forward step over rows [begin, end) of the flattened (B*H) row index.
template <typename T>
void forward_rows(const Geometry& g, const ForwardBuffers<T>& buf, const T* S, T* out, bool blend,
                  int64_t begin, int64_t end) {
  const int64_t W = g.W, C = g.C, P = g.P;
  std::vector<T>& tmp = scratch<T>(static_cast<size_t>(W * (2 * C + 2)));
  T* wsum = tmp.data();
  T* wrow = wsum + W;
  T* vrow = wrow + W;
  T* acc = vrow + C * W;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / g.H, r = row % g.H;
    const T* aff = buf.affinity + b * g.K * P;
    RowGather<T> gather{g, aff, buf.confidence ? buf.confidence + b * P : nullptr, S + b * C * P};
    std::fill(wsum, wsum + W, T(0));
    std::fill(acc, acc + C * W, T(0));
    gather.run(r, wrow, vrow, [&](int, const T* w, const T* v) {
      for (int64_t col = 0; col < W; ++col) wsum[col] += w[col];
      if (!v) return;
      for (int64_t ch = 0; ch < C; ++ch) {
        T* a = acc + ch * W;
        const T* vv = v + ch * W;
        for (int64_t col = 0; col < W; ++col) a[col] += w[col] * vv[col];
      }
    });
    const T* ac = g.derived_centre ? nullptr : aff + g.centre_channel * P + r * W;
    const T* sw = blend ? buf.sparse_weight + b * P + r * W : nullptr;
    for (int64_t ch = 0; ch < C; ++ch) {
      const int64_t o = (b * C + ch) * P + r * W;
      const T* y = (g.current ? S + o : buf.x + o);
      const T* a = acc + ch * W;
      T* dst = out + o;
      if (ac) {
        for (int64_t col = 0; col < W; ++col) dst[col] = ac[col] * y[col] + a[col];
      } else {
        for (int64_t col = 0; col < W; ++col) dst[col] = (T(1) - wsum[col]) * y[col] + a[col];
      }
      if (sw) {
        const T* s = buf.sparse + o;
        for (int64_t col = 0; col < W; ++col) dst[col] = sw[col] * s[col] + (T(1) - sw[col]) * dst[col];
      }
    }
  }
}

template <typename T>
void blend_rows(const Geometry& g, const T* x, const T* sparse, const T* sw, T* out, int64_t begin,
                int64_t end) {
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / g.H, r = row % g.H;
    const T* w = sw + b * g.P + r * g.W;
    for (int64_t ch = 0; ch < g.C; ++ch) {
      const int64_t o = (b * g.C + ch) * g.P + r * g.W;
      for (int64_t col = 0; col < g.W; ++col)
        out[o + col] = w[col] * sparse[o + col] + (T(1) - w[col]) * x[o + col];
    }
  }
}

}  // namespace

std::string validate(const PropagateConfig& cfg) {
  if (cfg.batch < 0 || cfg.channels < 0 || cfg.height < 0 || cfg.width < 0)
    return "shape must be non-negative";
  if (cfg.kernel_size < 1 || cfg.kernel_size % 2 == 0)
    return "kernel_size must be a positive odd number, got " + std::to_string(cfg.kernel_size);
  if (cfg.dilation < 1) return "dilation must be >= 1, got " + std::to_string(cfg.dilation);
  if (cfg.iterations < 0) return "iterations must be >= 0, got " + std::to_string(cfg.iterations);
  const int kk = cfg.kernel_size * cfg.kernel_size;
  if (cfg.affinity_channels != kk - 1 && cfg.affinity_channels != kk)
    return "affinity has " + std::to_string(cfg.affinity_channels) + " channels, expected " +
           std::to_string(kk - 1) + " or " + std::to_string(kk);
  return "";
}

int64_t state_elements(const PropagateConfig& cfg) {
  return static_cast<int64_t>(cfg.iterations) * cfg.batch * cfg.channels * cfg.height * cfg.width;
}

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
  // States S_0..S_{T-1} go to buf.states when the backward needs them; otherwise two
  // ping-pong buffers, one of them the output, chosen so that the last step writes the output.
  std::vector<T> spare;
  auto state = [&](int t) -> T* {
    if (t == T_) return buf.out;
    if (buf.states) return buf.states + t * n;
    if (spare.empty()) spare.resize(n);
    return ((T_ - t) % 2 == 0) ? buf.out : spare.data();
  };
  const T* S0 = buf.x;
  if (g.sparse && cfg.inject == Inject::Before) {
    T* dst = state(0);
    parallel_for(rows, num_threads, [&](int64_t b, int64_t e) {
      blend_rows(g, buf.x, buf.sparse, buf.sparse_weight, dst, b, e);
    });
    S0 = dst;
  } else if (buf.states) {
    std::memcpy(buf.states, buf.x, sizeof(T) * n);
    S0 = buf.states;
  }
  const T* S = S0;
  for (int t = 0; t < T_; ++t) {
    T* dst = state(t + 1);
    const bool blend = g.blends(t, cfg.inject);
    parallel_for(rows, num_threads,
                 [&](int64_t b, int64_t e) { forward_rows(g, buf, S, dst, blend, b, e); });
    S = dst;
  }
}

namespace {

// Accumulators of the backward, owned per pixel so that no two threads write one element.
template <typename T>
struct BackwardState {
  std::vector<T> G;        // (B, neighbours+1, H, W): dL/dw_n summed over steps; last = centre
  std::vector<T> grad_a, grad_b;  // ping-pong dL/dS_{t+1}, dL/dS_t
  std::vector<T> grad_x0;  // (B,C,H,W) centre="initial": the x used as Y in every step
};

// Backward of step t over rows [begin, end): reads dL/dS_{t+1} (gin) and S_t, writes dL/dS_t
// (gout), and adds this step's share to G, grad_sparse, grad_sparse_weight and grad_x0.
template <typename T>
void backward_rows(const Geometry& g, const BackwardBuffers<T>& buf, BackwardState<T>& st,
                   const T* S, const T* gin, T* gout, bool blend, int64_t begin, int64_t end) {
  const int64_t W = g.W, C = g.C, P = g.P, H = g.H;
  const int NB = g.neighbours;
  std::vector<T>& tmp = scratch<T>(static_cast<size_t>(W * (4 * C + 3)));
  T* wsum = tmp.data();
  T* wrow = wsum + W;
  T* vrow = wrow + W;      // C*W
  T* acc = vrow + C * W;   // C*W: sum_n w_n v_n
  T* h = acc + C * W;      // C*W: dL/dx'_t at own pixels
  T* col_sum = h + C * W;  // W
  T* gsum = col_sum + W;   // C*W  gathered
  (void)col_sum;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / H, r = row % H;
    const T* aff = buf.affinity + b * g.K * P;
    const T* conf = buf.confidence ? buf.confidence + b * P : nullptr;
    const T* sw = g.sparse ? buf.sparse_weight + b * P : nullptr;
    const T* Sb = S + b * C * P;
    const T* gb = gin + b * C * P;
    T* Gb = st.G.data() + b * (NB + 1) * P;

    // Own part: h = dL/dx'_t at this row; G_n += sum_ch h * v_n.
    for (int64_t ch = 0; ch < C; ++ch) {
      const T* gi = gb + ch * P + r * W;
      T* hh = h + ch * W;
      if (blend) {
        const T* w = sw + r * W;
        for (int64_t col = 0; col < W; ++col) hh[col] = (T(1) - w[col]) * gi[col];
      } else {
        std::copy(gi, gi + W, hh);
      }
    }
    std::fill(wsum, wsum + W, T(0));
    std::fill(acc, acc + C * W, T(0));
    RowGather<T> gather{g, aff, conf, Sb};
    gather.run(r, wrow, vrow, [&](int n, const T* w, const T* v) {
      for (int64_t col = 0; col < W; ++col) wsum[col] += w[col];
      if (!v) return;
      T* Gn = Gb + n * P + r * W;
      for (int64_t ch = 0; ch < C; ++ch) {
        const T* vv = v + ch * W;
        const T* hh = h + ch * W;
        T* a = acc + ch * W;
        for (int64_t col = 0; col < W; ++col) {
          a[col] += w[col] * vv[col];
          Gn[col] += hh[col] * vv[col];
        }
      }
    });
    // wsum becomes w_c.
    if (g.derived_centre) {
      for (int64_t col = 0; col < W; ++col) wsum[col] = T(1) - wsum[col];
    } else {
      const T* ac = aff + g.centre_channel * P + r * W;
      std::copy(ac, ac + W, wsum);
    }
    const T* wc = wsum;
    T* Gc = Gb + NB * P + r * W;
    for (int64_t ch = 0; ch < C; ++ch) {
      const int64_t o = (b * C + ch) * P + r * W;
      const T* y = g.current ? Sb + ch * P + r * W : buf.x + o;
      const T* hh = h + ch * W;
      for (int64_t col = 0; col < W; ++col) Gc[col] += hh[col] * y[col];
      if (blend) {
        const T* gi = gb + ch * P + r * W;
        const T* s = buf.sparse + o;
        const T* w = sw + r * W;
        T* gs = buf.grad_sparse + o;
        T* gw = buf.grad_sparse_weight + b * P + r * W;
        const T* a = acc + ch * W;
        for (int64_t col = 0; col < W; ++col) {
          const T xp = wc[col] * y[col] + a[col];
          gs[col] += w[col] * gi[col];
          gw[col] += (s[col] - xp) * gi[col];
        }
      }
      if (!g.current) {
        T* gx0 = st.grad_x0.data() + o;
        for (int64_t col = 0; col < W; ++col) gx0[col] += wc[col] * hh[col];
      }
    }

    // Gather part: dL/dS_t(j) = q(j) * sum_n sum_{i reads j via n} a_n(i) h(i) + [current] w_c h.
    std::fill(gsum, gsum + C * W, T(0));
    for (int n = 0; n < NB; ++n) {
      int64_t r_lo, r_hi;
      sources_of(r, g.dy[n], H, g.zeros, r_lo, r_hi);
      const int dx = g.dx[n];
      const T* an = aff + g.channel[n] * P;
      for (int64_t ri = r_lo; ri <= r_hi; ++ri) {
        const T* a_row = an + ri * W;
        const T* w_row = blend ? sw + ri * W : nullptr;
        for (int64_t ch = 0; ch < C; ++ch) {
          const T* g_row = gb + ch * P + ri * W;
          T* out = gsum + ch * W;
          // Interior columns: exactly one source column ci = col - dx.
          const int64_t c_lo = std::max<int64_t>(std::max<int64_t>(0, dx), g.zeros ? 0 : 1);
          const int64_t c_hi = std::min<int64_t>(std::min<int64_t>(W, W + dx), g.zeros ? W : W - 1);
          if (w_row) {
            for (int64_t col = c_lo; col < c_hi; ++col) {
              const int64_t ci = col - dx;
              out[col] += a_row[ci] * (T(1) - w_row[ci]) * g_row[ci];
            }
          } else {
            for (int64_t col = c_lo; col < c_hi; ++col) out[col] += a_row[col - dx] * g_row[col - dx];
          }
          // Border columns with replicate padding read by a range of sources.
          auto border = [&](int64_t col) {
            int64_t lo, hi;
            sources_of(col, dx, W, g.zeros, lo, hi);
            T s = 0;
            for (int64_t ci = lo; ci <= hi; ++ci)
              s += a_row[ci] * (w_row ? (T(1) - w_row[ci]) : T(1)) * g_row[ci];
            out[col] += s;
          };
          if (!g.zeros) {
            if (c_lo > 0 || W == 1) border(0);
            if (W > 1 && c_hi < W) border(W - 1);
          }
          // Zero padding: columns outside [c_lo, c_hi) have no source.
        }
      }
    }
    for (int64_t ch = 0; ch < C; ++ch) {
      T* dst = gout + (b * C + ch) * P + r * W;
      const T* gs = gsum + ch * W;
      const T* q = conf ? conf + r * W : nullptr;
      const T* hh = h + ch * W;
      for (int64_t col = 0; col < W; ++col) {
        T v = q ? q[col] * gs[col] : gs[col];
        if (g.current) v += wc[col] * hh[col];
        dst[col] = v;
      }
    }
  }
}

// Final pass: grad_affinity from G, grad_confidence by gathering a_n * E_n, and dL/dx.
template <typename T>
void weight_grad_rows(const Geometry& g, const BackwardBuffers<T>& buf, const BackwardState<T>& st,
                      int64_t begin, int64_t end) {
  const int64_t W = g.W, P = g.P, H = g.H;
  const int NB = g.neighbours;
  for (int64_t row = begin; row < end; ++row) {
    const int64_t b = row / H, r = row % H;
    const T* Gb = st.G.data() + b * (NB + 1) * P;
    const T* Gc = Gb + NB * P;
    const T* conf = buf.confidence ? buf.confidence + b * P : nullptr;
    const T* aff = buf.affinity + b * g.K * P;
    T* ga = buf.grad_affinity + b * g.K * P;
    // E_n = dL/d(a_n q_n) = G_n - G_c (derived centre) or G_n.
    for (int n = 0; n < NB; ++n) {
      const T* Gn = Gb + n * P + r * W;
      const T* gc = Gc + r * W;
      T* dst = ga + g.channel[n] * P + r * W;
      const int64_t rr = r + g.dy[n];
      const bool row_inside = rr >= 0 && rr < H;
      const T* q = nullptr;
      if (conf && (row_inside || !g.zeros)) q = conf + clamp_index(rr, H) * W;
      const int dx = g.dx[n];
      for (int64_t col = 0; col < W; ++col) {
        const T e = g.derived_centre ? Gn[col] - gc[col] : Gn[col];
        T qn;
        if (!conf) {
          qn = T(1);
        } else if (!q) {
          qn = T(0);
        } else {
          const int64_t cc = col + dx;
          if (cc >= 0 && cc < W) qn = q[cc];
          else qn = g.zeros ? T(0) : q[clamp_index(cc, W)];
        }
        dst[col] = e * qn;
      }
    }
    if (!g.derived_centre) {
      const T* gc = Gc + r * W;
      std::copy(gc, gc + W, ga + g.centre_channel * P + r * W);
    }
    if (conf) {
      T* gq = buf.grad_confidence + b * P + r * W;
      std::fill(gq, gq + W, T(0));
      for (int n = 0; n < NB; ++n) {
        int64_t r_lo, r_hi;
        sources_of(r, g.dy[n], H, g.zeros, r_lo, r_hi);
        const T* an = aff + g.channel[n] * P;
        const T* Gn = Gb + n * P;
        for (int64_t ri = r_lo; ri <= r_hi; ++ri) {
          for (int64_t col = 0; col < W; ++col) {
            int64_t lo, hi;
            sources_of(col, g.dx[n], W, g.zeros, lo, hi);
            T s = 0;
            for (int64_t ci = lo; ci <= hi; ++ci) {
              const int64_t i = ri * W + ci;
              s += an[i] * (g.derived_centre ? Gn[i] - Gc[i] : Gn[i]);
            }
            gq[col] += s;
          }
        }
      }
    }
  }
}

}  // namespace

template <typename T>
void propagate_backward(const PropagateConfig& cfg, const BackwardBuffers<T>& buf,
                        int num_threads) {
  const Geometry g(cfg);
  const int64_t n = g.B * g.C * g.P, rows = g.B * g.H;
  const int64_t Kn = g.B * g.K * g.P;
  if (g.B * g.P == 0) return;
  std::fill(buf.grad_affinity, buf.grad_affinity + Kn, T(0));
  if (buf.grad_confidence) std::fill(buf.grad_confidence, buf.grad_confidence + g.B * g.P, T(0));
  if (g.sparse) {
    std::fill(buf.grad_sparse, buf.grad_sparse + n, T(0));
    std::fill(buf.grad_sparse_weight, buf.grad_sparse_weight + g.B * g.P, T(0));
  }
  if (n == 0) return;
  const int T_ = g.iterations;
  if (T_ == 0) {
    std::memcpy(buf.grad_x, buf.grad_out, sizeof(T) * n);
    return;
  }
  BackwardState<T> st;
  st.G.assign(static_cast<size_t>(g.B * (g.neighbours + 1) * g.P), T(0));
  st.grad_a.resize(n);
  if (T_ > 1) st.grad_b.resize(n);
  if (!g.current) st.grad_x0.assign(n, T(0));
  const T* gin = buf.grad_out;
  // The last step (t = 0) writes dL/dS_0 into grad_x directly.
  for (int t = T_ - 1; t >= 0; --t) {
    T* gout = t == 0 ? buf.grad_x : ((T_ - 1 - t) % 2 == 0 ? st.grad_a.data() : st.grad_b.data());
    const T* S = buf.states + t * n;
    const bool blend = g.blends(t, cfg.inject);
    parallel_for(rows, num_threads, [&](int64_t b, int64_t e) {
      backward_rows(g, buf, st, S, gin, gout, blend, b, e);
    });
    gin = gout;
  }
  // Through S_0 = blend(x) (inject=before) and the initial-centre term.
  const bool pre_blend = g.sparse && cfg.inject == Inject::Before;
  parallel_for(rows, num_threads, [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t b = row / g.H, r = row % g.H;
      const T* w = g.sparse ? buf.sparse_weight + b * g.P + r * g.W : nullptr;
      for (int64_t ch = 0; ch < g.C; ++ch) {
        const int64_t o = (b * g.C + ch) * g.P + r * g.W;
        T* gx = buf.grad_x + o;
        if (pre_blend) {
          const T* s = buf.sparse + o;
          const T* x = buf.x + o;
          T* gs = buf.grad_sparse + o;
          T* gw = buf.grad_sparse_weight + b * g.P + r * g.W;
          for (int64_t col = 0; col < g.W; ++col) {
            const T gS = gx[col];
            gs[col] += w[col] * gS;
            gw[col] += (s[col] - x[col]) * gS;
            gx[col] = (T(1) - w[col]) * gS;
          }
        }
        if (!g.current) {
          const T* g0 = st.grad_x0.data() + o;
          for (int64_t col = 0; col < g.W; ++col) gx[col] += g0[col];
        }
      }
    }
  });
  parallel_for(rows, num_threads,
               [&](int64_t b, int64_t e) { weight_grad_rows(g, buf, st, b, e); });
}

template void propagate_forward<float>(const PropagateConfig&, const ForwardBuffers<float>&, int);
template void propagate_forward<double>(const PropagateConfig&, const ForwardBuffers<double>&, int);
template void propagate_backward<float>(const PropagateConfig&, const BackwardBuffers<float>&, int);
template void propagate_backward<double>(const PropagateConfig&, const BackwardBuffers<double>&,
                                         int);

}  // namespace sspn
