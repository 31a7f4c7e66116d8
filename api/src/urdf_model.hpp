// Owning a parsed urdfdom model safely.
//
// urdfdom links hold shared_ptrs to their child links and joints. A URDF in which a joint's child
// is its own parent (or any loop that still leaves exactly one root) therefore parses into a
// reference cycle that is never freed, and a walk up the parents never ends. UrdfModel breaks
// the links' pointers when it goes out of scope; callers that walk parents bound the walk by the
// number of links.
#pragma once

#include <urdf_model/model.h>
#include <urdf_parser/urdf_parser.h>

#include <exception>
#include <string>
#include <utility>

#include "api/src/validate.hpp"

namespace pilekit::detail {

class UrdfModel {
 public:
  explicit UrdfModel(urdf::ModelInterfaceSharedPtr model) : model_(std::move(model)) {}
  UrdfModel(const UrdfModel&) = delete;
  UrdfModel& operator=(const UrdfModel&) = delete;
  ~UrdfModel() {
    if (!model_) return;
    for (auto& kv : model_->links_) {
      if (!kv.second) continue;
      kv.second->child_links.clear();
      kv.second->child_joints.clear();
      kv.second->parent_joint.reset();
    }
  }
  const urdf::ModelInterfaceSharedPtr& get() const { return model_; }
  const urdf::ModelInterface* operator->() const { return model_.get(); }
  explicit operator bool() const { return static_cast<bool>(model_); }

  /// Parses URDF text (`from_file`: the text is a path) or throws kParseError "<label> does not
  /// parse[: why]". urdfdom logs parse problems through console_bridge; the Error is what
  /// callers see.
  static UrdfModel parse(const std::string& text, bool from_file, const std::string& label) {
    urdf::ModelInterfaceSharedPtr parsed;
    try {
      parsed = from_file ? urdf::parseURDFFile(text) : urdf::parseURDF(text);
    } catch (const std::bad_alloc&) {  // (was reported as a parse error; found by a review)
      fail(ErrorCode::kOutOfMemory, label + ": out of memory while parsing");
    } catch (const std::exception& e) {
      fail(ErrorCode::kParseError, label + " does not parse: " + e.what());
    }
    if (!parsed) fail(ErrorCode::kParseError, label + " does not parse");
    return UrdfModel(std::move(parsed));
  }

 private:
  urdf::ModelInterfaceSharedPtr model_;
};

}  // namespace pilekit::detail
