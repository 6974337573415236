// The forward of small images on padded planes (docs/design.md, "Small images").
//
// On a small image the row kernels (forward.cpp) spend most of their time setting up rows and
// handling the border columns, not computing: an 8x8 step is 8 rows of 6 interior columns. Here
// the whole image is one run of pixels instead: every plane the step reads is copied once per
// call into a frame with d*(k//2) pixels of padding on each side (zeros, or the border values
// with replicate padding), so that every neighbour of every pixel is a fixed offset away in one
// flat buffer, and a step is one vector loop over the image's pixels from the first to the last
// (the pad columns between rows are computed too, and restored afterwards).
#pragma once

#include <cstdint>

#include "propagate/propagate.h"

namespace sspn {

// Which forward propagate_forward runs. Auto: the padded one for small frames, a property of
// the shape and options alone (never of the thread count), so a configuration always gives the
// same bits. Rows or Padded force one (wherever the padded frame can be allocated), so that the
// tests can hold both to the reference on the same cases and the benchmarks can time both.
enum class ForwardPath { Auto = 0, Rows = 1, Padded = 2 };
void set_forward_path(ForwardPath path);
ForwardPath forward_path();

// Whether propagate_forward takes the padded path for this configuration, under forward_path().
bool padded_forward_fits(const PropagateConfig& cfg);

template <typename T>
void padded_forward(const PropagateConfig& cfg, const ForwardBuffers<T>& buf, int num_threads);

}  // namespace sspn
