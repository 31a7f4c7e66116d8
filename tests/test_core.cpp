// Core API: devices and capability queries, errors, rigid transforms, views, owning buffers and the
// CPU backend's info; plus a GPU round trip when a CUDA device is present.

#include <gtest/gtest.h>
#include <hwy/targets.h>
#include <tbb/parallel_for.h>
#include <tbb/task_group.h>

#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <set>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

#include "api/src/validate.hpp"
#include "backends/cpu/block_hash.hpp"
#include "backends/cpu/cpu_info.hpp"
#include "backends/cpu/parallel_for.hpp"
#include "pilekit/pilekit.hpp"
#include "support/bad_input_matrix.hpp"
#include "support/data.hpp"
#include "support/expect_error.hpp"

using namespace pilekit;

namespace {

const ErrorCode kAllCodes[] = {
    ErrorCode::kInvalidArgument, ErrorCode::kNullPointer,       ErrorCode::kBadStride,
    ErrorCode::kShapeMismatch,   ErrorCode::kDeviceUnavailable, ErrorCode::kDeviceMismatch,
    ErrorCode::kUnsupported,     ErrorCode::kResourceLimit,     ErrorCode::kOutOfMemory,
    ErrorCode::kBackendError,    ErrorCode::kIoError,           ErrorCode::kParseError,
};
// Every public Op (api/include/pilekit/device.hpp) and whether this build's CUDA backend
// implements it (supports() in api/src/device.cpp). CoreSupports.TableListsEveryOp fails when an
// Op is added to the enum (with a name) but not here.
struct OpCase {
  Op op;
  bool cuda;
};
const OpCase kAllOps[] = {
    {Op::kHeightmapFromDepth, true},  {Op::kHeightmapFromPoints, true},
    {Op::kHeightmapFillHoles, false}, {Op::kHeightmapDifference, true},
    {Op::kForwardKinematics, true},   {Op::kInverseKinematics, true},
    {Op::kTsdfIntegrate, true},       {Op::kTsdfExtractMesh, false},
    {Op::kTsdfRaycast, true},         {Op::kTsdfSaveLoad, false},
    {Op::kNetworkInference, false},   {Op::kReorientScorerRows, true},
    {Op::kOccupancyUpdate, true},     {Op::kInstanceFusion, false},
    {Op::kSurroundingGrids, false},   {Op::kVoxelizePoints, true},
    {Op::kCollisionLoss, true},       {Op::kRefinePoses, true},
    {Op::kQNetworkScore, true},
};
constexpr int kOpCount = sizeof(kAllOps) / sizeof(kAllOps[0]);

std::string no_gpu_reason() {
  if (!built_with_cuda()) return "pilekit was built without the CUDA backend";
  return "the CUDA runtime reports " + std::to_string(cuda_device_count()) + " devices";
}

}  // namespace

// ---- Device -------------------------------------------------------------------------------------

TEST(CoreDevice, CpuIsAlwaysAvailable) {
  EXPECT_TRUE(Device::cpu().is_available());
  EXPECT_TRUE(Device().is_available());
  EXPECT_TRUE(Device::cpu().is_cpu());
  EXPECT_FALSE(Device::cpu().is_cuda());
  EXPECT_EQ(Device::cpu().type(), Device::Type::kCpu);
  EXPECT_EQ(Device::cpu().index(), 0);
}

TEST(CoreDevice, Names) {
  EXPECT_EQ(Device::cpu().str(), "cpu");
  EXPECT_EQ(Device::cuda(0).str(), "cuda:0");
  EXPECT_EQ(Device::cuda(1).str(), "cuda:1");
  EXPECT_EQ(Device::cuda(12).str(), "cuda:12");
  EXPECT_EQ(Device::cuda().str(), "cuda:0");  // default index
}

TEST(CoreDevice, Accessors) {
  const Device d = Device::cuda(3);
  EXPECT_TRUE(d.is_cuda());
  EXPECT_FALSE(d.is_cpu());
  EXPECT_EQ(d.type(), Device::Type::kCuda);
  EXPECT_EQ(d.index(), 3);
}

TEST(CoreDevice, Equality) {
  EXPECT_TRUE(Device::cpu() == Device::cpu());
  EXPECT_TRUE(Device() == Device::cpu());
  EXPECT_TRUE(Device::cuda(0) == Device::cuda());
  EXPECT_TRUE(Device::cuda(2) == Device::cuda(2));
  EXPECT_FALSE(Device::cuda(0) == Device::cuda(1));
  EXPECT_FALSE(Device::cpu() == Device::cuda(0));
  EXPECT_TRUE(Device::cpu() != Device::cuda(0));
  EXPECT_TRUE(Device::cuda(0) != Device::cuda(1));
  EXPECT_FALSE(Device::cuda(1) != Device::cuda(1));
}

TEST(CoreDevice, CudaAvailabilityMatchesDeviceCount) {
  const int n = cuda_device_count();
  EXPECT_GE(n, 0);
  EXPECT_EQ(Device::cuda(0).is_available(), n > 0);
  EXPECT_EQ(Device::cuda(1).is_available(), n > 1);
  EXPECT_FALSE(Device::cuda(n).is_available());  // one past the last device
  EXPECT_FALSE(Device::cuda(-1).is_available());
  if (!built_with_cuda()) EXPECT_EQ(n, 0);
  EXPECT_EQ(cuda_device_count(), n);  // stable across calls
}

// ---- capability queries -------------------------------------------------------------------------

TEST(CoreSupports, TableListsEveryOp) {
  // The enum is contiguous from 0: values 0 .. kOpCount - 1 are named, kOpCount is not (a new Op
  // with a name makes this fail until it is added to kAllOps).
  std::set<int> listed;
  for (const OpCase& c : kAllOps) listed.insert(static_cast<int>(c.op));
  EXPECT_EQ(static_cast<int>(listed.size()), kOpCount) << "an Op is listed twice";
  for (int i = 0; i < kOpCount; ++i) {
    EXPECT_STRNE(to_string(static_cast<Op>(i)), "unknown") << i;
    EXPECT_EQ(listed.count(i), 1u)
        << "Op " << i << " (" << to_string(static_cast<Op>(i)) << ") is missing from kAllOps";
  }
  EXPECT_STREQ(to_string(static_cast<Op>(kOpCount)), "unknown")
      << "Op " << kOpCount << " (" << to_string(static_cast<Op>(kOpCount))
      << ") exists but is not in kAllOps";
}

