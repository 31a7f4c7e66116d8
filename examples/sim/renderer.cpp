#include "examples/sim/renderer.hpp"

#include <embree3/rtcore.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace pilekit_sim {

struct Renderer::Impl {
  RTCDevice device = nullptr;
  RTCScene top = nullptr;
  struct Entry {
    RTCScene scene = nullptr;
    unsigned instance_id = 0;
    uint16_t label = 0;
    Eigen::Vector3f color;
    Eigen::Isometry3d pose;
    bool visible = true;
  };
  std::vector<Entry> entries;
  bool dirty = true;

  Impl() {
    device = rtcNewDevice("threads=0");
    if (device == nullptr) throw std::runtime_error("Embree: cannot create a device");
    top = rtcNewScene(device);
  }
  ~Impl() {
    for (auto& e : entries) rtcReleaseScene(e.scene);
    rtcReleaseScene(top);
    rtcReleaseDevice(device);
  }
  void check() const {
    const RTCError err = rtcGetDeviceError(device);
    if (err != RTC_ERROR_NONE)
      throw std::runtime_error("Embree error " + std::to_string(static_cast<int>(err)));
  }
};

Renderer::Renderer() : impl_(new Impl) {}
Renderer::~Renderer() = default;

int Renderer::add_mesh(const TriMesh& mesh, uint16_t label, const Eigen::Vector3f& color,
                       const Eigen::Isometry3d& pose) {
  RTCScene scene = rtcNewScene(impl_->device);
  RTCGeometry geom = rtcNewGeometry(impl_->device, RTC_GEOMETRY_TYPE_TRIANGLE);
  auto* v = static_cast<float*>(rtcSetNewGeometryBuffer(
      geom, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), mesh.vertices.size()));
  for (size_t i = 0; i < mesh.vertices.size(); ++i)
    for (int k = 0; k < 3; ++k) v[3 * i + k] = mesh.vertices[i][k];
  auto* t = static_cast<unsigned*>(rtcSetNewGeometryBuffer(geom, RTC_BUFFER_TYPE_INDEX, 0,
                                                           RTC_FORMAT_UINT3, 3 * sizeof(unsigned),
                                                           mesh.triangles.size()));
  for (size_t i = 0; i < mesh.triangles.size(); ++i)
    for (int k = 0; k < 3; ++k) t[3 * i + k] = static_cast<unsigned>(mesh.triangles[i][k]);
  rtcCommitGeometry(geom);
  rtcAttachGeometry(scene, geom);
  rtcReleaseGeometry(geom);
  rtcCommitScene(scene);

  RTCGeometry inst = rtcNewGeometry(impl_->device, RTC_GEOMETRY_TYPE_INSTANCE);
  rtcSetGeometryInstancedScene(inst, scene);
  Impl::Entry e;
  e.scene = scene;
  e.label = label;
  e.color = color;
  e.pose = pose;
  e.instance_id = rtcAttachGeometry(impl_->top, inst);
  rtcReleaseGeometry(inst);
  impl_->entries.push_back(e);
  impl_->dirty = true;
  impl_->check();
  return static_cast<int>(impl_->entries.size()) - 1;
}

void Renderer::set_pose(int handle, const Eigen::Isometry3d& pose) {
  impl_->entries.at(handle).pose = pose;
  impl_->dirty = true;
}

void Renderer::set_visible(int handle, bool visible) {
  impl_->entries.at(handle).visible = visible;
  impl_->dirty = true;
}

