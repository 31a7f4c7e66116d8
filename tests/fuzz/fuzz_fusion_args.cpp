// Fuzz target: construction and updates of the fusion maps with fuzzed configs, intrinsics,
// poses and images (shapes, strides incl. 0 / -1, u16 / f32 depth, NaN / inf / huge values):
// TsdfVolume (dense / block-sparse, colour, labels) integrate / deintegrate / clear_box / voxel /
// raycast / extract_mesh, OccupancyMap insert_points / insert_depth (ray carving, projective),
// InstanceMap integrate / render_mask / surrounding_grids. Dense boxes are <= 24^3 voxels and
// memory caps small (<= 4 MiB) so each run is fast. Anything other than a result or a
// pilekit::Error is a finding, and so is a map that a refused update changed (digest of its
// observable state before and after).

#include <unistd.h>

#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iterator>
#include <string>
#include <vector>

#include "fuzz/fuzz_input.hpp"
#include "pilekit/pilekit.hpp"
#include "support/digest.hpp"

namespace {

using pilekit::testdata::Digest;

std::size_t cap(fuzz::Input& in) {
  static const std::size_t kCaps[] = {0, 4096, 1 << 16, 1 << 20, 4 << 20};
  return kCaps[in.small(0, 4)];
}

pilekit::CameraIntrinsics intrinsics(fuzz::Input& in) {
  if (in.get<std::uint8_t>() < 200) {
    const int rows = 12, cols = 16;
    return {20.0 + in.small(0, 20), 20.0 + in.small(0, 20), cols / 2.0, rows / 2.0};
  }
  return {in.real(1.0), in.real(1.0), in.real(0.2), in.real(0.2)};
}

// A camera pose looking down +z of the world from z = -0.5 (mostly), or anything.
pilekit::Transform camera_pose(fuzz::Input& in) {
  pilekit::Transform T = in.pose(0.002);
  if (in.bit()) T.translation().z() -= 0.5;
  return T;
}

// Owns the buffers behind a fuzzed depth image (and label / colour images of the same or other
// size).
struct Images {
  std::vector<std::uint16_t> u16;
  std::vector<float> f32;
  std::vector<std::uint16_t> labels16;
  std::vector<std::int32_t> labels32;
  std::vector<std::uint8_t> color;
  std::int64_t rows = 0, cols = 0;