TEST(CoreSupports, EveryOpOnCpu) {
  for (const OpCase& c : kAllOps) EXPECT_TRUE(supports(c.op, Device::cpu())) << to_string(c.op);
}

TEST(CoreSupports, CudaFollowsTheBuildAndTheBackendTable) {
  for (Device d : {Device::cuda(0), Device::cuda(1)}) {
    for (const OpCase& c : kAllOps) {
      const bool expect = c.cuda && built_with_cuda();
      EXPECT_EQ(supports(c.op, d), expect) << to_string(c.op) << " on " << d.str();
    }
  }
}

// ---- names and errors ---------------------------------------------------------------------------

TEST(CoreError, EveryErrorCodeHasADistinctName) {
  std::set<std::string> names;
  for (ErrorCode c : kAllCodes) {
    const std::string n = to_string(c);
    EXPECT_NE(n, "Unknown") << static_cast<int>(c);
    EXPECT_FALSE(n.empty()) << static_cast<int>(c);
    names.insert(n);
  }
  EXPECT_EQ(names.size(), sizeof(kAllCodes) / sizeof(kAllCodes[0]));
  EXPECT_STREQ(to_string(ErrorCode::kInvalidArgument), "InvalidArgument");
  EXPECT_STREQ(to_string(ErrorCode::kDeviceUnavailable), "DeviceUnavailable");
  EXPECT_STREQ(to_string(ErrorCode::kResourceLimit), "ResourceLimit");
  EXPECT_STREQ(to_string(ErrorCode::kParseError), "ParseError");
  EXPECT_STREQ(to_string(static_cast<ErrorCode>(999)), "Unknown");  // out-of-range value
}

TEST(CoreError, EveryOpHasADistinctName) {
  std::set<std::string> names;
  for (const OpCase& c : kAllOps) {
    const std::string n = to_string(c.op);
    EXPECT_NE(n, "unknown") << static_cast<int>(c.op);
    EXPECT_FALSE(n.empty()) << static_cast<int>(c.op);
    names.insert(n);
  }
  EXPECT_EQ(static_cast<int>(names.size()), kOpCount);
  EXPECT_STREQ(to_string(Op::kHeightmapFromDepth), "heightmap_from_depth");
  EXPECT_STREQ(to_string(Op::kHeightmapFromPoints), "heightmap_from_points");
  EXPECT_STREQ(to_string(Op::kHeightmapFillHoles), "heightmap_fill_holes");
  EXPECT_STREQ(to_string(Op::kHeightmapDifference), "heightmap_difference");
  EXPECT_STREQ(to_string(static_cast<Op>(999)), "unknown");
}

TEST(CoreError, CarriesCodeAndMessage) {
  const Error e(ErrorCode::kBadStride, "view.strides[0] = -3");
  EXPECT_EQ(e.code(), ErrorCode::kBadStride);
  EXPECT_NE(std::string(e.what()).find("view.strides[0] = -3"), std::string::npos) << e.what();
  // what() = "pilekit: <code>: " + message(); message() is for wrapping with more context
  EXPECT_EQ(e.message(), "view.strides[0] = -3");
  EXPECT_EQ(std::string(e.what()), "pilekit: BadStride: view.strides[0] = -3");
  try {
    throw Error(ErrorCode::kIoError, "cannot open pose.txt");
  } catch (const std::runtime_error& re) {  // catchable as a standard exception
    EXPECT_NE(std::string(re.what()).find("cannot open pose.txt"), std::string::npos) << re.what();
    const Error* pe = dynamic_cast<const Error*>(&re);
    ASSERT_NE(pe, nullptr);
    EXPECT_EQ(pe->code(), ErrorCode::kIoError);
  }
}

// ---- rigid transforms ---------------------------------------------------------------------------

namespace {
Transform rotation_translation() {
  Transform T = Transform::Identity();
  T.linear() = Eigen::AngleAxisd(0.7, Eigen::Vector3d(1, -2, 0.5).normalized()).toRotationMatrix();
  T.translation() = Eigen::Vector3d(0.3, -1.2, 2.5);
  return T;
}
}  // namespace

TEST(CoreRigid, IdentityAndRotationsAreRigid) {
  EXPECT_TRUE(is_rigid(Transform::Identity()));
  EXPECT_TRUE(is_rigid(rotation_translation()));
  EXPECT_TRUE(is_rigid(rotation_translation(), 1e-12));
}

TEST(CoreRigid, NonRigidIsRejected) {
  Transform scaled = rotation_translation();
  scaled.matrix().topLeftCorner<3, 3>() *= 1.01;
  EXPECT_FALSE(is_rigid(scaled));
  Transform nan = rotation_translation();
  nan.matrix()(0, 1) = std::numeric_limits<double>::quiet_NaN();
  EXPECT_FALSE(is_rigid(nan));
  Transform inf_t = rotation_translation();
  inf_t.matrix()(1, 3) = std::numeric_limits<double>::infinity();
  EXPECT_FALSE(is_rigid(inf_t));
  Transform reflection = rotation_translation();
  reflection.matrix().col(2).head<3>() *= -1.0;  // orthonormal but det = -1
  EXPECT_FALSE(is_rigid(reflection));
  EXPECT_FALSE(is_rigid(reflection, 10.0));  // no tolerance makes a reflection rigid
  Transform last_row = rotation_translation();
  last_row.matrix()(3, 2) = 1e-3;
  EXPECT_FALSE(is_rigid(last_row));
  Transform w = rotation_translation();
  w.matrix()(3, 3) = 1.0 + 1e-9;
  EXPECT_FALSE(is_rigid(w));
}