RgbdFrame Renderer::render(const pilekit::CameraIntrinsics& K, const Eigen::Isometry3d& T_W_C,
                           int width, int height, double depth_noise, std::mt19937* rng) {
  Impl& im = *impl_;
  if (im.dirty) {
    for (const auto& e : im.entries) {
      RTCGeometry inst = rtcGetGeometry(im.top, e.instance_id);
      const Eigen::Matrix4f M = e.pose.matrix().cast<float>();  // column-major 4x4
      rtcSetGeometryTransform(inst, 0, RTC_FORMAT_FLOAT4X4_COLUMN_MAJOR, M.data());
      rtcSetGeometryMask(inst, e.visible ? 0xFFFFFFFFu : 0u);
      rtcCommitGeometry(inst);
    }
    rtcCommitScene(im.top);
    im.dirty = false;
    im.check();
  }
  RgbdFrame f;
  f.width = width;
  f.height = height;
  f.depth.assign(static_cast<size_t>(width) * height, 0.0f);
  f.rgb.assign(static_cast<size_t>(width) * height * 3, 0);
  f.label.assign(static_cast<size_t>(width) * height, 0);
  const Eigen::Matrix3d R = T_W_C.rotation();
  const Eigen::Vector3d o = T_W_C.translation();
  tbb::parallel_for(0, height, [&](int v) {
    RTCIntersectContext ctx;
    rtcInitIntersectContext(&ctx);
    for (int u = 0; u < width; ++u) {
      const Eigen::Vector3d d_c((u - K.cx) / K.fx, (v - K.cy) / K.fy, 1.0);  // z = 1
      const Eigen::Vector3d d_w = R * d_c;
      RTCRayHit rh;
      rh.ray.org_x = static_cast<float>(o.x());
      rh.ray.org_y = static_cast<float>(o.y());
      rh.ray.org_z = static_cast<float>(o.z());
      rh.ray.dir_x = static_cast<float>(d_w.x());
      rh.ray.dir_y = static_cast<float>(d_w.y());
      rh.ray.dir_z = static_cast<float>(d_w.z());
      rh.ray.tnear = 0.01f;
      rh.ray.tfar = 10.0f;
      rh.ray.mask = 0xFFFFFFFFu;
      rh.ray.flags = 0;
      rh.ray.time = 0;
      rh.hit.geomID = RTC_INVALID_GEOMETRY_ID;
      rh.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
      rtcIntersect1(im.top, &ctx, &rh);
      if (rh.hit.geomID == RTC_INVALID_GEOMETRY_ID) continue;
      // Ray direction has z = 1 in the camera frame, so t is the z depth.
      const size_t idx = static_cast<size_t>(v) * width + u;
      const Impl::Entry* hit = nullptr;
      for (const auto& e : im.entries)
        if (e.instance_id == rh.hit.instID[0]) hit = &e;
      if (hit == nullptr) continue;
      f.depth[idx] = rh.ray.tfar;
      f.label[idx] = hit->label;
      // Ng is in the instance's object frame; shade by |cos| between world normal and the ray.
      Eigen::Vector3d n(rh.hit.Ng_x, rh.hit.Ng_y, rh.hit.Ng_z);
      n = hit->pose.rotation() * n;
      const double shade = 0.35 + 0.65 * std::abs(n.normalized().dot(d_w.normalized()));
      for (int k = 0; k < 3; ++k)
        f.rgb[3 * idx + k] =
            static_cast<uint8_t>(std::clamp(255.0 * hit->color[k] * shade, 0.0, 255.0));
    }
  });
  if (depth_noise > 0 && rng != nullptr) {
    std::normal_distribution<float> n01(0.0f, 1.0f);
    for (float& d : f.depth)
      if (d > 0) d += static_cast<float>(depth_noise) * d * d * n01(*rng);
  }
  return f;
}

Eigen::Isometry3d look_at(const Eigen::Vector3d& eye, const Eigen::Vector3d& target,
                          const Eigen::Vector3d& up) {
  const Eigen::Vector3d z = (target - eye).normalized();
  Eigen::Vector3d x = z.cross(up);
  if (x.norm() < 1e-9) x = z.unitOrthogonal();
  x.normalize();
  const Eigen::Vector3d y = z.cross(x);  // image y points down, away from `up`
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.linear().col(0) = x;
  T.linear().col(1) = y;
  T.linear().col(2) = z;
  T.translation() = eye;
  return T;
}

}  // namespace pilekit_sim
