#include "support/data.hpp"

#include <dirent.h>
#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <random>

namespace pilekit {
namespace testdata {

std::string data_dir() {
  const char* env = std::getenv("PILEKIT_DATA");
  if (env && *env) return env;
  return PILEKIT_DEFAULT_DATA;
}

static bool exists(const std::string& p) {
  struct stat st;
  return ::stat(p.c_str(), &st) == 0;
}

std::string sevenscenes_dir() {
  const std::string d = data_dir() + "/7scenes-redkitchen";
  return exists(d + "/camera-intrinsics.txt") ? d : std::string();
}

static std::vector<double> read_numbers(const std::string& file, std::size_t n) {
  std::ifstream in(file);
  if (!in) throw Error(ErrorCode::kIoError, "cannot open " + file);
  std::vector<double> v;
  double x;
  while (v.size() < n && in >> x) v.push_back(x);
  if (v.size() != n)
    throw Error(ErrorCode::kParseError, file + ": expected " + std::to_string(n) +
                                            " numbers, read " + std::to_string(v.size()));
  return v;
}

Eigen::Matrix4d load_matrix4(const std::string& file) {
  const std::vector<double> v = read_numbers(file, 16);
  Eigen::Matrix4d M;
  for (int i = 0; i < 16; ++i) M(i / 4, i % 4) = v[i];
  return M;
}

CameraIntrinsics load_intrinsics(const std::string& file) {
  const std::vector<double> v = read_numbers(file, 9);
  Eigen::Matrix3d K;
  for (int i = 0; i < 9; ++i) K(i / 3, i % 3) = v[i];
  return CameraIntrinsics::from_matrix(K);
}

std::vector<RgbdFrame> load_rgbd_folder(const std::string& dir, int max_frames) {
  DIR* d = ::opendir(dir.c_str());
  if (!d) throw Error(ErrorCode::kIoError, "cannot open folder " + dir);
  std::vector<std::string> stems;
  const std::string suffix = ".depth.png";
  while (dirent* e = ::readdir(d)) {
    const std::string name = e->d_name;
    if (name.rfind("frame-", 0) == 0 && name.size() > suffix.size() &&
        name.compare(name.size() - suffix.size(), suffix.size(), suffix) == 0)
      stems.push_back(name.substr(0, name.size() - suffix.size()));
  }
  ::closedir(d);
  std::sort(stems.begin(), stems.end());
  if (max_frames >= 0 && static_cast<int>(stems.size()) > max_frames) stems.resize(max_frames);
  std::vector<RgbdFrame> frames;
  for (const std::string& s : stems) {
    RgbdFrame f;
    f.stem = s;
    const std::string depth_file = dir + "/" + s + suffix;
    cv::Mat m = cv::imread(depth_file, cv::IMREAD_UNCHANGED);
    if (m.empty() || m.type() != CV_16UC1)
      throw Error(ErrorCode::kParseError, depth_file + " is not a 16-bit depth PNG");
    f.rows = m.rows;
    f.cols = m.cols;
    f.depth.resize(static_cast<std::size_t>(m.rows) * m.cols);
    for (int r = 0; r < m.rows; ++r)
      std::copy(m.ptr<std::uint16_t>(r), m.ptr<std::uint16_t>(r) + m.cols,
                f.depth.begin() + r * m.cols);
    f.T_W_C = transform_from_matrix(load_matrix4(dir + "/" + s + ".pose.txt"));
    frames.push_back(std::move(f));
  }
  return frames;
}

HeightmapSpec kitchen_spec(const std::vector<RgbdFrame>& frames) {
  HeightmapSpec spec;
  spec.center_x = frames.at(0).T_W_C.translation().x();
  spec.center_y = frames.at(0).T_W_C.translation().y();
  spec.cell_size = 0.01;
  spec.rows = spec.cols = 256;
  spec.z_min = -5.0;
  spec.z_max = 5.0;
  spec.value_mode = ValueMode::kAbsoluteZ;
  return spec;
}

Transform look_at(const Eigen::Vector3d& eye, const Eigen::Vector3d& target) {
  const Eigen::Vector3d z = (target - eye).normalized();
  Eigen::Vector3d x = z.cross(Eigen::Vector3d(0, 1, 0));  // image x roughly along world -x..+x
  if (x.norm() < 1e-6) x = Eigen::Vector3d(1, 0, 0);
  x.normalize();
  const Eigen::Vector3d y = z.cross(x);
  Transform T = Transform::Identity();
  T.linear().col(0) = x;
  T.linear().col(1) = y;
  T.linear().col(2) = z;
  T.translation() = eye;
  return T;
}

SyntheticScene make_synthetic_scene(unsigned seed, int rows, int cols, Eigen::Vector3d eye,
                                    int n_boxes) {
  SyntheticScene s;
  s.rows = rows;
  s.cols = cols;
  s.K = {585.0 * cols / 640.0, 585.0 * cols / 640.0, (cols - 1) / 2.0, (rows - 1) / 2.0};
  s.T_W_C = look_at(eye, Eigen::Vector3d(0, 0, 0));
  std::mt19937 rng(seed);
  std::uniform_real_distribution<double> pos(-0.15, 0.15), half(0.02, 0.06), top(0.03, 0.2);
  for (int i = 0; i < n_boxes; ++i)
    s.boxes.push_back({pos(rng), pos(rng), half(rng), half(rng), top(rng)});
  render_scene(s);
  return s;
}

void render_scene(SyntheticScene& s) {
  const int rows = s.rows, cols = s.cols, n_boxes = static_cast<int>(s.boxes.size());
  const std::size_t n = static_cast<std::size_t>(rows) * cols;
  s.depth_mm.assign(n, 0);
  s.depth_m.assign(n, 0.0f);
  s.mask.assign(n, 0);
  const Eigen::Matrix3d R = s.T_W_C.linear();
  const Eigen::Vector3d o = s.T_W_C.translation();
  for (int v = 0; v < rows; ++v) {
    for (int u = 0; u < cols; ++u) {
      const Eigen::Vector3d ray_c((u - s.K.cx) / s.K.fx, (v - s.K.cy) / s.K.fy,
                                  1.0);  // z = 1 along the axis
      const Eigen::Vector3d d = R * ray_c;
      double best = std::numeric_limits<double>::infinity();
      int hit = -1;
      if (d.z() < 0) {  // table plane z = 0, within 0.6 m of the centre
        const double t = -o.z() / d.z();
        const Eigen::Vector3d p = o + t * d;
        if (std::fabs(p.x()) < 0.6 && std::fabs(p.y()) < 0.6) best = t, hit = -2;
      }
      for (int b = 0; b < n_boxes; ++b) {  // slab test against each box
        const Box& bx = s.boxes[b];
        const double lo[3] = {bx.cx - bx.hx, bx.cy - bx.hy, 0.0},
                     hi[3] = {bx.cx + bx.hx, bx.cy + bx.hy, bx.top};
        double t0 = 0, t1 = std::numeric_limits<double>::infinity();
        for (int k = 0; k < 3; ++k) {
          if (std::fabs(d[k]) < 1e-12) {
            if (o[k] < lo[k] || o[k] > hi[k]) t0 = t1 + 1;
            continue;
          }
          double a = (lo[k] - o[k]) / d[k], c = (hi[k] - o[k]) / d[k];
          if (a > c) std::swap(a, c);
          t0 = std::max(t0, a);
          t1 = std::min(t1, c);
        }
        if (t0 <= t1 && t0 < best) best = t0, hit = b;
      }
      if (hit == -1) continue;
      const std::size_t i = static_cast<std::size_t>(v) * cols + u;
      const double depth = best;  // ray_c has z = 1, so t is the camera-frame depth
      s.depth_m[i] = static_cast<float>(depth);
      s.depth_mm[i] = static_cast<std::uint16_t>(std::lround(depth * 1000.0));
      s.mask[i] = hit == s.target ? 1 : 0;
    }
  }
}

InstanceFrame instance_frame(const SyntheticScene& s, const std::vector<std::int32_t>& labels) {
  InstanceFrame f;
  f.depth = DepthImage(s.depth_f32());
  f.labels = image_view(labels.data(), s.rows, s.cols);
  f.class_ids = {3};
  f.intrinsics = s.K;
  f.T_W_C = s.T_W_C;
  return f;
}

}  // namespace testdata
}  // namespace pilekit
