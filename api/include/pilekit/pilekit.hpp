#pragma once
/// @file pilekit.hpp
/// Umbrella header: everything public in pilekit.

#include "pilekit/buffer.hpp"
#include "pilekit/camera.hpp"
#include "pilekit/collision.hpp"
#include "pilekit/device.hpp"
#include "pilekit/error.hpp"
#include "pilekit/heightmap.hpp"
#include "pilekit/instance_map.hpp"
#include "pilekit/kinematics.hpp"
#include "pilekit/network.hpp"
#include "pilekit/occupancy.hpp"
#include "pilekit/pose_refinement.hpp"
#include "pilekit/safetensors.hpp"
#include "pilekit/tsdf.hpp"
#include "pilekit/version.hpp"
#include "pilekit/view.hpp"
