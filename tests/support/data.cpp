#include "support/data.hpp"

#include <dirent.h>
#include <png.h>
#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <memory>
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

namespace {
// Reads the image of an opened 16-bit greyscale PNG into *out (libpng's errors longjmp back to
// the setjmp here: this function modifies no local after it, and the buffers live in the
// caller's frame, so nothing is left indeterminate or un-destroyed).
bool decode_png_u16(png_structp png, png_infop info, std::FILE* file, int* rows, int* cols,
                    std::vector<std::uint16_t>* out, std::vector<png_bytep>* row_ptrs) {
  if (setjmp(png_jmpbuf(png)) != 0) return false;
  png_init_io(png, file);
  png_read_info(png, info);
  const png_uint_32 w = png_get_image_width(png, info), h = png_get_image_height(png, info);
  if (png_get_bit_depth(png, info) != 16 || png_get_color_type(png, info) != PNG_COLOR_TYPE_GRAY ||
      png_get_interlace_type(png, info) != PNG_INTERLACE_NONE || w == 0 || h == 0 || w > 65535 ||
      h > 65535)
    return false;
  png_set_swap(png);  // PNG samples are big-endian
  out->assign(static_cast<std::size_t>(w) * h, 0);
  row_ptrs->resize(h);
  for (png_uint_32 r = 0; r < h; ++r)
    (*row_ptrs)[r] = reinterpret_cast<png_bytep>(out->data() + static_cast<std::size_t>(r) * w);
  png_read_image(png, row_ptrs->data());
  png_read_end(png, nullptr);
  *rows = static_cast<int>(h);
  *cols = static_cast<int>(w);
  return true;
}

// One 16-bit greyscale PNG (7-Scenes depth, millimetres) through libpng, the library OpenCV's
// PNG reader runs on: the test and benchmark binaries then need no OpenCV (whose imgcodecs pulls
// in some 140 libraries). False for any other kind of PNG or a read error.
bool read_png_u16(const std::string& path, int* rows, int* cols, std::vector<std::uint16_t>* out) {
  std::unique_ptr<std::FILE, int (*)(std::FILE*)> file(std::fopen(path.c_str(), "rb"),
                                                       &std::fclose);
  if (!file) return false;
  struct Reader {  // destroys libpng's structs on every way out (a bad_alloc of the buffers too)
    png_structp png = png_create_read_struct(PNG_LIBPNG_VER_STRING, nullptr, nullptr, nullptr);
    png_infop info = png ? png_create_info_struct(png) : nullptr;
    ~Reader() {
      if (png) png_destroy_read_struct(&png, info ? &info : nullptr, nullptr);
    }
  } r;
  std::vector<png_bytep> row_ptrs;
  return r.png && r.info && decode_png_u16(r.png, r.info, file.get(), rows, cols, out, &row_ptrs);
}
}  // namespace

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
    if (!read_png_u16(depth_file, &f.rows, &f.cols, &f.depth))
      throw Error(ErrorCode::kParseError, depth_file + " is not a 16-bit depth PNG");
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

namespace {
// depth(u, v) in metres, <= 0 where invalid
template <class Depth>
std::vector<float> back_project(int rows, int cols, const CameraIntrinsics& K, const Transform& T,
                                int stride, double max_depth, Depth depth) {
  std::vector<float> out;
  for (int v = 0; v < rows; v += stride)
    for (int u = 0; u < cols; u += stride) {
      const double z = depth(u, v);
      if (!(z > 0.0 && z <= max_depth)) continue;
      const Eigen::Vector3d p =
          T * Eigen::Vector3d((u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z);
      for (int a = 0; a < 3; ++a) out.push_back(static_cast<float>(p[a]));
    }
  return out;
}
}  // namespace

std::vector<float> world_points(const RgbdFrame& f, const CameraIntrinsics& K, int stride,
                                double max_depth) {
  return back_project(f.rows, f.cols, K, f.T_W_C, stride, max_depth, [&](int u, int v) {
    const std::uint16_t d = f.depth[static_cast<std::size_t>(v) * f.cols + u];
    return d == 65535 ? 0.0 : d * 0.001;
  });
}

std::vector<float> world_points(const SyntheticScene& s, int stride) {
  return back_project(s.rows, s.cols, s.K, s.T_W_C, stride, 1e30, [&](int u, int v) {
    return static_cast<double>(s.depth_m[static_cast<std::size_t>(v) * s.cols + u]);
  });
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