  pilekit::DepthImage depth(fuzz::Input& in) {
    rows = in.small(-1, 12), cols = in.small(-1, 16);
    std::int64_t s0, s1;
    fuzz::strides(in, rows, cols, s0, s1);
    if (in.bit()) {
      u16.resize(fuzz::extent(rows, cols, s0, s1));
      const bool any = in.get<std::uint8_t>() < 30;
      for (auto& v : u16) v = any ? in.get<std::uint16_t>() : 300 + in.small(0, 255) * 2;
      return pilekit::DepthImage(
          pilekit::ImageView<const std::uint16_t>(u16.data(), {rows, cols}, {s0, s1}),
          in.get<std::uint8_t>() < 240 ? 0.001 : in.real(1e-4));
    }
    f32.resize(fuzz::extent(rows, cols, s0, s1));
    for (auto& v : f32) v = static_cast<float>(0.3 + in.real(0.002));
    return pilekit::DepthImage(pilekit::ImageView<const float>(f32.data(), {rows, cols}, {s0, s1}));
  }
  std::int64_t like(fuzz::Input& in, std::int64_t n) {
    return in.get<std::uint8_t>() < 30 ? in.small(-1, 16) : n;
  }
  pilekit::ImageView<const std::uint16_t> labels_u16(fuzz::Input& in, int num_labels) {
    const std::int64_t r = like(in, rows), c = like(in, cols);
    std::int64_t s0, s1;
    fuzz::strides(in, r, c, s0, s1);
    labels16.resize(fuzz::extent(r, c, s0, s1));
    for (auto& v : labels16) v = static_cast<std::uint16_t>(in.small(0, num_labels));
    return {labels16.data(), {r, c}, {s0, s1}};
  }
  pilekit::ImageView<const std::int32_t> labels_i32(fuzz::Input& in, int num_labels) {
    const std::int64_t r = like(in, rows), c = like(in, cols);
    std::int64_t s0, s1;
    fuzz::strides(in, r, c, s0, s1);
    labels32.resize(fuzz::extent(r, c, s0, s1));
    for (auto& v : labels32) v = in.small(-2, num_labels);
    return {labels32.data(), {r, c}, {s0, s1}};
  }
  pilekit::TensorView<const std::uint8_t, 3> rgb(fuzz::Input& in) {
    const std::int64_t r = like(in, rows), c = like(in, cols), ch = in.bit() ? 3 : in.small(-1, 4);
    std::int64_t s1 = ch, s0 = c * ch, s2 = 1;
    if (in.get<std::uint8_t>() < 30)
      s0 = in.small(-1, 60), s1 = in.small(-1, 4), s2 = in.small(-1, 2);
    color.resize(fuzz::extent3(r, c, ch, s0, s1, s2));
    for (auto& v : color) v = in.get<std::uint8_t>();
    return {color.data(), {r, c, ch}, {s0, s1, s2}};
  }
};

// Observable state of a TSDF volume: the bytes save() writes (only for volumes up to 64 KiB;
// read in one call, a char-by-char stream read is slow in this instrumented build).
bool tsdf_digest(const pilekit::TsdfVolume& v, std::uint64_t* out) {
  if (v.memory_bytes() > (64u << 10)) return false;
  static const std::string path = "/tmp/fuzz_fusion_args." + std::to_string(getpid()) + ".tsdf";
  v.save(path);
  std::ifstream f(path, std::ios::binary | std::ios::ate);
  std::vector<char> bytes(static_cast<std::size_t>(std::max<std::streamoff>(0, f.tellg())));
  f.seekg(0);
  f.read(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  *out = Digest().vec(bytes).pod(v.block_count()).pod(v.memory_bytes()).value();
  return true;
}

std::uint64_t occupancy_digest(const pilekit::OccupancyMap& m) {
  Digest d;
  for (const auto& v : m.observed_voxels())
    d.pod(v.key.x()).pod(v.key.y()).pod(v.key.z()).pod(v.log_odds);
  return d.pod(m.block_count()).pod(m.memory_bytes()).value();
}

std::uint64_t instance_digest(const pilekit::InstanceMap& m) {
  Digest d;
  d.pod(m.instance_count()).pod(occupancy_digest(m.background()));
  for (int i = 0; i < m.instance_count(); ++i)
    d.pod(m.class_of(i)).pod(occupancy_digest(m.instance(i)));
  return d.value();
}

void tsdf(fuzz::Input& in) {
  pilekit::TsdfConfig c;
  c.storage = in.bit() ? pilekit::TsdfStorage::kDense : pilekit::TsdfStorage::kBlockSparse;
  c.voxel_size = in.bit() ? 0.01 : in.real(1e-3);
  c.truncation = in.bit() ? 0.04 : in.real(1e-3);
  if (in.bit()) c.max_weight = in.real(1.0);
  c.sdf_mode = in.bit() ? pilekit::SdfMode::kAlongZ : pilekit::SdfMode::kAlongRay;
  c.origin = Eigen::Vector3d(-0.16, -0.16, -0.2);
  if (in.bit()) c.origin = Eigen::Vector3d(in.real(), in.real(), in.real());
  c.dims = {in.small(-1, 20), in.small(-1, 20), in.small(-1, 20)};
  c.with_color = in.bit();
  c.with_labels = in.bit();
  c.num_labels = in.small(-1, 4);
  if (in.bit()) c.min_depth = in.real(), c.max_depth = in.real(0.1);
  c.memory_cap_bytes = cap(in);
  // the block stride from the input's last byte, read without consuming it (so the corpus keeps
  // its meaning): 0xB0..0xBF give 0 (refused) .. 15, 0xA0 16, 0xA1 17 (refused), others 1
  if (in.n > 0) {
    const std::uint8_t last = in.d[in.n - 1];
    if ((last & 0xF0) == 0xB0) c.block_stride = last - 0xB0;
    if (last == 0xA0 || last == 0xA1) c.block_stride = 16 + (last - 0xA0);
  }
  pilekit::TsdfVolume v(c);
  const int ops = in.small(1, 4);
  for (int op = 0; op < ops; ++op) {
    std::uint64_t before = 0;
    const bool check = tsdf_digest(v, &before);
    try {
      const int kind = in.small(0, 5);
      if (kind <= 1) {
        Images im;
        pilekit::TsdfFrame f;
        f.depth = im.depth(in);
        if (in.bit()) f.color = im.rgb(in);
        if (in.bit()) f.labels = im.labels_u16(in, c.num_labels);
        f.intrinsics = intrinsics(in);
        f.T_W_C = camera_pose(in);
        if (kind == 0)
          v.integrate(f);
        else
          v.deintegrate(f);
      } else if (kind == 2) {
        v.clear_box(Eigen::Vector3d(in.real(), in.real(), in.real()),
                    Eigen::Vector3d(in.real(), in.real(), in.real()));
      } else if (kind == 3) {
        pilekit::TsdfVoxelValue value;
        v.voxel(
            Eigen::Vector3i(in.get<std::int32_t>(), in.get<std::int32_t>(), in.get<std::int32_t>()),
            &value);
      } else if (kind == 4) {
        v.raycast(intrinsics(in), camera_pose(in), in.small(-1, 12), in.small(-1, 16),
                  in.real(0.01), in.real(0.05));
      } else {
        const pilekit::TsdfMesh m = v.extract_mesh();
        for (std::int32_t t : m.triangles)
          if (t < 0 || static_cast<std::size_t>(t) >= m.vertex_count()) std::abort();
      }
    } catch (const pilekit::Error&) {
      std::uint64_t after = 0;
      if (check && tsdf_digest(v, &after) && after != before) std::abort();
    }
  }
}

pilekit::OccupancyMapConfig occupancy_config(fuzz::Input& in) {
  pilekit::OccupancyMapConfig c;
  c.voxel_size = in.bit() ? 0.02 : in.real(1e-3);
  c.origin = Eigen::Vector3d(-0.16, -0.16, -0.2);
  if (in.bit()) c.origin = Eigen::Vector3d(in.real(), in.real(), in.real());
  c.storage =
      in.bit() ? pilekit::OccupancyStorage::kDense : pilekit::OccupancyStorage::kBlockSparse;
  c.dense_dims = Eigen::Vector3i(in.small(-1, 20), in.small(-1, 20), in.small(-1, 20));
  if (in.get<std::uint8_t>() < 40) {
    c.model.prob_hit = in.real(), c.model.prob_miss = in.real();
    c.model.clamp_min = in.real(), c.model.clamp_max = in.real();
    c.model.occupied_threshold = in.real();
  }
  c.memory_cap_bytes = cap(in);
  return c;
}

pilekit::OccupancyUpdateOptions update_options(fuzz::Input& in) {
  pilekit::OccupancyUpdateOptions o;
  o.mode = in.bit() ? pilekit::OccupancyUpdateMode::kProjective
                    : pilekit::OccupancyUpdateMode::kRayCarving;
  if (in.bit()) o.max_range = in.real();
  o.pixel_stride = in.small(-1, 3);
  o.discretize = in.bit();
  o.early_exit = in.bit();
  if (in.bit()) o.projective_band = in.real();
  return o;
}

void occupancy(fuzz::Input& in) {
  pilekit::OccupancyMap m(occupancy_config(in));
  const int ops = in.small(1, 4);
  for (int op = 0; op < ops; ++op) {
    const std::uint64_t before = occupancy_digest(m);
    try {
      if (in.bit()) {
        const std::int64_t n = in.small(-1, 20), cols = in.bit() ? 3 : in.small(-1, 4);
        std::int64_t s0, s1;
        fuzz::strides(in, n, cols, s0, s1);
        std::vector<float> pts(fuzz::extent(n, cols, s0, s1));
        for (float& p : pts) p = static_cast<float>(in.real(0.003));
        m.insert_points(pilekit::PointsView<const float>(pts.data(), {n, cols}, {s0, s1}),
                        Eigen::Vector3d(in.real(), in.real(), in.real()), update_options(in));
      } else {
        Images im;
        const pilekit::DepthImage d = im.depth(in);
        m.insert_depth(d, intrinsics(in), camera_pose(in), update_options(in));
      }
    } catch (const pilekit::Error& e) {
      if (occupancy_digest(m) != before) {
        std::fprintf(stderr, "refused update changed the map: %s\n", e.what());
        std::abort();
      }
    }
  }
  m.count(pilekit::VoxelState::kOccupied);
}

void instances(fuzz::Input& in) {
  pilekit::InstanceMapConfig c;
  c.background = occupancy_config(in);
  if (in.bit()) c.instance_voxel_size = in.real(1e-3);
  c.instance_memory_cap_bytes = cap(in);
  c.uncertain_label = in.small(-3, 3);
  if (in.bit()) c.iou_threshold = in.real(), c.coverage_threshold = in.real();
  c.match_class = in.bit();
  c.pixel_stride = in.small(-1, 3);
  if (in.bit()) c.max_range = in.real();
  if (in.bit()) c.render_depth_factor = in.real(), c.render_invalid_range = in.real();
  pilekit::InstanceMap m(c);
  const int ops = in.small(1, 3);
  for (int op = 0; op < ops; ++op) {
    const std::uint64_t before = instance_digest(m);
    Images im;
    pilekit::InstanceFrame f;
    f.depth = im.depth(in);
    f.class_ids.resize(in.small(0, 3));
    for (int& k : f.class_ids) k = in.small(-1, 3);
    f.labels = im.labels_i32(in, static_cast<int>(f.class_ids.size()));
    f.intrinsics = intrinsics(in);
    f.T_W_C = camera_pose(in);
    try {
      const auto r = m.integrate(f);
      if (r.instance_of_label.size() != f.class_ids.size()) std::abort();
    } catch (const pilekit::Error&) {
      if (instance_digest(m) != before) std::abort();  // a refused frame changes nothing
    }
    if (in.bit()) {
      // render_mask is const: the map is the same afterwards whether it throws or not (the
      // digest is compared to the state after integrate, not before it)
      const std::uint64_t after = instance_digest(m);
      try {
        m.render_mask(in.small(-1, m.instance_count()), f.depth, f.intrinsics, f.T_W_C);
      } catch (const pilekit::Error&) {
      }
      if (instance_digest(m) != after) std::abort();
    }
  }
  pilekit::SurroundingGridOptions o;
  o.grid_size = in.small(-1, 8);
  o.ground_no_entry = in.bit();
  o.ground_z = in.real();
  if (in.bit()) o.other_threshold = in.real();
  try {
    pilekit::surrounding_grids(m, in.small(-1, m.instance_count()),
                               Eigen::Vector3d(in.real(), in.real(), in.real()), in.real(0.003), o);
  } catch (const pilekit::Error&) {
  }
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size > 8192) return 0;
  fuzz::Input in{data, size};
  try {
    switch (in.small(0, 2)) {
      case 0:
        tsdf(in);
        break;
      case 1:
        occupancy(in);
        break;
      default:
        instances(in);
        break;
    }
  } catch (const pilekit::Error&) {
  }
  return 0;
}
