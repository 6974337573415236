// What a PropagateConfig (propagate.h) allows and needs, apart from the kernels: validate, which
// the bindings run on every configuration before a kernel sees it, and the size of the buffer
// of saved states.
#include "propagate/propagate.h"

#include <string>

#include "common/reach.h"

namespace sspn {

std::string validate(const PropagateConfig& cfg) {
  if (cfg.batch < 0 || cfg.channels < 0 || cfg.height < 0 || cfg.width < 0) return "shape must be non-negative";
  if (cfg.kernel_size < 1 || cfg.kernel_size % 2 == 0 || cfg.kernel_size > kMaxKernel)
    return "kernel_size must be odd and in [1, " + std::to_string(kMaxKernel) + "], got " +
           std::to_string(cfg.kernel_size);
  if (cfg.dilation < 1) return "dilation must be >= 1, got " + std::to_string(cfg.dilation);
  if (cfg.iterations < 0) return "iterations must be >= 0, got " + std::to_string(cfg.iterations);
  const std::string reach = validate_reach(cfg.kernel_size, cfg.dilation, cfg.height, cfg.width);
  if (!reach.empty()) return reach;
  const int kk = cfg.kernel_size * cfg.kernel_size;
  if (cfg.affinity_channels != kk - 1 && cfg.affinity_channels != kk)
    return "affinity has " + std::to_string(cfg.affinity_channels) + " channels, expected " + std::to_string(kk - 1) +
           " or " + std::to_string(kk);
  return "";
}

int64_t state_elements(const PropagateConfig& cfg) {
  return static_cast<int64_t>(cfg.iterations) * cfg.batch * cfg.channels * cfg.height * cfg.width;
}

}  // namespace sspn
