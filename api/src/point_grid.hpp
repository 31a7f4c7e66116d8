// Exact nearest-neighbour queries over a fixed point set through a uniform grid (counting sort of
// the points into cells, then a search of the cells that meet a box around the query, the box
// bounded by a known candidate's distance or grown until no unseen cell can hold a closer point).
// Results equal a brute-force scan, ties included: among equally distant points the smallest
// index wins, and k-nearest lists are ordered by (squared distance, index) like a partial_sort of
// (d2, index) pairs. Header-only, internal.
#pragma once

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <utility>
#include <vector>

namespace pilekit::detail {

class PointGrid {
 public:
  using Vec3 = Eigen::Vector3d;

  /// `points` must outlive the grid. `cell` is a hint (m); <= 0 picks one from the density.
  explicit PointGrid(const std::vector<Vec3>& points, double cell = 0) : pts_(&points) {
    const std::size_t n = points.size();
    lo_ = Vec3::Zero();
    Vec3 hi = Vec3::Zero();
    if (n > 0) {
      lo_ = points[0];
      hi = points[0];
      for (const Vec3& p : points) lo_ = lo_.cwiseMin(p), hi = hi.cwiseMax(p);
    }
    const Vec3 ext = (hi - lo_).cwiseMax(Vec3::Constant(1e-9));
    if (!(cell > 0)) {
      // about 4 points per occupied cell for points on a surface: area ~ n * spacing^2
      const double area = ext.x() * ext.y() + ext.y() * ext.z() + ext.x() * ext.z();
      cell = std::sqrt(4.0 * area / std::max<std::size_t>(n, 1));
    }
    cell = std::max(cell, ext.maxCoeff() / 256.0);  // at most 257 cells per axis
    cell_ = std::max(cell, 1e-9);
    inv_cell_ = 1.0 / cell_;
    for (int a = 0; a < 3; ++a) dim_[a] = static_cast<int>(std::floor(ext[a] / cell_)) + 1;
    const std::size_t cells = static_cast<std::size_t>(dim_[0]) * dim_[1] * dim_[2];
    start_.assign(cells + 1, 0);
    std::vector<std::uint32_t> cell_of(n);
    for (std::size_t i = 0; i < n; ++i) {
      int c[3];
      cell_coords(points[i], c);
      cell_of[i] = static_cast<std::uint32_t>(flat(c[0], c[1], c[2]));
      ++start_[cell_of[i] + 1];
    }
    for (std::size_t c = 0; c < cells; ++c) start_[c + 1] += start_[c];
    order_.resize(n);
    std::vector<std::uint32_t> fill(start_.begin(), start_.end() - 1);
    for (std::size_t i = 0; i < n; ++i)  // increasing index within each cell
      order_[fill[cell_of[i]]++] = static_cast<std::uint32_t>(i);
    sorted_.resize(n);  // the points in cell order: a cell's points are adjacent in memory
    for (std::size_t s = 0; s < n; ++s) sorted_[s] = points[order_[s]];
  }

  /// Nearest point within `max_d2` (squared, m^2; infinity = unbounded): (index, d2), or
  /// (-1, infinity) when none. A query whose cell holds a point starts from that point (the
  /// box search of the hinted overload); others grow a box from one cell.
  std::pair<std::int64_t, double> nearest(
      const Vec3& q, double max_d2 = std::numeric_limits<double>::infinity()) const {
    if (pts_->empty()) return {-1, std::numeric_limits<double>::infinity()};
    if (!q.allFinite()) return box_nearest(q, max_d2);  // (which scans every point)
    int c[3];
    cell_coords(q, c);
    if (c[0] >= 0 && c[1] >= 0 && c[2] >= 0 && c[0] < dim_[0] && c[1] < dim_[1] && c[2] < dim_[2]) {
      // the closest point of q's own cell bounds the search
      const std::size_t f = flat(c[0], c[1], c[2]);
      std::int64_t hint = -1;
      double hd = std::numeric_limits<double>::infinity();
      for (std::uint32_t s = start_[f]; s < start_[f + 1]; ++s) {
        const double d = (sorted_[s] - q).squaredNorm();
        if (d < hd) hd = d, hint = order_[s];
      }
      if (hint >= 0) return nearest(q, hint, max_d2);
    }
    return box_nearest(q, max_d2);
  }

