#include "examples/sim/frame_io.hpp"

#include <cmath>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <stdexcept>

namespace pilekit_sim {

void write_rgbd_pngs(const RgbdFrame& f, const std::string& prefix) {
  cv::Mat rgb(f.height, f.width, CV_8UC3, const_cast<uint8_t*>(f.rgb.data())), bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  cv::Mat depth(f.height, f.width, CV_16UC1), label(f.height, f.width, CV_8UC3);
  for (int v = 0; v < f.height; ++v)
    for (int u = 0; u < f.width; ++u) {
      const size_t k = static_cast<size_t>(v) * f.width + u;
      depth.at<uint16_t>(v, u) = static_cast<uint16_t>(std::lround(f.depth[k] * 1000.0f));
      const int l = f.label[k];
      label.at<cv::Vec3b>(v, u) =
          l == 0 ? cv::Vec3b(0, 0, 0)
                 : cv::Vec3b((l * 67) % 256, (l * 151 + 80) % 256, (l * 29 + 160) % 256);
    }
  for (const auto& [suffix, image] : {std::pair<const char*, const cv::Mat*>{"_color.png", &bgr},
                                      {"_depth.png", &depth},
                                      {"_mask.png", &label}})
    if (!cv::imwrite(prefix + suffix, *image))
      throw std::runtime_error("cannot write '" + prefix + suffix + "'");
}

}  // namespace pilekit_sim