TEST(CoreRigid, ToleranceIsHonoured) {
  Transform T = rotation_translation();
  T.matrix().topLeftCorner<3, 3>() *= 1.0004;  // |R R^T - I| = 8.0016e-4
  EXPECT_TRUE(is_rigid(T));                    // default 1e-3
  EXPECT_FALSE(is_rigid(T, 7e-4));
  EXPECT_TRUE(is_rigid(T, 9e-4));
  Transform U = rotation_translation();
  U.matrix().topLeftCorner<3, 3>() *= 1.0006;  // 1.2e-3
  EXPECT_FALSE(is_rigid(U));
  EXPECT_TRUE(is_rigid(U, 2e-3));
}

TEST(CoreRigid, TransformFromMatrixRoundTrip) {
  Eigen::Matrix4d M = Eigen::Matrix4d::Identity();
  M.topLeftCorner<3, 3>() = rotation_translation().linear();
  M.topRightCorner<3, 1>() = Eigen::Vector3d(0.25, 0.5, -0.75);
  const Transform T = transform_from_matrix(M);
  EXPECT_TRUE(T.matrix() == M);
  EXPECT_TRUE(T.translation() == Eigen::Vector3d(0.25, 0.5, -0.75));
  const Eigen::Vector3d p(1.0, 2.0, 3.0);
  EXPECT_LT((T * p - (M.topLeftCorner<3, 3>() * p + M.topRightCorner<3, 1>())).norm(), 1e-15);
  EXPECT_TRUE(is_rigid(T));
  // No re-orthonormalisation: a slightly scaled rotation is kept bit for bit.
  Eigen::Matrix4d S = M;
  S.topLeftCorner<3, 3>() *= 1.0001;
  EXPECT_TRUE(transform_from_matrix(S).matrix() == S);
}

TEST(CoreRigid, IntrinsicsFromMatrix) {
  Eigen::Matrix3d K;
  K << 585.0, 0.0, 320.5, 0.0, 586.0, 240.25, 0.0, 0.0, 1.0;
  const CameraIntrinsics c = CameraIntrinsics::from_matrix(K);
  EXPECT_EQ(c.fx, 585.0);
  EXPECT_EQ(c.fy, 586.0);
  EXPECT_EQ(c.cx, 320.5);
  EXPECT_EQ(c.cy, 240.25);
  const CameraIntrinsics k = CameraIntrinsics::kinect_default();
  EXPECT_EQ(k.fx, 585.0);
  EXPECT_EQ(k.fy, 585.0);
  EXPECT_EQ(k.cx, 320.0);
  EXPECT_EQ(k.cy, 240.0);
}

// ---- views --------------------------------------------------------------------------------------

static_assert(std::is_convertible<ImageView<float>, ImageView<const float>>::value,
              "mutable -> const view");
static_assert(!std::is_convertible<ImageView<const float>, ImageView<float>>::value,
              "no const -> mutable view");

TEST(CoreView, DefaultIsEmpty) {
  const ImageView<float> v;
  EXPECT_TRUE(v.empty());
  EXPECT_EQ(v.data, nullptr);
  EXPECT_EQ(v.device, Device::cpu());
}

TEST(CoreView, ImageViewStridesAndContiguity) {
  std::vector<float> buf(64);
  const ImageView<float> v = image_view(buf.data(), 3, 4);
  EXPECT_FALSE(v.empty());
  EXPECT_EQ(v.data, buf.data());
  EXPECT_EQ(v.shape[0], 3);
  EXPECT_EQ(v.shape[1], 4);
  EXPECT_EQ(v.strides[0], 4);
  EXPECT_EQ(v.strides[1], 1);
  EXPECT_EQ(v.size(), 12);
  EXPECT_TRUE(v.is_contiguous());
  EXPECT_EQ(v.device, Device::cpu());

  const ImageView<float> padded = image_view(buf.data(), 3, 4, Device::cpu(), 6);
  EXPECT_EQ(padded.strides[0], 6);
  EXPECT_EQ(padded.strides[1], 1);
  EXPECT_EQ(padded.size(), 12);
  EXPECT_FALSE(padded.is_contiguous());

  const ImageView<float> every_second(buf.data(), {3, 4}, {8, 2});
  EXPECT_FALSE(every_second.is_contiguous());
  const ImageView<float> one_row(buf.data(), {1, 4},
                                 {100, 1});  // a size-1 dimension's stride is irrelevant
  EXPECT_TRUE(one_row.is_contiguous());
  const ImageView<float> transposed(buf.data(), {4, 3}, {1, 4});
  EXPECT_FALSE(transposed.is_contiguous());
  const ImageView<float> no_rows(buf.data(), {0, 4}, {4, 1});
  EXPECT_EQ(no_rows.size(), 0);

  const ImageView<float> on_gpu = image_view(buf.data(), 2, 2, Device::cuda(1));
  EXPECT_EQ(on_gpu.device, Device::cuda(1));
}

TEST(CoreView, PointsGridAndArrayViews) {
  std::vector<float> buf(128);
  const PointsView<float> p = points_view(buf.data(), 5);
  EXPECT_EQ(p.shape[0], 5);
  EXPECT_EQ(p.shape[1], 3);
  EXPECT_EQ(p.strides[0], 3);
  EXPECT_EQ(p.strides[1], 1);
  EXPECT_TRUE(p.is_contiguous());
  EXPECT_EQ(p.size(), 15);
  const PointsView<float> padded = points_view(buf.data(), 5, 4);
  EXPECT_EQ(padded.strides[0], 4);
  EXPECT_FALSE(padded.is_contiguous());

  const GridView<float> g = grid_view(buf.data(), 2, 3, 4);
  EXPECT_EQ(g.strides[0], 12);
  EXPECT_EQ(g.strides[1], 4);
  EXPECT_EQ(g.strides[2], 1);
  EXPECT_EQ(g.size(), 24);
  EXPECT_TRUE(g.is_contiguous());

  const ArrayView<float> a = array_view(buf.data(), 7, Device::cuda(2));
  EXPECT_EQ(a.shape[0], 7);
  EXPECT_EQ(a.strides[0], 1);
  EXPECT_EQ(a.size(), 7);
  EXPECT_EQ(a.device, Device::cuda(2));
  EXPECT_TRUE(a.is_contiguous());

  const std::array<std::int64_t, 3> st = contiguous_strides<3>({2, 3, 4});
  EXPECT_EQ(st, (std::array<std::int64_t, 3>{12, 4, 1}));
  EXPECT_EQ(contiguous_strides<1>({7}), (std::array<std::int64_t, 1>{1}));
}

