#pragma once
// A test chain for the kinematics kernels' general branches (tests/test_kinematics_kdl.cpp and,
// on a GPU, tests/test_kinematics_cuda.cpp).

#include "pilekit/kinematics.hpp"

namespace pilekit {
namespace testdata {

// A chain whose joints the Panda never has: revolute joints about axes other than z (x, -y, a
// general unit axis, continuous about a diagonal) and prismatic joints along z and along a
// tilted axis, with rotated origins. These take the kernel's Rodrigues and prismatic branches
// (FK and Jacobian), which the Panda's z-axis joints never reach.
inline const char* const kOddChainUrdf = R"(<robot name="odd">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="l3"/><link name="l4"/>
  <link name="l5"/><link name="l6"/><link name="l7"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.05 0 0.2" rpy="0.3 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-0.1" upper="0.3" effort="1" velocity="1"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0.1 0.15" rpy="0 0.5 0.2"/><axis xyz="0.2672612 0.5345225 0.8017837"/>
    <limit lower="-2.5" upper="2.5" effort="1" velocity="1"/></joint>
  <joint name="j4" type="prismatic"><parent link="l3"/><child link="l4"/>
    <origin xyz="0 0 0.05" rpy="0.1 0.2 0.3"/><axis xyz="0.6 0 0.8"/>
    <limit lower="-0.2" upper="0.2" effort="1" velocity="1"/></joint>
  <joint name="j5" type="revolute"><parent link="l4"/><child link="l5"/>
    <origin xyz="0 0 0.1" rpy="-1.5707963 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" effort="1" velocity="1"/></joint>
  <joint name="j6" type="revolute"><parent link="l5"/><child link="l6"/>
    <origin xyz="0.08 0 0" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/></joint>
  <joint name="j7" type="continuous"><parent link="l6"/><child link="l7"/>
    <origin xyz="0 0 0.07" rpy="0 0 0.4"/><axis xyz="0 0.7071068 0.7071068"/></joint>
  <joint name="jt" type="fixed"><parent link="l7"/><child link="tip"/>
    <origin xyz="0 0.02 0.05" rpy="0 0 0"/></joint>
</robot>)";

inline KinematicChain odd_chain() {
  return KinematicChain::from_urdf_string(kOddChainUrdf, "base", "tip");
}

}  // namespace testdata
}  // namespace pilekit
