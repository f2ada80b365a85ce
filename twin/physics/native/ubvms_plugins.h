// Shared by the plugins of libubvms_plugins (every *.cc in twin/physics/native/ is compiled into it).
//
// Each plugin file registers its plugins from its own mjPLUGIN_LIB_INIT(<distinct name>) and
// should start it with `if (!ubvms::RuntimeMatchesHeaders("<plugin name>")) return;`, so that a
// library loaded into a MuJoCo other than the one it was compiled against registers nothing
// (the Python loader, twin/physics/native/__init__.py, refuses such a library before that with a clear
// error; this is the second line of defence for a plain mj_loadPluginLibrary).

#ifndef UBVMS_TWIN_NATIVE_UBVMS_PLUGINS_H_
#define UBVMS_TWIN_NATIVE_UBVMS_PLUGINS_H_

#include <mujoco/mujoco.h>

#include <cctype>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#define UBVMS_EXPORT extern "C" __attribute__((visibility("default")))

// mjVERSION_HEADER of the headers this library was compiled against, and the registry slot of a
// plugin by name or -1 (defined in version.cc, for the Python loader).
UBVMS_EXPORT int ubvms_mujoco_version_header(void);
UBVMS_EXPORT int ubvms_plugin_slot(const char* name);

namespace ubvms {

// Whether the running libmujoco is the version this library was compiled against; if not,
// says so with mju_warning (naming `what`) and returns false.
inline bool RuntimeMatchesHeaders(const char* what) {
  const int running = mj_version();
  if (running == mjVERSION_HEADER) {
    return true;
  }
  mju_warning("%s: libubvms_plugins was built against MuJoCo %d, running %d: not registered; "
              "reinstall with pip install -e .", what, mjVERSION_HEADER, running);
  return false;
}

// "plugin 'ubvms.fluid' instance 'name'" (or without the instance name when it has none), for
// error messages.
inline std::string InstanceLabel(const mjModel* m, int instance, const char* plugin) {
  std::string label = std::string("plugin '") + plugin + "'";
  const char* name = m->names + m->name_pluginadr[instance];
  if (name[0]) {
    label += std::string(" instance '") + name + "'";
  }
  return label;
}

// Reads the numbers of a plugin config attribute (whitespace-separated).
//   expected >= 0: exactly that many numbers; expected < 0: one or more, a multiple of -expected.
//   An empty (absent) attribute gives `fallback` when it is not null, an error otherwise.
// On failure writes a one-line reason naming the attribute to *error and returns false.
inline bool ReadNumbers(const mjModel* m, int instance, const char* key, int expected,
                        const std::vector<mjtNum>* fallback, std::vector<mjtNum>* out,
                        std::string* error) {
  const char* text = mj_getPluginConfig(m, instance, key);
  out->clear();
  std::string shown = text ? text : "";
  if (shown.size() > 40) {
    shown = shown.substr(0, 37) + "...";
  }
  const char* p = text ? text : "";
  while (*p) {
    while (*p && std::isspace(static_cast<unsigned char>(*p))) ++p;
    if (!*p) break;
    char* end = nullptr;
    double v = std::strtod(p, &end);
    if (end == p || (*end && !std::isspace(static_cast<unsigned char>(*end)))) {
      *error = std::string("attribute '") + key + "' = '" + shown + "': not a number";
      return false;
    }
    if (!std::isfinite(v)) {
      *error = std::string("attribute '") + key + "' = '" + shown + "': must be finite";
      return false;
    }
    out->push_back(v);
    p = end;
  }
  if (out->empty()) {
    if (fallback) {
      *out = *fallback;
      return true;
    }
    *error = std::string("attribute '") + key + "' is missing (required)";
    return false;
  }
  const int n = static_cast<int>(out->size());
  if (expected >= 0 && n != expected) {
    *error = std::string("attribute '") + key + "' = '" + shown + "': expected " +
             std::to_string(expected) + (expected == 1 ? " number" : " numbers") + ", got " +
             std::to_string(n);
    return false;
  }
  if (expected < 0 && n % (-expected)) {
    *error = std::string("attribute '") + key + "': expected a multiple of " +
             std::to_string(-expected) + " numbers, got " + std::to_string(n);
    return false;
  }
  return true;
}

}  // namespace ubvms

#endif  // UBVMS_TWIN_NATIVE_UBVMS_PLUGINS_H_
