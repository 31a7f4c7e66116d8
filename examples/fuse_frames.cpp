// fuse_frames: fuses a folder of RGB-D frames in the 7-Scenes layout (frame-NNNNNN.depth.png,
// .color.png, .pose.txt, camera-intrinsics.txt) into a block-sparse TSDF volume with colour and
// a block-sparse log-odds occupancy map (OctoMap's ray carving), and writes the marching-cubes
// mesh as binary PLY, the occupancy map (PREFIX.pkocc, and PREFIX.bt for octovis when pilekit
// was built with liboctomap) and a JSON timing summary.
//
//   fuse_frames [--in DIR] [--out PREFIX] [--voxel M] [--trunc M] [--max-frames N]
//               [--block-stride S] [--occ-voxel M] [--save-tsdf]
//
// Defaults: the 7-Scenes frames of the data folder, out/fuse (out/fuse.ply, out/fuse.json,
// out/fuse.pkocc), 5 mm voxels, 4 cm truncation, all frames, blocks found from every pixel
// (--block-stride 4: every 4th pixel of every 4th row, as Open3D's VoxelBlockGrid; faster, may
// miss thin parts), 2 cm occupancy voxels (--occ-voxel 0: no occupancy map). --save-tsdf also
// writes the volume as PREFIX.pktsdf (TsdfVolume::load reads it back).
// Exit status: 0 done, 1 a failure (unreadable frames, a volume error, an output that could not
// be written), 2 a bad command line.
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <memory>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <string>
#include <vector>

#include "examples/cli.hpp"
#include "pilekit/pilekit.hpp"
#include "support/data.hpp"

using namespace pilekit;
using Clock = std::chrono::steady_clock;

namespace {
double ms_since(Clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
}
void progress(int done, int total, double ms) {
  const int width = 40, filled = total > 0 ? width * done / total : width;
  std::fprintf(stderr, "\r[%.*s%*s] %d/%d frames, %.1f ms/frame", filled,
               "========================================", width - filled, "", done, total,
               done > 0 ? ms / done : 0.0);
  if (done == total) std::fprintf(stderr, "\n");
}
void write_ply(const std::string& path, const TsdfMesh& m) {
  std::ofstream out(path, std::ios::binary);
  if (!out) throw Error(ErrorCode::kIoError, "cannot write " + path);
  out << "ply\nformat binary_little_endian 1.0\nelement vertex " << m.vertex_count()
      << "\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\nproperty "
         "float ny\nproperty float nz\n";
  if (!m.colors.empty()) out << "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  out << "element face " << m.triangle_count() << "\nproperty list uchar int vertex_indices\n"
      << "end_header\n";
  for (std::size_t i = 0; i < m.vertex_count(); ++i) {
    out.write(reinterpret_cast<const char*>(&m.vertices[3 * i]), 12);
    out.write(reinterpret_cast<const char*>(&m.normals[3 * i]), 12);
    if (!m.colors.empty()) out.write(reinterpret_cast<const char*>(&m.colors[3 * i]), 3);
  }
  const unsigned char three = 3;
  for (std::size_t t = 0; t < m.triangle_count(); ++t) {
    out.put(static_cast<char>(three));
    out.write(reinterpret_cast<const char*>(&m.triangles[3 * t]), 12);
  }
  out.close();  // (the last buffered block is written here)
  if (!out) throw Error(ErrorCode::kIoError, "cannot write " + path + " (disk full?)");
}
}  // namespace