TEST(CoreView, ConstConversionKeepsEverything) {
  std::vector<std::uint8_t> buf(40);
  const ImageView<std::uint8_t> v(buf.data(), {4, 5}, {10, 2}, Device::cuda(1));
  const ImageView<const std::uint8_t> c = v;
  EXPECT_EQ(c.data, buf.data());
  EXPECT_EQ(c.shape, v.shape);
  EXPECT_EQ(c.strides, v.strides);
  EXPECT_EQ(c.device, Device::cuda(1));
  EXPECT_EQ(c.size(), 20);
}

// ---- buffers ------------------------------------------------------------------------------------

TEST(CoreBuffer, CpuRoundTripAndZero) {
  const std::vector<float> host = {1.5f, -2.0f, 3.25f, 0.0f, 1e30f, -1e-30f, 7.0f};
  DeviceBuffer<float> b = DeviceBuffer<float>::from_host(host, Device::cpu());
  EXPECT_EQ(b.size(), host.size());
  EXPECT_EQ(b.device(), Device::cpu());
  ASSERT_NE(b.data(), nullptr);
  EXPECT_EQ(b.to_host(), host);
  EXPECT_EQ(std::memcmp(b.data(), host.data(), host.size() * sizeof(float)), 0);
  b.zero();
  EXPECT_EQ(b.to_host(), std::vector<float>(host.size(), 0.0f));
  std::vector<float> again = {9, 8, 7, 6, 5, 4, 3};
  b.copy_from_host(again.data(), again.size());
  std::vector<float> out(again.size(), -1.0f);
  b.copy_to_host(out.data(), out.size());
  EXPECT_EQ(out, again);
}

TEST(CoreBuffer, ViewsOfTheWholeBuffer) {
  DeviceBuffer<float> b(12, Device::cpu());
  const ArrayView<float> a = b.view();
  EXPECT_EQ(a.data, b.data());
  EXPECT_EQ(a.shape[0], 12);
  EXPECT_EQ(a.device, Device::cpu());
  const ImageView<float> im = b.image(3, 4);
  EXPECT_EQ(im.data, b.data());
  EXPECT_EQ(im.strides[0], 4);
  EXPECT_TRUE(im.is_contiguous());
  const PointsView<float> p = b.points(3, 4);
  EXPECT_EQ(p.shape[0], 3);
  EXPECT_EQ(p.strides[0], 4);
  EXPECT_EQ(b.points(4).shape[0], 4);  // the last point ends at element 12
  EXPECT_EQ(b.image(0, 5).shape[0], 0);
  EXPECT_EQ(b.points(0).shape[0], 0);
}

// Views and typed copies that do not fit the buffer are refused: a view past the end would let
// a kernel write out of bounds, and n * sizeof(T) wrapped around to a small copy (found by a
// review).
TEST(CoreBuffer, ShapesAndCountsBeyondTheBufferAreRefused) {
  DeviceBuffer<float> b(12, Device::cpu());
  // (pairs, not structured bindings: C++17 lambdas cannot capture those)
  for (const auto& rc : std::vector<std::pair<std::int64_t, std::int64_t>>{
           {4, 4}, {13, 1}, {1, 13}, {-1, 3}, {3, -1}, {std::int64_t{1} << 40, std::int64_t{1} << 40}})
    EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.image(rc.first, rc.second); },
                                               ErrorCode::kShapeMismatch,
                                               "DeviceBuffer::image"))
        << rc.first << " x " << rc.second;
  for (const auto& ns : std::vector<std::pair<std::int64_t, std::int64_t>>{
           {5, 3}, {4, 4}, {-1, 3}, {std::int64_t{1} << 62, 3}})
    EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.points(ns.first, ns.second); },
                                               ErrorCode::kShapeMismatch, "DeviceBuffer::points"))
        << ns.first << " points, stride " << ns.second;
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.points(1, 2); }, ErrorCode::kBadStride,
                                             "point_stride"));
  // exact fits with a stride above 3: the last point ends at (n - 1) * stride + 3
  DeviceBuffer<float> eleven(11, Device::cpu()), ten(10, Device::cpu());
  EXPECT_EQ(eleven.points(3, 4).shape[0], 3);
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { ten.points(3, 4); }, ErrorCode::kShapeMismatch));
  DeviceBuffer<float> two(2, Device::cpu());
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { two.points(1); }, ErrorCode::kShapeMismatch));
  const std::vector<float> init = {1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12};
  b.copy_from_host(init.data(), init.size());
  std::vector<float> src(16, -1.0f);
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.copy_from_host(src.data(), 13); },
                                             ErrorCode::kInvalidArgument, "size()"));
  // (SIZE_MAX / 4 + 2) * 4 wraps around to 4 bytes: refused on the count
  const std::size_t wraps = std::numeric_limits<std::size_t>::max() / sizeof(float) + 2;
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.copy_from_host(src.data(), wraps); },
                                             ErrorCode::kInvalidArgument));
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.copy_to_host(src.data(), wraps); },
                                             ErrorCode::kInvalidArgument));
  EXPECT_EQ(b.to_host(), init);
  EXPECT_EQ(src, std::vector<float>(16, -1.0f));
}

