// Lane-generic arithmetic of the networks' LayerNorm (biased variance, as PyTorch): templates on
// the lane type V (float, or a SIMD vector with arithmetic operators) and the primitives of
// kernels/lanes.hpp. Deliberately no include guard and no namespace, like collision_lanes.inc:
// kernels/network.hpp includes it into pilekit::kernels, where layer_norm_row (the CPU's
// row-major layers, the CUDA Q-network, the scalar references) is built from it, and the CPU's
// lanes-as-actions Q-network (backends/cpu/qnet_lanes_cpu.cpp) includes it once more inside each
// Highway target namespace, after backends/cpu/hwy_lanes.inc. Without FMA contraction (library
// build flag) a lane of the vector form rounds like the scalar form.

/// Mean of n values from their sum (n as a lane).
template <typename V>
PK_HD V ln_mean(V sum, V n) {
  return sum / n;
}
/// The running sum of squared deviations from the mean, plus value x.
template <typename V>
PK_HD V ln_add_sq_dev(V acc, V x, V mean) {
  return acc + (x - mean) * (x - mean);
}
/// 1 / sqrt(variance + eps), the variance being the sum of squared deviations over n.
template <typename V>
PK_HD V ln_inv_std(V sum_sq_dev, V n, V eps, V one) {
  return one / lane_sqrt(sum_sq_dev / n + eps);
}
/// The normalised value, scaled and shifted: (x - mean) * inv_std * gamma + beta.
template <typename V>
PK_HD V ln_apply(V x, V mean, V inv_std, V gamma, V beta) {
  return (x - mean) * inv_std * gamma + beta;
}
