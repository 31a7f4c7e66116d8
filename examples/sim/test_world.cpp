// The simulated world the pick demo executes in (examples/sim/world.*): ray hits, kinematic
// bodies that push objects, and suction that carries the held object without the robot
// pushing it.
#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <vector>

#include "examples/sim/mesh.hpp"
#include "examples/sim/world.hpp"

namespace {

using pilekit_sim::ObjectModel;
using pilekit_sim::World;

ObjectModel cube(float half) {
  ObjectModel m;
  m.name = "cube";
  m.shape = ObjectModel::Shape::kBox;
  m.half_extents = Eigen::Vector3f::Constant(half);
  m.visual = pilekit_sim::make_box(m.half_extents);
  return m;
}

Eigen::Isometry3d at(double x, double y, double z) {
  Eigen::Isometry3d T = Eigen::Isometry3d::Identity();
  T.translation() = Eigen::Vector3d(x, y, z);
  return T;
}

// Two 4 cm cubes resting on the table, side by side.
struct TwoCubes : ::testing::Test {
  World world;
  void SetUp() override {
    world.add_table(Eigen::Vector2d(0.5, 0.0), 0.4);
    world.add_object(cube(0.02f), at(0.5, 0.0, 0.02));
    world.add_object(cube(0.02f), at(0.6, 0.0, 0.02));
    world.step(0.5);
  }
};

TEST_F(TwoCubes, FirstObjectHitNamesTheObjectAndTheDistance) {
  double d = 0;
  // straight down onto cube 1: its top face is at z = 0.04
  EXPECT_EQ(world.first_object_hit({0.6, 0.0, 0.3}, {0.6, 0.0, -0.1}, &d), 1);
  EXPECT_NEAR(d, 0.26, 5e-3);  // within the shapes' collision margins
  // onto the table between the cubes: no object
  EXPECT_EQ(world.first_object_hit({0.55, 0.0, 0.3}, {0.55, 0.0, -0.1}, &d), -1);
  EXPECT_EQ(d, -1.0);
  // a segment that ends above the cube: no hit
  EXPECT_EQ(world.first_object_hit({0.5, 0.0, 0.3}, {0.5, 0.0, 0.1}, &d), -1);
  // through both: the nearer one
  EXPECT_EQ(world.first_object_hit({0.3, 0.0, 0.02}, {0.8, 0.0, 0.02}, &d), 0);
  EXPECT_NEAR(d, 0.18, 5e-3);  // within the shapes' collision margins
  // a kinematic body in the way is not an object: the cube behind it is reported
  const int k =
      world.add_kinematic({pilekit_sim::make_box({0.01f, 0.01f, 0.01f})}, at(0.5, 0, 0.1));
  (void)k;
  EXPECT_EQ(world.first_object_hit({0.5, 0.0, 0.3}, {0.5, 0.0, -0.1}, &d), 0);
  EXPECT_NEAR(d, 0.26, 5e-3);  // within the shapes' collision margins
}

TEST_F(TwoCubes, KinematicBodySweptThroughAnObjectPushesIt) {
  const Eigen::Vector3d before = world.object_pose(0).translation();
  const int k =
      world.add_kinematic({pilekit_sim::make_box({0.01f, 0.03f, 0.01f})}, at(0.4, 0, 0.02));
  for (int s = 1; s <= 60; ++s) {  // 10 cm in +x over 0.25 s, into cube 0
    world.set_kinematic_pose(k, at(0.4 + 0.1 * s / 60.0, 0, 0.02));
    world.step(1.0 / 240.0);
  }
  world.step(0.5);
  EXPECT_GT(world.object_pose(0).translation().x() - before.x(), 0.01);
}

TEST_F(TwoCubes, SuctionCarriesTheHeldObjectAndTheHolderDoesNotPushIt) {
  // a tool on top of cube 0 and a second kinematic body of the same robot (a "finger") that
  // overlaps the cube's side, as fingers behind a suction cup may on a curved surface: once the
  // cube is attached to the tool, the finger must not push it out of the grip
  const int tool =
      world.add_kinematic({pilekit_sim::make_box({0.01f, 0.01f, 0.01f})}, at(0.5, 0.0, 0.05));
  const int finger =
      world.add_kinematic({pilekit_sim::make_box({0.01f, 0.01f, 0.02f})}, at(0.475, 0.0, 0.04));
  world.attach(0, tool);
  EXPECT_EQ(world.attached_object(), 0);
  const Eigen::Vector3d offset =
      world.object_pose(0).translation() - Eigen::Vector3d(0.5, 0.0, 0.05);
  for (int s = 1; s <= 120; ++s) {  // lift 20 cm over 0.5 s
    const double up = 0.2 * s / 120.0;
    world.set_kinematic_pose(tool, at(0.5, 0.0, 0.05 + up));
    world.set_kinematic_pose(finger, at(0.475, 0.0, 0.04 + up));
    world.step(1.0 / 240.0);
  }
  const Eigen::Vector3d held = world.object_pose(0).translation();
  // (the constraint lags the tool by about one step, 1.7 mm; a pushing finger moved the cube
  // 6 mm off its grip in this set-up)
  EXPECT_LT((held - (Eigen::Vector3d(0.5, 0.0, 0.25) + offset)).norm(), 0.003);
  // the other cube stayed where it was
  EXPECT_LT((world.object_pose(1).translation() - Eigen::Vector3d(0.6, 0.0, 0.02)).norm(), 0.005);
  world.detach();
  EXPECT_EQ(world.attached_object(), -1);
  world.step(1.0);
  EXPECT_LT(world.object_pose(0).translation().z(), 0.05);  // dropped back onto the table
}

TEST_F(TwoCubes, ClearEmptiesTheWorld) {
  world.attach(0, world.add_kinematic({pilekit_sim::make_box({0.01f, 0.01f, 0.01f})},
                                      at(0.5, 0, 0.05)));
  ASSERT_EQ(world.num_objects(), 2);
  world.clear();
  EXPECT_EQ(world.num_objects(), 0);
  EXPECT_EQ(world.attached_object(), -1);
  EXPECT_EQ(world.top_z(), 0.0);
  double d = 0;
  EXPECT_EQ(world.first_object_hit({0.6, 0.0, 0.3}, {0.6, 0.0, -0.1}, &d), -1);
  // and it is usable again
  world.add_table(Eigen::Vector2d(0.5, 0.0), 0.4);
  EXPECT_EQ(world.add_object(cube(0.02f), at(0.5, 0.0, 0.02)), 0);
  EXPECT_TRUE(world.settle(2.0));
}

}  // namespace

