// The row schedule of the propagation kernels, shared by the forward and the backward's sweep.
//
// Wavefront groups. A pass over memory per iteration would read the affinity (K planes) once
// per step; here each thread sweeps its band of rows once for m consecutive steps, step j
// trailing step j-1 by the reach dd = d*(k//2) rows, so the affinity rows are still in L2 when
// the later steps reach them and the intermediate states live in small ring buffers. A band's
// edges recompute dd*(m-j) rows of its neighbours at step j (the halo) instead of waiting for
// them: identical arithmetic, so results do not depend on the banding.
#pragma once

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <vector>

#include "common/parallel_for.h"
#include "propagate/geometry.h"
#include "propagate/scratch.h"

namespace sspn {

// Rows of one state (C channels): either a full (C,H,W) slice or a ring of `ring_rows` rows.
template <typename T>
struct RowSource {
  const T* full = nullptr;        // batch slice (C,H,W), or null for the ring
  const T* ring = nullptr;        // (ring_rows, C, W)
  const int32_t* slot = nullptr;  // slot[r]: the ring row that holds image row r (r % ring_rows)
  int64_t C = 0, P = 0, W = 0;
  const T* row(int64_t ch, int64_t r) const { return full ? full + ch * P + r * W : ring + (slot[r] * C + ch) * W; }
  // Distance between channels of one row: row(ch, r) == row(0, r) + ch * channel_stride().
  int64_t channel_stride() const { return full ? P : W; }
};

struct Band {
  int64_t b, r0, r1;  // batch index and own rows [r0, r1)
};

// Bands per image so that B*bands >= threads (every thread gets work when B is small).
inline int64_t bands_per_image(int64_t B, int64_t H, int num_threads) {
  const int64_t want = (std::max(num_threads, 1) + B - 1) / B;
  return std::max<int64_t>(1, std::min<int64_t>(want, H));
}

// How many steps one sweep fuses: as many as keep the rows between the leading and trailing
// step within ~1 MiB (a share of L2), and the halo under half a band.
inline int group_steps(const Geometry& g, int64_t dd, int64_t band_rows, int remaining, size_t elem,
                       int planes_per_row) {
  if (dd == 0) return remaining;
  const double row_bytes = static_cast<double>(g.W) * elem * planes_per_row;
  const int64_t window = std::max<int64_t>(1, static_cast<int64_t>((1 << 20) / row_bytes));
  int64_t m = 1 + (window - 1) / dd;
  m = std::min<int64_t>(m, 1 + band_rows / (2 * dd));
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(m, remaining)));
}

// Sweeps band `band` through m levels. level_row(j, r, in, out, out_stride, own) computes row r
// of level j (0-based) from level j-1 (`in`; level 0 reads `first`) into out[ch*out_stride+col].
// Level m-1 writes own rows into `last` (batch slice, (C,H,W)); others into rings.
template <typename T, typename LevelRow>
void sweep_band(const Geometry& g, const Band& band, int m, int64_t dd, const T* first, T* last, LevelRow&& level_row) {
  const int64_t W = g.W, C = g.C, P = g.P, H = g.H;
  const int64_t ring_rows = 2 * dd + 1;
  std::vector<T>& rings = scratch<T, kRings>(static_cast<size_t>(std::max(m - 1, 0) * ring_rows * C * W));
  auto ring_of = [&](int j) { return rings.data() + j * ring_rows * C * W; };
  // The ring row of each image row, looked up rather than divided for: a row kernel finds a
  // dozen rows of its input, and at small widths the divisions cost as much as its arithmetic.
  std::vector<int32_t>& slot = scratch<int32_t, kRingSlots>(static_cast<size_t>(H));
  for (int64_t r = 0; r < H; ++r) slot[r] = static_cast<int32_t>(r % ring_rows);
  const int64_t r_first = band.r0 - (m - 1) * dd, r_last = band.r1 - 1 + (m - 1) * dd;
  for (int64_t R = r_first; R <= r_last; ++R) {
    for (int j = 0; j < m; ++j) {
      const int64_t r = R - j * dd;
      const int64_t lo = std::max<int64_t>(0, band.r0 - (m - 1 - j) * dd);
      const int64_t hi = std::min<int64_t>(H, band.r1 + (m - 1 - j) * dd);
      if (r < lo || r >= hi) continue;
      RowSource<T> in;
      in.C = C, in.P = P, in.W = W, in.slot = slot.data();
      if (j == 0) in.full = first;
      else in.ring = ring_of(j - 1);
      const bool own = r >= band.r0 && r < band.r1;
      if (j == m - 1) level_row(j, r, in, last + r * W, P, own);
      else level_row(j, r, in, ring_of(j) + slot[r] * C * W, W, own);
    }
  }
}

// Runs fn(band) for every band of every image, the bands spread over the threads.
template <typename Fn>
void for_each_band(const Geometry& g, int64_t bpi, int64_t band_rows, int num_threads, Fn&& fn) {
  parallel_for(g.B * bpi, num_threads, [&](int64_t begin, int64_t end) {
    for (int64_t item = begin; item < end; ++item) {
      Band band{item / bpi, (item % bpi) * band_rows, 0};
      band.r1 = std::min<int64_t>(g.H, band.r0 + band_rows);
      if (band.r0 < band.r1) fn(band);
    }
  });
}

// The sizes of the fused groups that cover `steps` steps, in order.
inline std::vector<int> plan_groups(const Geometry& g, int64_t dd, int64_t band_rows, int steps, size_t elem,
                                    int planes) {
  std::vector<int> out;
  for (int done = 0; done < steps;) {
    out.push_back(group_steps(g, dd, band_rows, steps - done, elem, planes));
    done += out.back();
  }
  return out;
}

}  // namespace sspn
