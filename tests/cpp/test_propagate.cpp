// C++ test of the kernels on their own: the forward against a direct, unoptimised evaluation of
// the formula in docs/design.md ("The op"), and the backward against central finite differences, in double.
#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

#include "propagate/propagate.h"

namespace {

using sspn::PropagateConfig;

struct Inputs {
  std::vector<double> x, a, q, s, sw;
};

int64_t clampi(int64_t v, int64_t n) { return v < 0 ? 0 : (v >= n ? n - 1 : v); }

// A direct evaluation: one step at a time, every pixel, every neighbour.
std::vector<double> naive_forward(const PropagateConfig& c, const Inputs& in) {
  const int64_t B = c.batch, C = c.channels, H = c.height, W = c.width, P = H * W;
  const int k = c.kernel_size, kk = k * k, centre = kk / 2;
  const bool derived = c.affinity_channels == kk - 1;
  const bool zeros = c.padding == sspn::Padding::Zeros;
  auto blend = [&](const std::vector<double>& v) {
    std::vector<double> o(v);
    for (int64_t b = 0; b < B; ++b)
      for (int64_t ch = 0; ch < C; ++ch)
        for (int64_t p = 0; p < P; ++p) {
          const double w = in.sw[b * P + p];
          o[(b * C + ch) * P + p] = w * in.s[(b * C + ch) * P + p] + (1 - w) * v[(b * C + ch) * P + p];
        }
    return o;
  };
  std::vector<double> S = in.x;
  if (c.has_sparse && c.inject == sspn::Inject::Before && c.iterations > 0) S = blend(S);
  for (int t = 0; t < c.iterations; ++t) {
    std::vector<double> out(S.size());
    for (int64_t b = 0; b < B; ++b)
      for (int64_t r = 0; r < H; ++r)
        for (int64_t col = 0; col < W; ++col) {
          double wsum = 0;
          std::vector<double> acc(C, 0.0);
          for (int pos = 0, n = 0; pos < kk; ++pos) {
            if (pos == centre) continue;
            const int64_t rr = r + (pos / k - k / 2) * c.dilation, cc = col + (pos % k - k / 2) * c.dilation;
            const bool inside = rr >= 0 && rr < H && cc >= 0 && cc < W;
            const int64_t rs = clampi(rr, H), cs = clampi(cc, W);
            const int ach = derived ? n : pos;
            double q = 1;
            if (c.has_confidence) q = (inside || !zeros) ? in.q[b * P + rs * W + cs] : 0.0;
            const double w = in.a[(b * c.affinity_channels + ach) * P + r * W + col] * q;
            wsum += w;
            for (int64_t ch = 0; ch < C; ++ch)
              if (inside || !zeros) acc[ch] += w * S[(b * C + ch) * P + rs * W + cs];
            ++n;
          }
          const double wc = derived ? 1 - wsum : in.a[(b * c.affinity_channels + centre) * P + r * W + col];
          for (int64_t ch = 0; ch < C; ++ch) {
            const int64_t o = (b * C + ch) * P + r * W + col;
            const double y = c.center == sspn::Center::Current ? S[o] : in.x[o];
            out[o] = wc * y + acc[ch];
          }
        }
    const bool blends = c.has_sparse && (c.inject == sspn::Inject::After || t + 1 < c.iterations);
    S = blends ? blend(out) : out;
  }
  return S;
}

Inputs random_inputs(const PropagateConfig& c, unsigned seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> u(0, 1), z(-1, 1);
  const int64_t n = c.batch * c.channels * c.height * c.width, p = c.batch * c.height * c.width;
  Inputs in;
  for (int64_t i = 0; i < n; ++i) in.x.push_back(z(rng)), in.s.push_back(z(rng));
  for (int64_t i = 0; i < p * c.affinity_channels; ++i) in.a.push_back(z(rng) / c.affinity_channels);
  for (int64_t i = 0; i < p; ++i) in.q.push_back(u(rng)), in.sw.push_back(u(rng) < 0.3 ? u(rng) : 0.0);
  return in;
}

std::vector<double> run_forward(const PropagateConfig& c, const Inputs& in, int threads,
                                std::vector<double>* states = nullptr) {
  std::vector<double> out(in.x.size());
  sspn::ForwardBuffers<double> fb;
  fb.x = in.x.data();
  fb.affinity = in.a.data();
  fb.confidence = c.has_confidence ? in.q.data() : nullptr;
  fb.sparse = c.has_sparse ? in.s.data() : nullptr;
  fb.sparse_weight = c.has_sparse ? in.sw.data() : nullptr;
  fb.out = out.data();
  if (states) {
    states->assign(sspn::state_elements(c), 0.0);
    fb.states = states->data();
  }
  sspn::propagate_forward<double>(c, fb, threads);
  return out;
}

int failures = 0;

void expect_close(double got, double want, double tol, const char* what, int id) {
  if (!(std::fabs(got - want) <= tol * (1 + std::fabs(want)))) {
    std::printf("FAIL case %d %s: got %.12g want %.12g\n", id, what, got, want);
    ++failures;
  }
}

void check_case(const PropagateConfig& c, int id) {
  if (!sspn::validate(c).empty()) {
    std::printf("FAIL case %d: invalid config %s\n", id, sspn::validate(c).c_str());
    ++failures;
    return;
  }
  Inputs in = random_inputs(c, 1234 + id);
  const auto want = naive_forward(c, in);
  for (int threads : {1, 3}) {
    const auto got = run_forward(c, in, threads);
    for (size_t i = 0; i < want.size(); ++i) expect_close(got[i], want[i], 1e-12, "forward", id);
  }
  // Backward: L = sum(g * out); check dL/dx and dL/daffinity at a few points by differences.
  std::vector<double> states;
  run_forward(c, in, 2, &states);
  std::mt19937 rng(99 + id);
  std::uniform_real_distribution<double> z(-1, 1);
  std::vector<double> g(in.x.size());
  for (auto& v : g) v = z(rng);
  std::vector<double> gx(in.x.size()), ga(in.a.size()), gq(in.q.size()), gs(in.s.size()), gsw(in.sw.size());
  sspn::BackwardBuffers<double> bb;
  bb.grad_out = g.data();
  bb.x = in.x.data();
  bb.affinity = in.a.data();
  bb.confidence = c.has_confidence ? in.q.data() : nullptr;
  bb.sparse = c.has_sparse ? in.s.data() : nullptr;
  bb.sparse_weight = c.has_sparse ? in.sw.data() : nullptr;
  bb.states = states.data();
  bb.grad_x = gx.data();
  bb.grad_affinity = ga.data();
  bb.grad_confidence = c.has_confidence ? gq.data() : nullptr;
  bb.grad_sparse = c.has_sparse ? gs.data() : nullptr;
  bb.grad_sparse_weight = c.has_sparse ? gsw.data() : nullptr;
  sspn::propagate_backward<double>(c, bb, 2);
  auto loss = [&](const Inputs& v) {
    const auto o = run_forward(c, v, 1);
    double l = 0;
    for (size_t i = 0; i < o.size(); ++i) l += g[i] * o[i];
    return l;
  };
  auto fd = [&](std::vector<double> Inputs::* field, size_t i) {
    Inputs p = in, m = in;
    const double h = 1e-6;
    (p.*field)[i] += h;
    (m.*field)[i] -= h;
    return (loss(p) - loss(m)) / (2 * h);
  };
  for (size_t i = 0; i < in.x.size(); i += 7) expect_close(gx[i], fd(&Inputs::x, i), 1e-6, "grad_x", id);
  for (size_t i = 0; i < in.a.size(); i += 11) expect_close(ga[i], fd(&Inputs::a, i), 1e-6, "grad_affinity", id);
  if (c.has_confidence)
    for (size_t i = 0; i < in.q.size(); i += 5) expect_close(gq[i], fd(&Inputs::q, i), 1e-6, "grad_confidence", id);
  if (c.has_sparse) {
    for (size_t i = 0; i < in.s.size(); i += 5) expect_close(gs[i], fd(&Inputs::s, i), 1e-6, "grad_sparse", id);
    for (size_t i = 0; i < in.sw.size(); i += 5)
      expect_close(gsw[i], fd(&Inputs::sw, i), 1e-6, "grad_sparse_weight", id);
  }
}

}  // namespace

int main() {
  int id = 0;
  for (int k : {3, 5})
    for (int d : {1, 2})
      for (int variant = 0; variant < 4; ++variant) {
        PropagateConfig c;
        c.batch = 2;
        c.channels = 1 + variant % 2;
        c.height = 11;
        c.width = 9;
        c.kernel_size = k;
        c.dilation = d;
        c.iterations = 3 + variant;
        c.affinity_channels = variant % 2 ? k * k : k * k - 1;
        c.center = variant == 2 ? sspn::Center::Initial : sspn::Center::Current;
        c.padding = variant >= 2 ? sspn::Padding::Replicate : sspn::Padding::Zeros;
        c.inject = variant == 1 ? sspn::Inject::Before : sspn::Inject::After;
        c.has_confidence = variant != 3;
        c.has_sparse = variant != 0;
        check_case(c, id++);
      }
  PropagateConfig bad;
  bad.kernel_size = 4;
  if (sspn::validate(bad).empty()) {
    std::printf("FAIL: kernel_size 4 accepted\n");
    ++failures;
  }
  std::printf("%d cases, %d failures\n", id, failures);
  return failures == 0 ? 0 : 1;
}