TEST(CoreBuffer, CopyRangeErrorsThrowAndLeaveContentsUnchanged) {
  const std::vector<std::uint8_t> init = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};
  RawBuffer raw(init.size(), Device::cpu());
  ASSERT_EQ(raw.bytes(), init.size());
  raw.copy_from_host(init.data(), init.size());
  const std::vector<std::uint8_t> src(64, 0xEE);
  auto contents = [&] {
    std::vector<std::uint8_t> v(init.size());
    raw.copy_to_host(v.data(), v.size());
    return v;
  };
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { raw.copy_from_host(src.data(), 17); },
                                             ErrorCode::kInvalidArgument, "copy_from_host"));
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { raw.copy_from_host(src.data(), 8, 9); },
                                             ErrorCode::kInvalidArgument));
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { raw.copy_from_host(src.data(), 0, 17); },
                                             ErrorCode::kInvalidArgument));
  EXPECT_TRUE(pilekit::testdata::ThrowsError(
      [&] { raw.copy_from_host(src.data(), std::numeric_limits<std::size_t>::max(), 1); },
      ErrorCode::kInvalidArgument));  // offset + bytes wraps around
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { raw.copy_from_host(nullptr, 4); },
                                             ErrorCode::kNullPointer));
  EXPECT_EQ(contents(), init);

  std::vector<std::uint8_t> dst(64, 0x55);
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { raw.copy_to_host(dst.data(), 17); },
                                             ErrorCode::kInvalidArgument, "copy_to_host"));
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { raw.copy_to_host(dst.data(), 4, 14); },
                                             ErrorCode::kInvalidArgument));
  EXPECT_EQ(dst, std::vector<std::uint8_t>(64, 0x55));

  // In-range partial copies land where asked.
  raw.copy_from_host(src.data(), 8, 8);
  std::vector<std::uint8_t> expect = init;
  for (int i = 8; i < 16; ++i) expect[i] = 0xEE;
  EXPECT_EQ(contents(), expect);
  std::uint8_t two[2] = {0, 0};
  raw.copy_to_host(two, 2, 3);
  EXPECT_EQ(two[0], 3);
  EXPECT_EQ(two[1], 4);

  // Typed buffer: one element too many.
  DeviceBuffer<float> b = DeviceBuffer<float>::from_host({1, 2, 3, 4}, Device::cpu());
  const std::vector<float> five(5, 9.0f);
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.copy_from_host(five.data(), 5); },
                                             ErrorCode::kInvalidArgument));
  std::vector<float> out(5, -1.0f);
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.copy_to_host(out.data(), 5); },
                                             ErrorCode::kInvalidArgument));
  EXPECT_EQ(out, std::vector<float>(5, -1.0f));
  EXPECT_EQ(b.to_host(), (std::vector<float>{1, 2, 3, 4}));
}

TEST(CoreBuffer, ZeroSizedBuffer) {
  RawBuffer raw(0, Device::cpu());
  EXPECT_EQ(raw.bytes(), 0u);
  EXPECT_EQ(raw.data(), nullptr);
  EXPECT_NO_THROW(raw.zero());
  EXPECT_NO_THROW(raw.copy_from_host(nullptr, 0));
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { raw.copy_from_host("x", 1); },
                                             ErrorCode::kInvalidArgument));
  const DeviceBuffer<float> b = DeviceBuffer<float>::from_host({}, Device::cpu());
  EXPECT_EQ(b.size(), 0u);
  EXPECT_TRUE(b.to_host().empty());
}

TEST(CoreBuffer, RawBufferMoveLeavesSourceEmpty) {
  RawBuffer a(32, Device::cpu());
  void* p = a.data();
  ASSERT_NE(p, nullptr);
  RawBuffer b(std::move(a));
  EXPECT_EQ(b.data(), p);
  EXPECT_EQ(b.bytes(), 32u);
  EXPECT_EQ(a.data(),
            nullptr);  // NOLINT(bugprone-use-after-move): the moved-from state is the point
  EXPECT_EQ(a.bytes(), 0u);
  RawBuffer c(8, Device::cpu());
  c = std::move(b);
  EXPECT_EQ(c.data(), p);
  EXPECT_EQ(c.bytes(), 32u);
  EXPECT_EQ(b.data(), nullptr);  // NOLINT(bugprone-use-after-move)
  EXPECT_EQ(b.bytes(), 0u);
}

TEST(CoreBuffer, DeviceBufferMoveLeavesSourceEmpty) {
  const std::vector<float> host = {1, 2, 3, 4, 5};
  DeviceBuffer<float> a = DeviceBuffer<float>::from_host(host, Device::cpu());
  const float* p = a.data();
  DeviceBuffer<float> b(std::move(a));
  EXPECT_EQ(b.data(), p);
  EXPECT_EQ(b.size(), host.size());
  EXPECT_EQ(b.to_host(), host);
  EXPECT_EQ(a.data(), nullptr);  // NOLINT(bugprone-use-after-move)
  EXPECT_EQ(a.size(), 0u) << "a moved-from DeviceBuffer must not report elements it no longer owns";
  EXPECT_EQ(a.view().shape[0], 0);
  DeviceBuffer<float> c(2, Device::cpu());
  c = std::move(b);
  EXPECT_EQ(c.data(), p);
  EXPECT_EQ(c.size(), host.size());
  EXPECT_EQ(c.to_host(), host);
  EXPECT_EQ(b.data(), nullptr);  // NOLINT(bugprone-use-after-move)
  EXPECT_EQ(b.size(), 0u) << "a moved-from DeviceBuffer must not report elements it no longer owns";
}

TEST(CoreBuffer, AbsurdSizesAreRefusedBeforeAllocating) {
  EXPECT_TRUE(pilekit::testdata::ThrowsError(
      [] { RawBuffer r(std::size_t{1} << 50, Device::cpu()); }, ErrorCode::kResourceLimit));
  EXPECT_TRUE(pilekit::testdata::ThrowsError(
      [] { DeviceBuffer<float> b(std::size_t{1} << 48, Device::cpu()); },
      ErrorCode::kResourceLimit));  // 2^50 bytes
  // n * sizeof(T) must not wrap around to a small allocation: 2^61 doubles are 2^64 bytes.
  EXPECT_TRUE(pilekit::testdata::ThrowsError(
      [] { DeviceBuffer<double> b(std::size_t{1} << 61, Device::cpu()); },
      ErrorCode::kResourceLimit));
}