namespace {

// Piles (KERNEL_SPEC section 7: random spawn poses, simulated until at rest): a pile of the
// procedural shapes settles with every object on the table; one that cannot settle within its
// time budget is regenerated and, when no attempt settles, reported as failed with the world
// left empty.
TEST(Pile, SettlesOnTheTableOrIsReportedAsFailed) {
  const std::vector<pilekit_sim::ObjectModel> models = pilekit_sim::procedural_models();
  pilekit_sim::PileOptions o;
  o.num_objects = 6;
  {
    std::mt19937 rng(5);
    pilekit_sim::World world;
    const int attempts = pilekit_sim::build_pile(world, models, o, rng);
    ASSERT_GE(attempts, 1);
    ASSERT_EQ(world.num_objects(), 6);
    for (int i = 0; i < world.num_objects(); ++i) {
      const Eigen::Vector3d p = world.object_pose(i).translation();
      EXPECT_LT(std::abs(p.x() - o.center.x()), o.table_half_size);
      EXPECT_LT(std::abs(p.y() - o.center.y()), o.table_half_size);
      EXPECT_GT(p.z(), 0.0);
      // at rest: a further second of simulation barely moves it
      world.step(1.0);
      EXPECT_LT((world.object_pose(i).translation() - p).norm(), 0.01) << i;
    }
  }
  {
    // 1/240 s is far too short for dropped objects to come to rest: every attempt fails
    o.max_settle_seconds = 1.0 / 240.0;
    std::mt19937 rng(5);
    pilekit_sim::World world;
    EXPECT_EQ(pilekit_sim::build_pile(world, models, o, rng, 2), 0);
    EXPECT_EQ(world.num_objects(), 0);
  }
}

}  // namespace
