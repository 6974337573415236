// The forward of small images on padded planes: see padded_forward.h for the idea. Same maths
// and notation as forward.cpp. Each image is computed by one thread, start to end, so the
// results do not depend on the thread count.
#include "propagate/padded_forward.h"

#include <algorithm>
#include <atomic>
#include <cstring>
#include <vector>

#include "common/parallel_for.h"
#include "common/reach.h"
#include "common/simd.h"
#include "propagate/geometry.h"
#include "propagate/scratch.h"

namespace sspn {
namespace {

// Padded frames larger than this take the row kernels: past it they no longer lose to the
// padding copies and the computed pad columns (docs/design.md, "Small images", has the sweep).
constexpr int64_t kMaxPaddedPixels = 64 * 64;
// The largest frame a forced padded path takes: 2^24 pixels, 64 MiB a float plane.
constexpr int64_t kMaxForcedPixels = int64_t(1) << 24;

std::atomic<int> g_forward_path{static_cast<int>(ForwardPath::Auto)};

// One image's planes in the padded frame: (H+2p) rows of W+2p, then one vector of slack so that
// the last block of the flat run may read and write past the frame.
template <typename T>
struct Frame {
  int64_t H, W, p, Wp, Hp, plane, alloc;
  int64_t i0, i1;  // the flat run of the image's pixels: first, one past the last
  Frame(int64_t H_, int64_t W_, int64_t p_) : H(H_), W(W_), p(p_), Wp(W_ + 2 * p_), Hp(H_ + 2 * p_) {
    plane = Hp * Wp;
    alloc = plane + kMaxVectorBytes / static_cast<int64_t>(sizeof(T));
    i0 = p * Wp + p;
    i1 = (p + H - 1) * Wp + p + W;
  }
  T* at(T* plane_base, int64_t r) const { return plane_base + (p + r) * Wp + p; }  // image row r
};

// Copies an (H,W) plane into the frame: zeros around it, or each border pixel repeated.
template <typename T>
void pad_plane(const Frame<T>& f, const T* src, T* dst, bool replicate) {
  if (!replicate) {
    std::fill(dst, dst + f.alloc, T(0));
    for (int64_t r = 0; r < f.H; ++r) std::memcpy(f.at(dst, r), src + r * f.W, sizeof(T) * f.W);
    return;
  }
  for (int64_t r = 0; r < f.Hp; ++r) {
    const T* s = src + clamp_index(r - f.p, f.H) * f.W;
    T* row = dst + r * f.Wp;
    std::fill(row, row + f.p, s[0]);
    std::memcpy(row + f.p, s, sizeof(T) * f.W);
    std::fill(row + f.p + f.W, row + f.Wp, s[f.W - 1]);
  }
  std::fill(dst + f.plane, dst + f.alloc, T(0));
}

// A step writes the whole flat run, pad columns included, and a block past it: puts back what
// the padding must hold there (zeros, or the border pixels of the new state).
template <typename T>
void restore_pads(const Frame<T>& f, T* plane, bool replicate) {
  const int64_t p = f.p, Wp = f.Wp;
  if (!replicate) {
    if (p > 0)
      for (int64_t r = 0; r + 1 < f.H; ++r) std::fill(f.at(plane, r) + f.W, f.at(plane, r + 1), T(0));
    std::fill(plane + f.i1, plane + f.alloc, T(0));
    return;
  }
  for (int64_t r = 0; r < f.H; ++r) {
    T* row = f.at(plane, r);
    std::fill(row - p, row, row[0]);
    std::fill(row + f.W, row + f.W + p, row[f.W - 1]);
  }
  for (int64_t r = 0; r < p; ++r) {
    std::memcpy(plane + r * Wp, plane + p * Wp, sizeof(T) * Wp);
    std::memcpy(plane + (p + f.H + r) * Wp, plane + (p + f.H - 1) * Wp, sizeof(T) * Wp);
  }
  std::fill(plane + f.plane, plane + f.alloc, T(0));
}

template <typename T>
void copy_out(const Frame<T>& f, const T* plane, T* dst) {
  for (int64_t r = 0; r < f.H; ++r) std::memcpy(dst + r * f.W, f.at(const_cast<T*>(plane), r), sizeof(T) * f.W);
}

// One step on one image's padded planes (C channels, `stride` apart).
template <typename T>
struct StepArgs {
  int nb;
  const int64_t* offset;  // neighbour n of flat index i is at i + offset[n]
  const T* const* a;      // a[n]: the padded affinity plane of neighbour n
  const T* q;             // padded confidence, or null
  const T* in;            // S_t
  T* out;                 // S_{t+1}
  const T* y;             // the centre term's state: S_t or x
  const T* ac;            // the given centre weight, or null (derived)
  const T* sw;            // padded sparse_weight and sparse when this step blends, else null
  const T* sp;
  int64_t C, stride, i0, i1;
};

template <int Bytes, typename T, bool kConf, bool kDerived, bool kBlend>
inline __attribute__((always_inline)) void padded_step_impl(const StepArgs<T>& s) {
  using V = typename Vec<T, Bytes>::type;
  constexpr int L = Vec<T, Bytes>::lanes;
  for (int64_t i = s.i0; i < s.i1; i += L) {
    V ws = {};
    for (int64_t ch = 0; ch < s.C; ++ch) {
      const T* in = s.in + ch * s.stride + i;
      V ac = {};
      for (int n = 0; n < s.nb; ++n) {
        V w = load<V>(s.a[n] + i);
        if (kConf) w *= load<V>(s.q + i + s.offset[n]);
        if (ch == 0) ws += w;
        ac += w * load<V>(in + s.offset[n]);
      }
      const V y = load<V>(s.y + ch * s.stride + i);
      V v = kDerived ? (T(1) - ws) * y + ac : load<V>(s.ac + i) * y + ac;
      if (kBlend) {
        const V w = load<V>(s.sw + i);
        v = w * load<V>(s.sp + ch * s.stride + i) + (T(1) - w) * v;
      }
      store(s.out + ch * s.stride + i, v);
    }
  }
}

template <int Bytes, typename T>
inline __attribute__((always_inline)) void padded_step_any(const StepArgs<T>& s) {
  const bool conf = s.q != nullptr, derived = s.ac == nullptr, blend = s.sw != nullptr;
  const int variant = conf * 4 + derived * 2 + blend;
  switch (variant) {
    case 0:
      return padded_step_impl<Bytes, T, false, false, false>(s);
    case 1:
      return padded_step_impl<Bytes, T, false, false, true>(s);
    case 2:
      return padded_step_impl<Bytes, T, false, true, false>(s);
    case 3:
      return padded_step_impl<Bytes, T, false, true, true>(s);
    case 4:
      return padded_step_impl<Bytes, T, true, false, false>(s);
    case 5:
      return padded_step_impl<Bytes, T, true, false, true>(s);
    case 6:
      return padded_step_impl<Bytes, T, true, true, false>(s);
    default:
      return padded_step_impl<Bytes, T, true, true, true>(s);
  }
}

SSPN_ISA_CLONES(padded_step, (const StepArgs<float>& s), (s), padded_step_any)
SSPN_ISA_CLONES(padded_step, (const StepArgs<double>& s), (s), padded_step_any)

template <typename T>
void padded_image(const Geometry& g, const Frame<T>& f, const PropagateConfig& cfg, const ForwardBuffers<T>& buf,
                  int64_t b) {
  const bool replicate = !g.zeros, before = g.sparse && cfg.inject == Inject::Before;
  const int64_t C = g.C, P = g.P, n_all = g.B * C * P, A = f.alloc;
  // Planes: affinity (K), confidence, x (for an initial centre), sparse (C) and its weight, and
  // two states (C each) that the steps alternate between.
  const int64_t planes = g.K + 1 + C + (C + 1) + 2 * C;
  std::vector<T>& mem = scratch<T, kPadded>(static_cast<size_t>(planes * A));
  T* aff = mem.data();
  T* conf = aff + g.K * A;
  T* x0 = conf + A;
  T* sparse = x0 + C * A;
  T* sw = sparse + C * A;
  T* state[2] = {sw + A, sw + A + C * A};
  // The steps never write the second state's frame before the image's first pixel (zeros
  // padding: restore_pads leaves it), and the scratch memory holds an earlier call's values.
  for (int64_t ch = 0; ch < C; ++ch) std::fill(state[1] + ch * A, state[1] + ch * A + f.i0, T(0));

  for (int k = 0; k < g.K; ++k) pad_plane(f, buf.affinity + (b * g.K + k) * P, aff + k * A, false);
  if (g.confidence) pad_plane(f, buf.confidence + b * P, conf, replicate);
  const T* x = buf.x + b * C * P;
  if (!g.current)
    for (int64_t ch = 0; ch < C; ++ch) pad_plane(f, x + ch * P, x0 + ch * A, false);
  if (g.sparse) {
    for (int64_t ch = 0; ch < C; ++ch) pad_plane(f, buf.sparse + (b * C + ch) * P, sparse + ch * A, false);
    pad_plane(f, buf.sparse_weight + b * P, sw, false);
  }
  // S_0: x, or blend(x) (inject before), padded as a state.
  for (int64_t ch = 0; ch < C; ++ch) {
    T* s0 = state[0] + ch * A;
    pad_plane(f, x + ch * P, s0, replicate);
    if (before) {
      const T* sp = sparse + ch * A;
      for (int64_t i = f.i0; i < f.i1; ++i) s0[i] = sw[i] * sp[i] + (T(1) - sw[i]) * s0[i];
      restore_pads(f, s0, replicate);
    }
  }

  const T* an[kMaxNb];
  int64_t offset[kMaxNb];
  for (int n = 0; n < g.neighbours; ++n) {
    an[n] = aff + g.channel[n] * A;
    offset[n] = g.dy[n] * f.Wp + g.dx[n];
  }
  StepArgs<T> s{};
  s.nb = g.neighbours;
  s.offset = offset;
  s.a = an;
  s.q = g.confidence ? conf : nullptr;
  s.ac = g.derived_centre ? nullptr : aff + g.centre_channel * A;
  s.C = C, s.stride = A, s.i0 = f.i0, s.i1 = f.i1;
  const int T_ = g.iterations;
  for (int t = 0; t < T_; ++t) {
    T* in = state[t % 2];
    if (buf.states)
      for (int64_t ch = 0; ch < C; ++ch) copy_out(f, in + ch * A, buf.states + t * n_all + (b * C + ch) * P);
    s.in = in;
    s.out = state[(t + 1) % 2];
    s.y = g.current ? in : x0;
    const bool blend = g.blends(t, cfg.inject);
    s.sw = blend ? sw : nullptr;
    s.sp = blend ? sparse : nullptr;
    padded_step(s);
    for (int64_t ch = 0; ch < C; ++ch) restore_pads(f, s.out + ch * A, replicate);
  }
  for (int64_t ch = 0; ch < C; ++ch) copy_out(f, state[T_ % 2] + ch * A, buf.out + (b * C + ch) * P);
}

}  // namespace

void set_forward_path(ForwardPath path) { g_forward_path.store(static_cast<int>(path)); }
ForwardPath forward_path() { return static_cast<ForwardPath>(g_forward_path.load()); }

bool padded_forward_fits(const PropagateConfig& cfg) {
  const ForwardPath path = forward_path();
  if (path == ForwardPath::Rows) return false;
  const int64_t limit = path == ForwardPath::Padded ? kMaxForcedPixels : kMaxPaddedPixels;
  const int64_t dd = window_reach(cfg.kernel_size, cfg.dilation);
  // The reach alone first: at the largest dilations the frame's area would overflow.
  return dd <= limit && cfg.height <= limit && cfg.width <= limit &&
         (cfg.height + 2 * dd) * (cfg.width + 2 * dd) <= limit;
}

template <typename T>
void padded_forward(const PropagateConfig& cfg, const ForwardBuffers<T>& buf, int num_threads) {
  const Geometry g(cfg);
  const Frame<T> f(g.H, g.W, window_reach(cfg.kernel_size, cfg.dilation));
  parallel_for(g.B, num_threads, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) padded_image(g, f, cfg, buf, b);
  });
}

template void padded_forward<float>(const PropagateConfig&, const ForwardBuffers<float>&, int);
template void padded_forward<double>(const PropagateConfig&, const ForwardBuffers<double>&, int);

}  // namespace sspn