TEST(CoreBuffer, UnavailableCudaDeviceIsRefused) {
  // A negative index never exists, with or without a GPU.
  EXPECT_TRUE(pilekit::testdata::ThrowsError([] { RawBuffer r(16, Device::cuda(-1)); },
                                             ErrorCode::kDeviceUnavailable, "cuda:-1"));
  if (Device::cuda(0).is_available()) GTEST_SKIP() << "a CUDA device is present";
  EXPECT_TRUE(pilekit::testdata::ThrowsError([] { RawBuffer r(16, Device::cuda(0)); },
                                             ErrorCode::kDeviceUnavailable, "cuda:0"));
  EXPECT_TRUE(pilekit::testdata::ThrowsError([] { DeviceBuffer<float> b(4, Device::cuda(0)); },
                                             ErrorCode::kDeviceUnavailable));
  EXPECT_TRUE(pilekit::testdata::ThrowsError(
      [] { (void)DeviceBuffer<float>::from_host({1.0f}, Device::cuda(0)); },
      ErrorCode::kDeviceUnavailable));
  EXPECT_TRUE(pilekit::testdata::ThrowsError([] { synchronize(Device::cuda(0)); },
                                             ErrorCode::kDeviceUnavailable, "cuda:0"));
}

TEST(CoreBuffer, SynchronizeCpuIsANoOp) { EXPECT_NO_THROW(synchronize(Device::cpu())); }

// ---- CPU backend info
// -----------------------------------------------------------------------------

TEST(CoreCpu, ThreadCountAndSimdTarget) {
  EXPECT_GE(cpu_thread_count(), 1);
  // On a CPU Highway finds AVX2-capable, with that target compiled, the dispatched target is AVX2
  // or an AVX-512 one (it could fall back to "scalar" unnoticed before; found by a review).
  const std::string t = cpu_simd_target();
  EXPECT_FALSE(t.empty());
  // (Highway's own detection: its AVX2 target needs more than avx2 and fma, e.g. BMI2, F16C)
  if ((hwy::SupportedTargets() & cpu::compiled_simd_targets() & HWY_AVX2) != 0)
    EXPECT_TRUE(t == "AVX2" || t.rfind("AVX3", 0) == 0 || t.rfind("AVX10", 0) == 0) << t;
}

// ---- CUDA
// -------------------------------------------------------------------------------------------

TEST(CoreCuda, DeviceBufferRoundTripThroughTheGpu) {
  if (!Device::cuda(0).is_available()) GTEST_SKIP() << "no CUDA device: " << no_gpu_reason();
  const Device gpu = Device::cuda(0);
  std::vector<float> host(1000);
  for (std::size_t i = 0; i < host.size(); ++i) host[i] = 0.5f * static_cast<float>(i) - 100.0f;
  DeviceBuffer<float> b = DeviceBuffer<float>::from_host(host, gpu);
  EXPECT_EQ(b.device(), gpu);
  EXPECT_EQ(b.size(), host.size());
  EXPECT_NE(b.data(), nullptr);
  EXPECT_EQ(b.to_host(), host);
  b.zero();
  synchronize(gpu);
  EXPECT_EQ(b.to_host(), std::vector<float>(host.size(), 0.0f));
  // Range errors are reported before touching device memory.
  std::vector<float> big(host.size() + 1, 1.0f);
  EXPECT_TRUE(pilekit::testdata::ThrowsError([&] { b.copy_from_host(big.data(), big.size()); },
                                             ErrorCode::kInvalidArgument));
  EXPECT_EQ(b.to_host(), std::vector<float>(host.size(), 0.0f));
}

// The CPU backend's loops hand an exception thrown in a chunk back to the caller (oneTBB does;
// the std::thread loops of ThreadSanitizer builds catch it per thread and rethrow after the
// joins), and the loops work normally afterwards.
TEST(ParallelFor, ChunkExceptionReachesTheCaller) {
  std::atomic<int> chunks_run{0};
  EXPECT_THROW(cpu::parallel_chunks(64, 4,
                                    [&](int c, std::int64_t, std::int64_t) {
                                      ++chunks_run;
                                      if (c == 2) throw std::runtime_error("chunk 2");
                                    }),
               std::runtime_error);
  EXPECT_GE(chunks_run.load(), 1);
  EXPECT_THROW(cpu::parallel_for(
                   10000,
                   [](std::int64_t i) {
                     if (i == 9999) throw std::range_error("last element");
                   },
                   16),
               std::range_error);
  std::atomic<std::int64_t> sum{0};
  cpu::parallel_for(1000, [&](std::int64_t i) { sum += i; }, 1);
  EXPECT_EQ(sum.load(), 499500);
}

// A loop started by a task whose group is being cancelled (a caller's tbb::parallel_for over
// several volumes, one of whose iterations threw) runs to its end: the library's loops run in
// isolated contexts. Bound to the caller's cancelled context, tbb::parallel_for returned at
// once with none of its tasks run (found by a review).
TEST(ParallelFor, LoopsInACancelledTaskGroupRunToTheEnd) {
#ifdef PILEKIT_STD_THREADS
  GTEST_SKIP() << "ThreadSanitizer builds run the loops on std::threads (no oneTBB contexts)";
#endif
  std::atomic<std::int64_t> elements{0}, chunk_elements{0}, tasks{0};
  tbb::task_group_context outer;
  tbb::parallel_for(
      0, 1,
      [&](int) {
        outer.cancel_group_execution();
        cpu::parallel_for(
            100000, [&](std::int64_t) { ++elements; }, 16);
        cpu::parallel_chunks(100000, 64,
                             [&](int, std::int64_t b, std::int64_t e) { chunk_elements += e - b; });
        ++tasks;
      },
      outer);
  EXPECT_EQ(tasks.load(), 1);
  EXPECT_TRUE(outer.is_group_execution_cancelled());
  EXPECT_EQ(elements.load(), 100000);
  EXPECT_EQ(chunk_elements.load(), 100000);
}

