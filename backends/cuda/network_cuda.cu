// CUDA backend of the scorer MLP: rows formed from the split first layer by a grid-stride
// kernel, the hidden layers by cublasSgemm, bias/ReLU/sigmoid by the kernels/network.hpp math.
// Rows are processed in chunks so that memory stays bounded for any row count.

#include <cublas_v2.h>

#include <algorithm>
#include <string>

#include "backends/cuda/cuda_check.cuh"
#include "backends/cuda/network_cuda.hpp"
#include "backends/cuda/parallel_for.cuh"
#include "kernels/network.hpp"

namespace pilekit {
namespace cuda {
namespace {

constexpr int kHidden = 128;
constexpr std::int64_t kChunkRows = 1 << 18;

void check_cublas(cublasStatus_t s, const char* what) {
  if (s != CUBLAS_STATUS_SUCCESS)
    throw Error(
        s == CUBLAS_STATUS_ALLOC_FAILED ? ErrorCode::kOutOfMemory : ErrorCode::kBackendError,
        std::string(what) + " failed with cuBLAS status " + std::to_string(int(s)));
}
#define PK_CUBLAS_CHECK(expr) check_cublas((expr), #expr)

struct Cublas {
  cublasHandle_t h = nullptr;
  Cublas() {
    PK_CUBLAS_CHECK(cublasCreate(&h));
    // Plain FP32 (no TF32 tensor-core rounding), to stay within 1e-4 of the CPU. (The handle is
    // destroyed when this fails: the destructor does not run for a throwing constructor.)
    const cublasStatus_t s = cublasSetMathMode(h, CUBLAS_DEFAULT_MATH);
    if (s != CUBLAS_STATUS_SUCCESS) {
      (void)cublasDestroy(h);
      PK_CUBLAS_CHECK(s);
    }
  }
  // (a failed destroy's status dropped, and the runtime error its frees may have left pending
  // cleared, so that the next launch check does not report it as its own; found by a review)
  ~Cublas() {
    if (cublasDestroy(h) != CUBLAS_STATUS_SUCCESS) (void)cudaGetLastError();
  }
};

// Y (m x n, row-major) = X (m x k) W^T with W n x k row-major: column-major Y^T = W X^T.
void gemm_bt(cublasHandle_t h, std::int64_t m, int n, int k, const float* X, const float* W,
             float* Y) {
  const float one = 1.0f, zero = 0.0f;
  PK_CUBLAS_CHECK(cublasSgemm(h, CUBLAS_OP_T, CUBLAS_OP_N, n, static_cast<int>(m), k, &one, W, k, X,
                              k, &zero, Y, n));
}

}  // namespace

void scorer_mlp(int device, const float* pose_terms, std::int64_t P, const float* grasp_terms,
                std::int64_t G, const float* w2, const float* b2, const float* w3, const float* b3,
                const float* head_w, const float* head_b, int outs, int sigmoid_outs, float* out) {
  DeviceGuard guard(device);
  const std::size_t H = kHidden;
  DeviceFloats d_pt(P * H), d_gt(G * H), d_w2(H * H), d_b2(H), d_w3(H * H), d_b3(H), d_hw(outs * H),
      d_hb(outs);
  d_pt.upload(pose_terms, P * H);
  d_gt.upload(grasp_terms, G * H);
  d_w2.upload(w2, H * H);
  d_b2.upload(b2, H);
  d_w3.upload(w3, H * H);
  d_b3.upload(b3, H);
  d_hw.upload(head_w, outs * H);
  d_hb.upload(head_b, outs);
  const std::int64_t rows = P * G;
  const std::int64_t chunk = std::min(rows, kChunkRows);
  DeviceFloats h1(chunk * H), h2(chunk * H), o(chunk * outs);
  Cublas blas;
  const float* pt = d_pt.ptr;
  const float* gt = d_gt.ptr;
  for (std::int64_t r0 = 0; r0 < rows; r0 += chunk) {
    const std::int64_t m = std::min(chunk, rows - r0);
    float* a = h1.ptr;
    float* b = h2.ptr;
    parallel_for(m * kHidden, [=] __device__(std::int64_t i) {
      const std::int64_t r = r0 + i / kHidden, j = i % kHidden;
      a[i] = kernels::relu(pt[(r / G) * kHidden + j] + gt[(r % G) * kHidden + j]);
    });
    gemm_bt(blas.h, m, kHidden, kHidden, a, d_w2.ptr, b);
    const float* bb2 = d_b2.ptr;
    parallel_for(m * kHidden,
                 [=] __device__(std::int64_t i) { b[i] = kernels::relu(b[i] + bb2[i % kHidden]); });
    gemm_bt(blas.h, m, kHidden, kHidden, b, d_w3.ptr, a);
    const float* bb3 = d_b3.ptr;
    parallel_for(m * kHidden,
                 [=] __device__(std::int64_t i) { a[i] = kernels::relu(a[i] + bb3[i % kHidden]); });
    float* y = o.ptr;
    gemm_bt(blas.h, m, outs, kHidden, a, d_hw.ptr, y);
    const float* hb = d_hb.ptr;
    parallel_for(m * outs, [=] __device__(std::int64_t i) {
      const int c = static_cast<int>(i % outs);
      const float v = y[i] + hb[c];
      y[i] = c < sigmoid_outs ? kernels::sigmoid(v) : v;
    });
    PK_CUDA_CHECK(cudaMemcpy(out + r0 * outs, y, m * outs * sizeof(float), cudaMemcpyDeviceToHost));
  }
}

}  // namespace cuda
}  // namespace pilekit
