#pragma once
// CUDA backend of ReorientBot's scorer MLP over candidate rows (plain C++ interface). The
// first layer's per-block terms are computed on the host (they are tiny); the GPU forms each
// row, runs the 128 x 128 layers with cuBLAS and applies the heads.

#include <cstdint>

namespace pilekit {
namespace cuda {

/// Host arrays in and out. pose_terms P x 128 (scene + object + bias already added), grasp_terms
/// G x 128, w2/w3 128 x 128, head_w outs x 128; out gets P*G x outs (row r = p*G + g), with a
/// sigmoid on the first `sigmoid_outs` columns.
void scorer_mlp(int device, const float* pose_terms, std::int64_t P, const float* grasp_terms,
                std::int64_t G, const float* w2, const float* b2, const float* w3, const float* b3,
                const float* head_w, const float* head_b, int outs, int sigmoid_outs, float* out);

}  // namespace cuda
}  // namespace pilekit
