// Laplace hole filling of heightmaps: enclosed empty regions get the harmonic interpolation of
// their observed rim, from one sparse SPD solve (SuiteSparse CHOLMOD, supernodal Cholesky).

#include <cholmod.h>

#include <cmath>
#include <limits>
#include <new>
#include <string>
#include <vector>

#include "api/src/validate.hpp"
#include "pilekit/heightmap.hpp"

namespace pilekit {

namespace {

// Owns a cholmod_common and the objects made with it, so every exit path frees them.
struct Cholmod {
  cholmod_common c;
  cholmod_triplet* T = nullptr;
  cholmod_sparse* A = nullptr;
  cholmod_dense* b = nullptr;
  cholmod_dense* x = nullptr;
  cholmod_factor* L = nullptr;
  Cholmod() {
    cholmod_start(&c);
    c.print = 0;  // report through pilekit::Error, never on stderr
  }
  ~Cholmod() {
    if (x) cholmod_free_dense(&x, &c);
    if (b) cholmod_free_dense(&b, &c);
    if (L) cholmod_free_factor(&L, &c);
    if (A) cholmod_free_sparse(&A, &c);
    if (T) cholmod_free_triplet(&T, &c);
    cholmod_finish(&c);
  }
  void check(const void* result, const char* step) {
    if (!result || c.status < CHOLMOD_OK)
      detail::fail(
          c.status == CHOLMOD_OUT_OF_MEMORY ? ErrorCode::kOutOfMemory
          : c.status == CHOLMOD_TOO_LARGE
              ? ErrorCode::kResourceLimit  // (its int indices: the factor's fill-in)
              : ErrorCode::kBackendError,
          std::string("fill_heightmap_holes: CHOLMOD ") + step + " failed (status " +
              detail::str(c.status) + ")");
  }
};

}  // namespace

namespace {
std::int64_t fill_holes(ImageView<float> height, ImageView<const std::uint8_t> observed);
}  // namespace

std::int64_t fill_heightmap_holes(ImageView<float> height, ImageView<const std::uint8_t> observed) {
  try {
    return fill_holes(height, observed);
  } catch (const std::bad_alloc&) {  // (the heights are written last: unchanged)
    detail::fail(ErrorCode::kOutOfMemory,
                 "fill_heightmap_holes: out of memory for the " + std::to_string(height.shape[0]) +
                     " x " + std::to_string(height.shape[1]) + " grid's system; height unchanged");
  }
}

namespace {
std::int64_t fill_holes(ImageView<float> height, ImageView<const std::uint8_t> observed) {
  detail::check_view(height, "height");
  detail::check_view(observed, "observed");
  detail::check_shape(observed, height.shape[0], height.shape[1], "observed");
  if (!height.device.is_cpu())
    detail::fail(ErrorCode::kUnsupported,
                 "fill_heightmap_holes runs on host views; height is on " + height.device.str());
  detail::check_device(observed, height.device, "observed");

  const std::int64_t rows = height.shape[0], cols = height.shape[1];
  auto obs = [&](std::int64_t r, std::int64_t c) {
    return observed.data[r * observed.strides[0] + c * observed.strides[1]] != 0;
  };
  auto h = [&](std::int64_t r, std::int64_t c) -> float& {
    return height.data[r * height.strides[0] + c * height.strides[1]];
  };

  // Unknown index of every enclosed empty cell (-1 otherwise): flood the empty regions that touch
  // the border first; whatever empty cell is left is enclosed.
  std::vector<std::int64_t> unknown(static_cast<std::size_t>(rows * cols), -1);
  std::vector<std::uint8_t> outside(static_cast<std::size_t>(rows * cols), 0);
  std::vector<std::int64_t> stack;
  auto push = [&](std::int64_t r, std::int64_t c) {
    if (r < 0 || c < 0 || r >= rows || c >= cols) return;
    const std::int64_t i = r * cols + c;
    if (outside[i] || obs(r, c)) return;
    outside[i] = 1;
    stack.push_back(i);
  };
  for (std::int64_t c = 0; c < cols; ++c) push(0, c), push(rows - 1, c);
  for (std::int64_t r = 0; r < rows; ++r) push(r, 0), push(r, cols - 1);
  while (!stack.empty()) {
    const std::int64_t i = stack.back();
    stack.pop_back();
    const std::int64_t r = i / cols, c = i % cols;
    push(r - 1, c), push(r + 1, c), push(r, c - 1), push(r, c + 1);
  }
  std::int64_t m = 0;
  for (std::int64_t r = 0; r < rows; ++r)
    for (std::int64_t c = 0; c < cols; ++c)
      if (!obs(r, c) && !outside[r * cols + c]) unknown[r * cols + c] = m++;
  if (m == 0) return 0;
  // CHOLMOD's int interface: the triplet holds up to 3 m entries
  if (m > std::numeric_limits<int>::max() / 3)
    detail::fail(ErrorCode::kResourceLimit, "fill_heightmap_holes: " + std::to_string(m) +
                                                " hole cells (limit " +
                                                std::to_string(std::numeric_limits<int>::max() / 3) +
                                                "); height unchanged");

  // 5-point Laplacian over the unknowns, known neighbours moved to the right-hand side. Enclosed
  // cells never touch the border, so each has 4 neighbours and the matrix is SPD.
  Cholmod ch;
  ch.T = cholmod_allocate_triplet(m, m, 3 * m, -1 /* lower triangle */, CHOLMOD_REAL, &ch.c);
  ch.check(ch.T, "allocate_triplet");
  ch.b = cholmod_zeros(m, 1, CHOLMOD_REAL, &ch.c);
  ch.check(ch.b, "zeros");
  int* Ti = static_cast<int*>(ch.T->i);
  int* Tj = static_cast<int*>(ch.T->j);
  double* Tx = static_cast<double*>(ch.T->x);
  double* bx = static_cast<double*>(ch.b->x);
  std::size_t nz = 0;
  const std::int64_t dr[4] = {-1, 1, 0, 0}, dc[4] = {0, 0, -1, 1};
  for (std::int64_t r = 0; r < rows; ++r) {
    for (std::int64_t c = 0; c < cols; ++c) {
      const std::int64_t k = unknown[r * cols + c];
      if (k < 0) continue;
      Ti[nz] = static_cast<int>(k), Tj[nz] = static_cast<int>(k), Tx[nz] = 4.0, ++nz;
      for (int n = 0; n < 4; ++n) {
        const std::int64_t rr = r + dr[n], cc = c + dc[n];
        const std::int64_t j = unknown[rr * cols + cc];
        if (j < 0) {
          const float v = h(rr, cc);
          if (!std::isfinite(v))  // it would make the whole hole NaN
            detail::fail(ErrorCode::kInvalidArgument,
                         "fill_heightmap_holes: height(" + std::to_string(rr) + ", " +
                             std::to_string(cc) +
                             "), an observed cell at a hole's rim, is not finite; height "
                             "unchanged");
          bx[k] += v;
        } else if (j < k) {
          Ti[nz] = static_cast<int>(k), Tj[nz] = static_cast<int>(j), Tx[nz] = -1.0, ++nz;
        }
      }
    }
  }
  ch.T->nnz = nz;
  ch.A = cholmod_triplet_to_sparse(ch.T, nz, &ch.c);
  ch.check(ch.A, "triplet_to_sparse");
  ch.L = cholmod_analyze(ch.A, &ch.c);
  ch.check(ch.L, "analyze");
  if (!cholmod_factorize(ch.A, ch.L, &ch.c) || ch.c.status != CHOLMOD_OK)
    ch.check(nullptr, "factorize");
  ch.x = cholmod_solve(CHOLMOD_A, ch.L, ch.b, &ch.c);
  ch.check(ch.x, "solve");
  const double* x = static_cast<const double*>(ch.x->x);
  for (std::int64_t r = 0; r < rows; ++r)
    for (std::int64_t c = 0; c < cols; ++c)
      if (unknown[r * cols + c] >= 0) h(r, c) = static_cast<float>(x[unknown[r * cols + c]]);
  return m;
}
}  // namespace

}  // namespace pilekit