int main(int argc, char** argv) {
  std::string in = testdata::sevenscenes_dir(), prefix = "out/fuse";
  double voxel = 0.005, trunc = 0.04, occ_voxel = 0.02;
  int max_frames = -1, block_stride = 1;
  bool save_tsdf = false;
  pilekit_examples::Cli cli(
      argc, argv,
      "usage: fuse_frames [--in DIR] [--out PREFIX] [--voxel M] [--trunc M] [--max-frames N]\n"
      "                   [--block-stride S] [--occ-voxel M] [--save-tsdf]\n"
      "  writes PREFIX.ply (binary mesh), PREFIX.pkocc (occupancy map; PREFIX.bt too when\n"
      "  built with liboctomap), PREFIX.json (timings) and with --save-tsdf PREFIX.pktsdf;\n"
      "  defaults: the 7-Scenes frames under PILEKIT_DATA, out/fuse, 5 mm voxels, 4 cm\n"
      "  truncation, all frames, block stride 1, 2 cm occupancy voxels (0: no occupancy map)\n");
  try {
    while (cli.next()) {
      if (cli.is("--in"))
        in = cli.value();
      else if (cli.is("--out"))
        prefix = cli.value();
      else if (cli.is("--voxel"))
        voxel = cli.real(1e-4, 1.0);
      else if (cli.is("--trunc"))
        trunc = cli.real(1e-4, 10.0);
      else if (cli.is("--max-frames"))
        max_frames = static_cast<int>(cli.integer(1, 1000000));
      else if (cli.is("--block-stride"))
        block_stride = static_cast<int>(cli.integer(1, 16));  // (TsdfConfig's range)
      else if (cli.is("--occ-voxel")) {
        occ_voxel = cli.real(0.0, 1.0);
        if (occ_voxel > 0 && occ_voxel < 1e-5)  // (the smallest voxel an occupancy map takes)
          throw pilekit_examples::CliError("--occ-voxel must be 0 (no map) or in [1e-5, 1]");
      } else if (cli.is("--save-tsdf"))
        save_tsdf = true;
      else
        cli.unknown();
    }
  } catch (const pilekit_examples::CliError& e) {
    return cli.fail(e);
  }
  if (cli.help()) return 0;
  // The volume's bounds, as command-line errors before any frame is read (they failed after the
  // load with exit 1 before; found by a review).
  if (trunc > 1024 * voxel) {
    std::fprintf(stderr, "fuse_frames: --trunc %g is more than 1024 voxels of %g m\n", trunc,
                 voxel);
    return 2;
  }
  if (trunc < voxel)
    std::fprintf(stderr,
                 "fuse_frames: warning: --trunc %g is below one voxel (%g m): few voxels get a "
                 "value and the mesh may be empty\n",
                 trunc, voxel);
  const std::string base = std::filesystem::path(prefix).filename().string();
  std::error_code dir_ec;
  if (prefix.empty() || prefix.back() == '/' || base == "." || base == ".." ||
      std::filesystem::is_directory(prefix, dir_ec)) {
    std::fprintf(stderr,
                 "fuse_frames: --out is a file prefix (PREFIX.ply, PREFIX.json, ...), not '%s'\n",
                 prefix.c_str());
    return 2;
  }
  if (in.empty()) {
    std::fprintf(stderr, "no input folder (--in DIR; the 7-Scenes data was not found)\n");
    return 2;
  }
  try {
    // the output folder first: a bad --out fails before the work
    const std::filesystem::path parent = std::filesystem::path(prefix).parent_path();
    std::error_code ec;
    if (!parent.empty()) std::filesystem::create_directories(parent, ec);
    if (ec)
      throw Error(ErrorCode::kIoError, "cannot create " + parent.string() + ": " + ec.message());
    const auto t_load = Clock::now();
    const std::vector<testdata::RgbdFrame> frames = testdata::load_rgbd_folder(in, max_frames);
    const CameraIntrinsics K = testdata::load_intrinsics(in + "/camera-intrinsics.txt");
    const double load_ms = ms_since(t_load);
    if (frames.empty()) throw Error(ErrorCode::kIoError, "no frames in " + in);
    TsdfConfig c;
    c.voxel_size = voxel;
    c.truncation = trunc;
    c.with_color = true;
    c.max_depth = 4.0;
    c.block_stride = block_stride;  // (in the volume's range: checked with the arguments)
    TsdfVolume vol(c);
    double integrate_ms = 0, occupancy_ms = 0;
    std::unique_ptr<OccupancyMap> occ;
    if (occ_voxel > 0) {
      OccupancyMapConfig oc;
      oc.voxel_size = occ_voxel;
      occ = std::make_unique<OccupancyMap>(oc);
    }
    for (std::size_t i = 0; i < frames.size(); ++i) {
      const testdata::RgbdFrame& f = frames[i];
      cv::Mat rgb = cv::imread(in + "/" + f.stem + ".color.png", cv::IMREAD_COLOR);
      TsdfFrame tf;
      tf.depth = DepthImage(f.view(), 0.001);
      tf.intrinsics = K;
      tf.T_W_C = f.T_W_C;
      if (rgb.rows == f.rows && rgb.cols == f.cols) {
        cv::cvtColor(rgb, rgb, cv::COLOR_BGR2RGB);
        tf.color = TensorView<const std::uint8_t, 3>(
            rgb.data, {f.rows, f.cols, 3}, {static_cast<std::int64_t>(rgb.step[0]), 3, 1});
      }
      const auto t0 = Clock::now();
      vol.integrate(tf);
      integrate_ms += ms_since(t0);
      if (occ) {
        const auto t1 = Clock::now();
        occ->insert_depth(tf.depth, K, f.T_W_C);
        occupancy_ms += ms_since(t1);
      }
      progress(static_cast<int>(i + 1), static_cast<int>(frames.size()),
               integrate_ms + occupancy_ms);
    }
    const auto t_mesh = Clock::now();
    const TsdfMesh mesh = vol.extract_mesh();
    const double mesh_ms = ms_since(t_mesh);
    const auto t_write = Clock::now();
    write_ply(prefix + ".ply", mesh);
    const double write_ms = ms_since(t_write);
    std::vector<std::string> written = {prefix + ".ply"};
    if (occ) {
      occ->save(prefix + ".pkocc");
      written.push_back(prefix + ".pkocc");
      if (OccupancyMap::octomap_export_available()) {  // (origin 0: voxels are OctoMap's)
        try {
          occ->save_octomap_bt(prefix + ".bt");
          written.push_back(prefix + ".bt");
        } catch (const Error& e) {  // (e.g. voxels beyond OctoMap's 16-bit keys at tiny sizes)
          std::fprintf(stderr, "fuse_frames: no %s.bt: %s\n", prefix.c_str(), e.what());
        }
      }
    }
    if (save_tsdf) {
      vol.save(prefix + ".pktsdf");
      written.push_back(prefix + ".pktsdf");
    }
    std::ofstream js(prefix + ".json");
    js << "{\n  \"frames\": " << frames.size() << ",\n  \"voxel_size_m\": " << voxel
       << ",\n  \"truncation_m\": " << trunc << ",\n  \"block_stride\": " << block_stride
       << ",\n  \"blocks\": " << vol.block_count()
       << ",\n  \"volume_bytes\": " << vol.memory_bytes() << ",\n  \"load_ms\": " << load_ms
       << ",\n  \"integrate_ms_total\": " << integrate_ms << ",\n  \"integrate_ms_per_frame\": "
       << (frames.empty() ? 0.0 : integrate_ms / frames.size()) << ",\n  \"mesh_ms\": " << mesh_ms
       << ",\n  \"write_ply_ms\": " << write_ms << ",\n  \"vertices\": " << mesh.vertex_count()
       << ",\n  \"triangles\": " << mesh.triangle_count();
    if (occ)
      js << ",\n  \"occupancy_voxel_size_m\": " << occ_voxel
         << ",\n  \"occupancy_ms_total\": " << occupancy_ms
         << ",\n  \"occupancy_ms_per_frame\": " << occupancy_ms / frames.size()
         << ",\n  \"occupied_voxels\": " << occ->count(VoxelState::kOccupied)
         << ",\n  \"free_voxels\": " << occ->count(VoxelState::kFree)
         << ",\n  \"occupancy_bytes\": " << occ->memory_bytes();
    js << ",\n  \"threads\": " << cpu_thread_count() << "\n}\n";
    js.close();
    if (!js) throw Error(ErrorCode::kIoError, "cannot write " + prefix + ".json");
    written.push_back(prefix + ".json");
    std::printf("%zu vertices, %zu triangles; wrote", mesh.vertex_count(), mesh.triangle_count());
    for (const std::string& w : written) std::printf(" %s", w.c_str());
    std::printf("\n");
  } catch (const std::exception& e) {  // pilekit::Error, and OpenCV's or the library's others
    std::fprintf(stderr, "\nfuse_frames: %s\n", e.what());
    return 1;
  }
  return 0;
}
