// Library-level exports for the Python loader (twin/physics/native/__init__.py): the MuJoCo version the
// library was compiled against (checked against mujoco.mj_version() before anything else), and
// the registry slot of a plugin by name (to tell which plugin a model's instance is).

#include <mujoco/mujoco.h>

#include "ubvms_plugins.h"

UBVMS_EXPORT int ubvms_mujoco_version_header(void) { return mjVERSION_HEADER; }

UBVMS_EXPORT int ubvms_plugin_slot(const char* name) {
  int slot = -1;
  if (!mjp_getPlugin(name, &slot)) {
    return -1;
  }
  return slot;
}
