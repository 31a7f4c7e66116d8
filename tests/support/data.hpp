#pragma once
// Test, bench and example support: the data folder, the 7-Scenes loader and a synthetic
// tabletop scene rendered analytically. Not part of the library (it reads PNGs with libpng).

#include <cstdint>
#include <string>
#include <vector>

#include "pilekit/pilekit.hpp"

namespace pilekit {
namespace testdata {

/// $PILEKIT_DATA, else the build's default (../shared/data beside the checkout).
std::string data_dir();
/// <data>/7scenes-redkitchen when it holds frames, else "".
std::string sevenscenes_dir();

/// One RGB-D frame of a 7-Scenes-style folder.
struct RgbdFrame {
  std::string stem;                  ///< e.g. "frame-000150"
  std::vector<std::uint16_t> depth;  ///< rows x cols, millimetres, 0/65535 invalid
  int rows = 0, cols = 0;
  Transform T_W_C;  ///< from frame-NNNNNN.pose.txt (camera-to-world)
  ImageView<const std::uint16_t> view() const { return image_view(depth.data(), rows, cols); }
};

/// Reads every frame-NNNNNN.depth.png (+ .pose.txt) in `dir`, sorted by name; at most
/// `max_frames` (all when < 0). Throws pilekit::Error (kIoError/kParseError) on bad files.
std::vector<RgbdFrame> load_rgbd_folder(const std::string& dir, int max_frames = -1);
/// Reads a 3x3 K matrix file (camera-intrinsics.txt).
CameraIntrinsics load_intrinsics(const std::string& file);
/// Reads a 4x4 whitespace-separated matrix (tabs, spaces, CRLF all accepted).
Eigen::Matrix4d load_matrix4(const std::string& file);

/// The heightmap used for the 7-Scenes frames in tests, bench and demo. Their world frame is not
/// gravity-aligned (z is roughly the first camera's viewing direction), so this is the scene seen
/// along world z: 256 x 256 cells of 1 cm around the first camera, absolute z in [-5, 5).
HeightmapSpec kitchen_spec(const std::vector<RgbdFrame>& frames);

/// A box on the table: centre (x, y), half extents, height of its top (it rests on z = 0).
struct Box {
  double cx, cy, hx, hy, top;
};

/// A tabletop scene seen by a pinhole camera: depth (mm), instance mask (1 on boxes[target]).
struct SyntheticScene {
  int rows = 480, cols = 640;
  CameraIntrinsics K;
  Transform T_W_C;
  std::vector<Box> boxes;
  int target = 0;
  std::vector<std::uint16_t> depth_mm;
  std::vector<float> depth_m;
  std::vector<std::uint8_t> mask;
  ImageView<const std::uint16_t> depth_u16() const {
    return image_view(depth_mm.data(), rows, cols);
  }
  ImageView<const float> depth_f32() const { return image_view(depth_m.data(), rows, cols); }
  ImageView<const std::uint8_t> mask_view() const { return image_view(mask.data(), rows, cols); }
};

/// Renders a pile of `n_boxes` boxes (seeded) on the table z = 0 around (0, 0), seen from
/// `eye` looking at the origin. Pixels that miss everything get depth 0 (invalid).
SyntheticScene make_synthetic_scene(unsigned seed = 0, int rows = 480, int cols = 640,
                                    Eigen::Vector3d eye = Eigen::Vector3d(0.05, -0.12, 0.75),
                                    int n_boxes = 6);

/// (Re-)renders depth and mask of `s` from its camera, intrinsics and boxes.
void render_scene(SyntheticScene& s);

/// An InstanceMap frame of scene s: its float depth, camera and `labels` (rows x cols, kept by
/// reference), with class 3 for its one label unless class_ids are set afterwards.
InstanceFrame instance_frame(const SyntheticScene& s, const std::vector<std::int32_t>& labels);

/// World points (x, y, z floats, metres) of the pixels on every `stride`-th row and column with
/// a valid depth (7-Scenes: not 0 or 65535 mm; synthetic: > 0), up to max_depth metres along z.
std::vector<float> world_points(const RgbdFrame& f, const CameraIntrinsics& K, int stride = 1,
                                double max_depth = 1e30);
std::vector<float> world_points(const SyntheticScene& s, int stride = 1);

/// A camera pose at `eye` looking at `target` (z forward, y down in the image).
Transform look_at(const Eigen::Vector3d& eye, const Eigen::Vector3d& target);

}  // namespace testdata
}  // namespace pilekit