  /// nearest() with a candidate `hint` (a point index, e.g. the previous ICP iteration's match):
  /// the same result, ties included. The hint's distance bounds the search to the cells that meet
  /// the box of that radius around q (a few cells when the hint is close); far hints and
  /// hint < 0 fall back to nearest().
  std::pair<std::int64_t, double> nearest(
      const Vec3& q, std::int64_t hint,
      double max_d2 = std::numeric_limits<double>::infinity()) const {
    if (hint < 0 || hint >= static_cast<std::int64_t>(pts_->size())) return nearest(q, max_d2);
    std::int64_t best = hint;
    double bd = ((*pts_)[hint] - q).squaredNorm();
    // Every point with d2 <= min(bd, max_d2) lies in the box of that radius (box_cells).
    const double r2 = std::min(bd, max_d2);
    if (!(r2 < std::numeric_limits<double>::infinity())) return box_nearest(q, max_d2);
    int c0[3], c1[3];
    if (!box_cells(q, std::sqrt(r2), c0, c1, nullptr)) {
      // the box misses the grid: only the hint can be in range
      if (bd > max_d2) return {-1, std::numeric_limits<double>::infinity()};
      return {best, bd};
    }
    const std::int64_t cells =
        std::int64_t{c1[0] - c0[0] + 1} * (c1[1] - c0[1] + 1) * (c1[2] - c0[2] + 1);
    if (cells > 64) return box_nearest(q, max_d2);  // a wide box: grow from one cell instead
    if (bd > max_d2) best = -1, bd = std::numeric_limits<double>::infinity();
    for_each_slot(c0, c1, [&](std::uint32_t s) {
      const double d = (sorted_[s] - q).squaredNorm();
      if (d > bd) return;
      const std::uint32_t idx = order_[s];
      if (d < bd || static_cast<std::int64_t>(idx) < best) bd = d, best = idx;
    });
    if (bd > max_d2) return {-1, std::numeric_limits<double>::infinity()};
    return {best, bd};
  }

  /// The k nearest points (k clipped to the point count), ordered by (d2, index).
  void knn(const Vec3& q, int k, std::vector<std::pair<double, std::uint32_t>>& out) const {
    out.clear();
    k = static_cast<int>(
        std::min<std::size_t>(static_cast<std::size_t>(std::max(k, 0)), pts_->size()));
    if (k == 0) return;
    auto every_point = [&] {
      out.clear();
      for (std::uint32_t sl = 0; sl < sorted_.size(); ++sl)
        out.emplace_back((sorted_[sl] - q).squaredNorm(), order_[sl]);
    };
    auto keep_k = [&] {  // the k smallest (pairs are distinct: indices differ), in order
      std::nth_element(out.begin(), out.begin() + (k - 1), out.end());
      out.resize(k);
      std::sort(out.begin(), out.end());
    };
    if (!q.allFinite()) {
      // no box; every distance is inf (or NaN), so (d2, index) order is index order
      for (std::uint32_t i = 0; i < static_cast<std::uint32_t>(k); ++i)
        out.emplace_back(((*pts_)[i] - q).squaredNorm(), i);
      return;
    }
    // Every point within w of q lies in the cells that meet the (widened) box of radius w around
    // q: when k of them are within w, no point outside can be closer or tied. w starts near the
    // k-th neighbour's distance at the grid's design density (about 4 points per occupied cell
    // of a surface) and doubles until that holds or the box covers the grid. The candidates are
    // ordered by (d2, index), as a partial_sort of every point would order them.
    for (double w = cell_ * std::max(1.0, 0.6 * std::sqrt(static_cast<double>(k)));; w *= 2) {
      out.clear();
      int c0[3], c1[3];
      bool all = false;
      const double w2 = w * w;
      if (box_cells(q, w, c0, c1, &all)) {
        // slots of the box, then a branch-free filter of them
        std::size_t slots = 0;
        for (int i = c0[0]; i <= c1[0]; ++i)
          for (int j = c0[1]; j <= c1[1]; ++j) {
            const std::size_t f = flat(i, j, c0[2]);
            slots += start_[f + (c1[2] - c0[2]) + 1] - start_[f];
          }
        out.resize(slots);
        std::size_t n = 0;
        for_each_slot(c0, c1, [&](std::uint32_t sl) {
          const double d = (sorted_[sl] - q).squaredNorm();
          out[n] = {d, order_[sl]};
          n += d <= w2;  // the k nearest are within w
        });
        out.resize(n);
      }
      const bool done = out.size() >= static_cast<std::size_t>(k);
      if (!done && !all && w < std::numeric_limits<double>::max() / 4) continue;
      if (!done) every_point();  // the box holds every point (or cannot grow): take them all
      keep_k();
      return;
    }
  }