// The same inside the library: a TSDF volume and an occupancy map updated, and a mesh extracted,
// by a task whose group is cancelled equal those of an ordinary call. Before, the block list and
// the depth conversion came back empty there: the volume stayed empty (or fused unconverted
// depth) and the map's update returned half done.
TEST(ParallelFor, VolumesUpdatedInACancelledTaskGroupMatchOrdinaryCalls) {
#ifdef PILEKIT_STD_THREADS
  GTEST_SKIP() << "ThreadSanitizer builds run the loops on std::threads (no oneTBB contexts)";
#endif
  const auto s = testdata::make_synthetic_scene(3, 240, 320);
  TsdfConfig c;
  c.voxel_size = 0.004;
  c.truncation = 0.02;
  TsdfFrame f;
  f.depth = DepthImage(s.depth_u16(), 0.001);
  f.intrinsics = s.K;
  f.T_W_C = s.T_W_C;
  OccupancyMapConfig oc;
  oc.voxel_size = 0.01;
  TsdfVolume a(c), b(c);
  OccupancyMap oa(oc), ob(oc);
  a.integrate(f);
  oa.insert_depth(f.depth, s.K, s.T_W_C);
  TsdfMesh mb;
  tbb::task_group_context outer;
  tbb::parallel_for(
      0, 1,
      [&](int) {
        outer.cancel_group_execution();
        b.integrate(f);
        ob.insert_depth(f.depth, s.K, s.T_W_C);
        mb = b.extract_mesh();
      },
      outer);
  const TsdfMesh ma = a.extract_mesh();
  EXPECT_GT(ma.triangle_count(), 1000u);
  EXPECT_EQ(ma.vertices, mb.vertices);
  EXPECT_EQ(ma.triangles, mb.triangles);
  const auto va = oa.observed_voxels(), vb = ob.observed_voxels();
  EXPECT_GT(va.size(), 1000u);
  ASSERT_EQ(va.size(), vb.size());
  for (std::size_t i = 0; i < va.size(); ++i) {
    ASSERT_EQ(va[i].key, vb[i].key) << i;
    ASSERT_EQ(va[i].log_odds, vb[i].log_odds) << i;
  }
}

// The loops that change a map in place run every chunk (element) once, also when the parallel
// loop stops early (oneTBB cannot allocate a task: std::bad_alloc after the chunks it started): a
// stand-in loop runs chunks 0, 3 and 5 of 8, then throws; the rest run on the calling thread.
TEST(ParallelFor, EveryChunkRunsOnceWhenTheLoopFails) {
  for (int fail_at : {-1, 0, 3, 8}) {
    std::vector<int> runs(8, 0);
    std::vector<std::int64_t> covered(100, 0);
    auto f = [&](int c, std::int64_t b, std::int64_t e) {
      ++runs[c];
      for (std::int64_t i = b; i < e; ++i) ++covered[i];
    };
    cpu::run_every_chunk(100, 8, f, [&](std::int64_t n, int chunks, const auto& g) {
      int started = 0;
      for (int c : {0, 3, 5, 1, 2, 4, 6, 7}) {
        if (started++ == fail_at) throw std::bad_alloc();
        g(c, n * c / chunks, n * (c + 1) / chunks);
      }
      if (fail_at == 8) throw std::bad_alloc();  // after all of them
    });
    EXPECT_EQ(runs, std::vector<int>(8, 1)) << "fail at " << fail_at;
    EXPECT_EQ(covered, std::vector<std::int64_t>(100, 1)) << "fail at " << fail_at;
  }
  std::atomic<std::int64_t> sum{0};
  cpu::parallel_chunks_all(1000, 7, [&](int, std::int64_t b, std::int64_t e) {
    for (std::int64_t i = b; i < e; ++i) sum += i;
  });
  EXPECT_EQ(sum.load(), 499500);
  // Per element: a stand-in loop that runs the odd elements below 40, then throws.
  for (bool fail : {false, true}) {
    std::vector<int> runs(100, 0);
    cpu::run_every_element(
        100, [&](std::int64_t i) { ++runs[i]; },
        [&](std::int64_t n, const auto& g) {
          for (std::int64_t i = 1; i < n; i += 2) {
            if (fail && i > 40) throw std::bad_alloc();
            g(i);
          }
          for (std::int64_t i = 0; i < n; i += 2) g(i);
        });
    EXPECT_EQ(runs, std::vector<int>(100, 1)) << "fail " << fail;
  }
  // A loop that returns without running everything (a cancelled task group): the rest run here.
  std::vector<int> runs(50, 0);
  cpu::run_every_element(
      50, [&](std::int64_t i) { ++runs[i]; },
      [&](std::int64_t n, const auto& g) {
        for (std::int64_t i = 0; i < n; i += 3) g(i);
      });
  EXPECT_EQ(runs, std::vector<int>(50, 1));
  // An exception of the body itself reaches the caller; its element is not run again.
  std::fill(runs.begin(), runs.end(), 0);
  EXPECT_THROW(cpu::run_every_element(
                   50,
                   [&](std::int64_t i) {
                     ++runs[i];
                     if (i == 7) throw std::range_error("element 7");
                   },
                   [&](std::int64_t n, const auto& g) {
                     for (std::int64_t i = 0; i < n; ++i) g(i);
                   }),
               std::range_error);
  EXPECT_EQ(runs, std::vector<int>(50, 1));
  // A loop that fails and bodies that throw, both in the loop (element 0) and in the elements run
  // after it (5): every element still runs once and the first error arrives (an exception in the
  // run after the loop escaped at once before, leaving 6..9 unrun; found by a review).
  std::vector<int> ten(10, 0);
  try {
    cpu::run_every_element(
        10,
        [&](std::int64_t i) {
          ++ten[i];
          if (i == 0) throw std::range_error("element 0");
          if (i == 5) throw std::logic_error("element 5");
        },
        [&](std::int64_t, const auto& g) {
          g(0);
          g(1);
          throw std::bad_alloc();
        });
    ADD_FAILURE() << "no exception";
  } catch (const std::range_error&) {
  } catch (...) {
    ADD_FAILURE() << "not the first error";
  }
  EXPECT_EQ(ten, std::vector<int>(10, 1));
  sum = 0;
  cpu::parallel_for_all(
      1000, [&](std::int64_t i) { sum += i; }, 16);
  EXPECT_EQ(sum.load(), 499500);
}

// ---- block indexes: a failed allocation leaves them as they were -------------------------------

namespace pilekit {
namespace {

// A table of 600 keys, then a growth request far past an address-space cap (2^27 keys: 2^28
// slots, 3 GiB): the allocation fails and every key must still be found with its id. With the
// old growth order (slots swapped out before the new ones were allocated) every find failed.
// The same for a growth by insertion: a table at half of 2^21 slots (24 MiB) whose next
// insertion needs 48 MiB more; and a pool that fails part way must give its new chunks back.
TEST(BlockIndex, FailedGrowthLeavesTheTablesAsTheyWere) {
  cpu::BlockHash hash, table;
  cpu::BlockPool<float> pool(512, 4);
  for (int i = 0; i < 600; ++i) EXPECT_TRUE(hash.insert(1000u + 7u * i, i));
  EXPECT_FALSE(hash.insert(1000u, 5));  // present: kept as it was
  EXPECT_EQ(hash.find(1000u), 0);
  constexpr int kFull = 1 << 20;
  table.reserve(kFull);
  for (int i = 0; i < kFull; ++i) table.insert(1000u + 7u * i, i);
  ASSERT_EQ(table.slots(), std::size_t{1} << 21);
  pool.resize(10);
  pool.block(9)[511] = 42.0f;
  const std::size_t hash_bytes = hash.bytes();
  {
    testdata::AddressSpaceCap cap(std::uint64_t{32} << 20);
    if (!cap.active()) GTEST_SKIP() << "address-space cap unavailable (sanitizer build)";
    EXPECT_THROW(hash.reserve(std::size_t{1} << 27), std::bad_alloc);
    EXPECT_THROW(table.insert(5, 5), std::bad_alloc);
    // 4-block chunks of 8 KiB: fails after some chunks were added; they must be given back
    EXPECT_THROW(pool.resize(std::size_t{1} << 20), std::bad_alloc);
  }
  for (int i = 0; i < 600; ++i) ASSERT_EQ(hash.find(1000u + 7u * i), i);
  for (int i = 0; i < kFull; ++i) ASSERT_EQ(table.find(1000u + 7u * i), i);
  EXPECT_EQ(hash.find(3), -1);
  EXPECT_EQ(table.find(5), -1);
  EXPECT_EQ(hash.size(), 600u);
  EXPECT_EQ(hash.bytes(), hash_bytes);
  EXPECT_EQ(table.size(), std::size_t{kFull});
  EXPECT_EQ(table.slots(), std::size_t{1} << 21);
  EXPECT_EQ(pool.size(), 10u);
  EXPECT_EQ(pool.capacity(), 12u);
  EXPECT_EQ(pool.block(9)[511], 42.0f);
}

}  // namespace
}  // namespace pilekit

// ---- view helpers (found by a review) ---------------------------------------------------------

// image_view takes -1 as "dense"; any other stride goes to the checks (a negative row stride was
// made dense, so a bottom-up image read the wrong pixels without an error). A size-1 dimension's
// stride is not an overlap (as in is_contiguous). Products that overflow saturate, so the checks
// see a size beyond the limit instead of a wrapped one.
TEST(Views, StridesAreCheckedNotRewritten) {
  std::vector<float> a(6, 1.0f), b(6, 1.0f);
  const auto dense = image_view<const float>(a.data(), 2, 3);
  EXPECT_EQ(dense.strides[0], 3);
  const auto bottom_up = image_view<const float>(a.data() + 3, 2, 3, Device::cpu(), -3);
  EXPECT_EQ(bottom_up.strides[0], -3);
  EXPECT_TRUE(
      testdata::ThrowsError([&] { heightmap_difference(bottom_up, dense, {}, {}, 0.004, 0.01); },
                            ErrorCode::kBadStride, "before"));
  // one row, any row stride: a valid view
  const ImageView<const float> one_row(b.data(), {1, 4}, {1, 1});
  EXPECT_TRUE(one_row.is_contiguous());
  EXPECT_NO_THROW(heightmap_difference(one_row, one_row, {}, {}, 0.004, 0.01));
  const auto huge =
      grid_view<const float>(a.data(), 1, std::int64_t{1} << 32, std::int64_t{1} << 32);
  EXPECT_EQ(huge.strides[0], INT64_MAX);
  EXPECT_EQ(huge.size(), INT64_MAX);
  EXPECT_EQ(contiguous_strides<3>({1, std::int64_t{1} << 40, std::int64_t{1} << 40})[0], INT64_MAX);
  // A size-1 dimension between two stepped ones does not hide their overlap: 4 x 1 x 3 with
  // strides (1, 1, 1) overlaps (found by the session's diff review); with (3, 1, 1) it does not.
  std::vector<std::uint8_t> px(12);
  EXPECT_TRUE(testdata::ThrowsError(
      [&] {
        detail::check_view(TensorView<const std::uint8_t, 3>(px.data(), {4, 1, 3}, {1, 1, 1}),
                           "colour");
      },
      ErrorCode::kBadStride, "rows overlap"));
  EXPECT_NO_THROW(detail::check_view(
      TensorView<const std::uint8_t, 3>(px.data(), {4, 1, 3}, {3, 1, 1}), "colour"));
  EXPECT_NO_THROW(detail::check_view(
      TensorView<const std::uint8_t, 3>(px.data(), {4, 1, 3}, {3, 7, 1}), "colour"));
}