 private:
  /// The cells that meet the box of radius w around q, clipped to the grid, in c0..c1; false
  /// when the box misses the grid (or q is not finite). The radius is widened so that rounding
  /// cannot drop a point at exactly distance w: these bounds multiply by 1 / cell where the points'
  /// cells were found by a division. Bounds are clamped before the conversion to int (a box that
  /// misses a grid of tiny cells can lie far beyond the int range). *all (optional): the box covers
  /// every cell.
  bool box_cells(const Vec3& q, double w, int c0[3], int c1[3], bool* all) const {
    if (all) *all = false;
    if (!q.allFinite()) return false;  // no finite point is near
    const double r = w * (1 + 1e-9) + 1e-6 * cell_ +
                     1e-12 * (q.cwiseAbs().maxCoeff() + lo_.cwiseAbs().maxCoeff());
    bool hit = true, every = true;
    for (int a = 0; a < 3; ++a) {
      const double x0 = std::floor((q[a] - r - lo_[a]) * inv_cell_);
      const double x1 = std::floor((q[a] + r - lo_[a]) * inv_cell_);
      if (x1 < 0 || x0 > dim_[a] - 1) hit = false;
      every = every && x0 <= 0 && x1 >= dim_[a] - 1;
      c0[a] = static_cast<int>(std::clamp(x0, 0.0, static_cast<double>(dim_[a] - 1)));
      c1[a] = static_cast<int>(std::clamp(x1, 0.0, static_cast<double>(dim_[a] - 1)));
    }
    if (all) *all = every;
    return hit;
  }

  /// Calls f(slot) for the slots of the cells c0..c1: the cells of one (i, j) row are adjacent
  /// in the cell order, so each row is one run of slots.
  template <class F>
  void for_each_slot(const int c0[3], const int c1[3], F&& f) const {
    for (int i = c0[0]; i <= c1[0]; ++i)
      for (int j = c0[1]; j <= c1[1]; ++j) {
        const std::size_t b = flat(i, j, c0[2]);
        const std::uint32_t e = start_[b + (c1[2] - c0[2]) + 1];
        for (std::uint32_t sl = start_[b]; sl < e; ++sl) f(sl);
      }
  }

  /// Nearest point within max_d2 by growing boxes: every point within w of q lies in the cells
  /// that meet the (widened) box of radius w, so once the best point found is within w (or w
  /// reaches the cap, or the box holds every point) it is the answer; w starts at one cell.
  std::pair<std::int64_t, double> box_nearest(const Vec3& q, double max_d2) const {
    std::int64_t best = -1;
    double bd = std::numeric_limits<double>::infinity();
    auto scan_all = [&] {
      for (std::uint32_t sl = 0; sl < sorted_.size(); ++sl) {
        const double d = (sorted_[sl] - q).squaredNorm();
        const std::int64_t idx = order_[sl];
        if (d < bd || (d == bd && idx < best)) bd = d, best = idx;
      }
    };
    if (!q.allFinite()) {
      scan_all();
    } else {
      for (double w = cell_;; w *= 2) {
        int c0[3], c1[3];
        bool all = false;
        if (box_cells(q, w, c0, c1, &all)) {
          bd = std::numeric_limits<double>::infinity(), best = -1;
          for_each_slot(c0, c1, [&](std::uint32_t sl) {
            const double d = (sorted_[sl] - q).squaredNorm();
            if (d > bd) return;
            const std::int64_t idx = order_[sl];
            if (d < bd || idx < best) bd = d, best = idx;
          });
        }
        const double w2 = w * w;
        if (all || bd <= w2 || w2 > max_d2) break;
        if (!(w < std::numeric_limits<double>::max() / 4)) {
          scan_all();
          break;
        }
      }
    }
    if (bd > max_d2) return {-1, std::numeric_limits<double>::infinity()};
    return {best, bd};
  }

  void cell_coords(const Vec3& p, int c[3]) const {
    for (int a = 0; a < 3; ++a) {
      const double x = std::floor((p[a] - lo_[a]) / cell_);
      c[a] = static_cast<int>(std::clamp(x, -1e9, 1e9));
    }
  }
  std::size_t flat(int i, int j, int k) const {
    return (static_cast<std::size_t>(i) * dim_[1] + j) * dim_[2] + k;
  }

  const std::vector<Vec3>* pts_;
  Vec3 lo_;
  double cell_ = 1, inv_cell_ = 1;
  int dim_[3] = {1, 1, 1};
  std::vector<std::uint32_t> start_;
  std::vector<std::uint32_t> order_;  ///< point index of each cell-ordered slot
  std::vector<Vec3> sorted_;          ///< the points, cell-ordered
};

}  // namespace pilekit::detail
