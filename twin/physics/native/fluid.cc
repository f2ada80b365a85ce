// ubvms.fluid: the paper's fluid forces on the vehicle's planar root joints, as a MuJoCo
// passive-force plugin. It computes exactly twin/physics/fluid.py's FluidModel.world_force (that file
// documents the model: added-mass remainder from the previous step's acceleration, linear
// damping, Munk moment, uniform current with its time derivative and the Froude-Krylov term
// a_iso * a_c, the paper's sinusoidal disturbance and its band-limited random part) and adds
// it to qfrc_passive of the slide x, slide y and yaw hinge of the body the instance acts on.
//
// Attributes (config key/value, numbers space-separated; twin.physics.native.fluid_config makes them
// from a FluidModel):
//   body            root body whose joints it drives (optional when the instance is attached
//                   to that body: <body><plugin instance="..."/></body>, MjSpec body.plugin)
//   d11 d22 d33     linear damping (N s/m, N s/m, N m s/rad), >= 0           required
//   a11r a22r       added-mass remainders applied as forces (kg), >= 0        required
//   a_iso           isotropic added mass = the slides' armature (kg), >= 0    required
//   munk            Munk moment coefficient m22 - m11 (kg)                    required
//   current_v0      "vx vy" mean current, world frame (m/s)                   default 0 0
//   current_amp     "ax ay" amplitude of its oscillation (m/s)                default 0 0
//   current_period  period of the oscillation (s), > 0                        default 120
//   disturbance     0 or 1: the disturbance acts at all                       default 0
//   dist_amp        3 sinusoid amplitudes (N, N, N m)                         default 0 0 0
//   dist_w          3 angular frequencies (rad/s)                             default 0 0 0
//   dist_phase      3 phases (rad)                                            default 0 0 0
//   dist_ramp       3 amplitudes of each random sinusoid, per axis (N, N, N m) default 0 0 0
//   dist_rw         3 x N random frequencies (rad/s), axis-major (N = 24 in twin/physics/fluid.py);
//                   required when a dist_ramp entry is non-zero
//   dist_rphase     3 x N random phases (rad), same layout
// State (nstate = 4, zeroed on reset), written from Python via data.plugin_state:
//   [0] f_u    body-frame surge force (N), applied directly       (Twin.set_body_force)
//   [1] f_r    yaw moment (N m), applied directly
//   [2] [3]    current offset (vx, vy), world frame (m/s): added to  (Twin.set_current_offset)
//              the current's velocity v_c(t), not to its time derivative: a step (a gust) has
//              no Froude-Krylov impulse, and the added-mass remainder sees the vehicle's own
//              acceleration. While both are 0 the current is computed as without them (no add),
//              as twin/physics/fluid.py Current does.

#include <mujoco/mjplugin.h>
#include <mujoco/mujoco.h>

#include <cmath>
#include <cstdio>
#include <string>
#include <vector>

#include "ubvms_plugins.h"

namespace ubvms {
namespace {

constexpr char kPluginName[] = "ubvms.fluid";
constexpr int kStateFu = 0;
constexpr int kStateFr = 1;
constexpr int kStateCurrentVx = 2;
constexpr int kStateCurrentVy = 3;
constexpr int kNState = 4;
constexpr double kPi = 3.14159265358979323846;  // the double nearest pi, Python's math.pi

const char* const kAttributes[] = {
    "body",        "d11",         "d22",        "d33",         "a11r",        "a22r",
    "a_iso",       "munk",        "current_v0", "current_amp", "current_period", "disturbance",
    "dist_amp",    "dist_w",      "dist_phase", "dist_ramp",   "dist_rw",     "dist_rphase",
};

bool Near(mjtNum a, mjtNum b) { return std::fabs(a - b) <= 1e-9; }

std::string Show(mjtNum v) {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%.10g", v);
  return buf;
}

class Fluid {
 public:
  // Parses and checks the instance's attributes and finds its joints; on failure writes the
  // reason to *error and returns false.
  bool Init(const mjModel* m, int instance, std::string* error);

  void Compute(const mjModel* m, mjData* d, int instance) const {
    const mjtNum* state = d->plugin_state + m->plugin_stateadr[instance];
    mjtNum f[3];
    WorldForce(d->time, d->qpos[qpos_yaw_], d->qvel[dof_x_], d->qvel[dof_y_], d->qvel[dof_yaw_],
               d->qacc[dof_x_], d->qacc[dof_y_], state[kStateFu], state[kStateFr],
               state[kStateCurrentVx], state[kStateCurrentVy], f);
    d->qfrc_passive[dof_x_] += f[0];
    d->qfrc_passive[dof_y_] += f[1];
    d->qfrc_passive[dof_yaw_] += f[2];
  }

 private:
  // twin/physics/fluid.py FluidModel.world_force, operation for operation; (ox, oy) is the current
  // offset of twin/physics/fluid.py Current.set_offset.
  void WorldForce(mjtNum t, mjtNum psi, mjtNum xd, mjtNum yd, mjtNum r, mjtNum xdd, mjtNum ydd,
                  mjtNum f_u, mjtNum f_r, mjtNum ox, mjtNum oy, mjtNum out[3]) const {
    const mjtNum c = std::cos(psi), s = std::sin(psi);
    mjtNum vcx = 0, vcy = 0, acx = 0, acy = 0;
    if (!still_) {
      const mjtNum sw = std::sin(cw_ * t), cwt = std::cos(cw_ * t);
      vcx = v0_[0] + camp_[0] * sw;
      vcy = v0_[1] + camp_[1] * sw;
      acx = camp_[0] * cw_ * cwt;
      acy = camp_[1] * cw_ * cwt;
    }
    if (ox != 0 || oy != 0) {  // a step in the velocity only: acx, acy stay the current's
      vcx += ox;
      vcy += oy;
    }
    const mjtNum dx = xd - vcx, dy = yd - vcy;
    const mjtNum ur = c * dx + s * dy;
    const mjtNum vr = -s * dx + c * dy;
    const mjtNum ax = xdd - acx, ay = ydd - acy;
    const mjtNum urd = c * ax + s * ay + r * vr;
    const mjtNum vrd = -s * ax + c * ay - r * ur;
    mjtNum tau[3];
    Disturbance(t, tau);
    const mjtNum fx = f_u + tau[0] - d11_ * ur - a11r_ * urd + a22r_ * vr * r;
    const mjtNum fy = tau[1] - d22_ * vr - a22r_ * vrd - a11r_ * ur * r;
    const mjtNum mz = f_r + tau[2] - d33_ * r - munk_ * ur * vr;
    out[0] = c * fx - s * fy + a_iso_ * acx;
    out[1] = s * fx + c * fy + a_iso_ * acy;
    out[2] = mz;
  }

  // twin/physics/fluid.py Disturbance.__call__: tau_d (N, N, N m), body frame.
  void Disturbance(mjtNum t, mjtNum tau[3]) const {
    for (int k = 0; k < 3; ++k) {
      tau[k] = dist_on_ ? amp_[k] * std::sin(w_[k] * t + phase_[k]) : 0.0;
    }
    if (!random_) {
      return;
    }
    for (int k = 0; k < 3; ++k) {
      mjtNum extra = 0;
      const mjtNum* rw = rw_.data() + k * ncomp_;
      const mjtNum* rp = rphase_.data() + k * ncomp_;
      for (int j = 0; j < ncomp_; ++j) {
        extra += ramp_[k] * std::sin(rw[j] * t + rp[j]);
      }
      tau[k] += extra;
    }
  }

  int dof_x_ = -1, dof_y_ = -1, dof_yaw_ = -1, qpos_yaw_ = -1;
  mjtNum d11_ = 0, d22_ = 0, d33_ = 0, a11r_ = 0, a22r_ = 0, a_iso_ = 0, munk_ = 0;
  bool still_ = true;
  mjtNum v0_[2] = {0, 0}, camp_[2] = {0, 0}, cw_ = 0;
  bool dist_on_ = false, random_ = false;
  mjtNum amp_[3] = {0, 0, 0}, w_[3] = {0, 0, 0}, phase_[3] = {0, 0, 0}, ramp_[3] = {0, 0, 0};
  int ncomp_ = 0;
  std::vector<mjtNum> rw_, rphase_;
};

bool Fluid::Init(const mjModel* m, int instance, std::string* error) {
  std::vector<mjtNum> v;
  auto scalar = [&](const char* key, mjtNum* out, const std::vector<mjtNum>* fallback,
                    bool nonnegative) {
    if (!ReadNumbers(m, instance, key, 1, fallback, &v, error)) return false;
    if (nonnegative && v[0] < 0) {
      *error = std::string("attribute '") + key + "' = " + Show(v[0]) +
               ": must be >= 0";
      return false;
    }
    *out = v[0];
    return true;
  };
  auto array = [&](const char* key, int n, mjtNum* out) {
    const std::vector<mjtNum> zeros(n, 0.0);
    if (!ReadNumbers(m, instance, key, n, &zeros, &v, error)) return false;
    for (int i = 0; i < n; ++i) out[i] = v[i];
    return true;
  };

  if (!scalar("d11", &d11_, nullptr, true) || !scalar("d22", &d22_, nullptr, true) ||
      !scalar("d33", &d33_, nullptr, true) || !scalar("a11r", &a11r_, nullptr, true) ||
      !scalar("a22r", &a22r_, nullptr, true) || !scalar("a_iso", &a_iso_, nullptr, true) ||
      !scalar("munk", &munk_, nullptr, false)) {
    return false;
  }

  // Current: v_c(t) = v0 + amp sin(2 pi t / period).
  const std::vector<mjtNum> default_period = {120.0};
  mjtNum period = 0;
  if (!array("current_v0", 2, v0_) || !array("current_amp", 2, camp_) ||
      !scalar("current_period", &period, &default_period, false)) {
    return false;
  }
  if (!(period > 0)) {
    *error = "attribute 'current_period' = " + Show(period) + ": must be > 0";
    return false;
  }
  cw_ = 2.0 * kPi / period;  // as twin/physics/fluid.py Current: 2.0 * math.pi / period_s
  still_ = v0_[0] == 0 && v0_[1] == 0 && camp_[0] == 0 && camp_[1] == 0;

  // Disturbance.
  const std::vector<mjtNum> off = {0.0};
  mjtNum enabled = 0;
  if (!scalar("disturbance", &enabled, &off, false)) return false;
  if (enabled != 0 && enabled != 1) {
    *error = "attribute 'disturbance' = " + Show(enabled) + ": must be 0 or 1";
    return false;
  }
  dist_on_ = enabled == 1;
  if (!array("dist_amp", 3, amp_) || !array("dist_w", 3, w_) ||
      !array("dist_phase", 3, phase_) || !array("dist_ramp", 3, ramp_)) {
    return false;
  }
  const bool any_ramp = ramp_[0] != 0 || ramp_[1] != 0 || ramp_[2] != 0;
  const std::vector<mjtNum> none;
  const bool need_random = dist_on_ && any_ramp;
  if (!ReadNumbers(m, instance, "dist_rw", -3, need_random ? nullptr : &none, &rw_, error) ||
      !ReadNumbers(m, instance, "dist_rphase", -3, need_random ? nullptr : &none, &rphase_,
                   error)) {
    if (need_random && error->find("missing") != std::string::npos) {
      *error += " when dist_ramp is non-zero";
    }
    return false;
  }
  if (rw_.size() != rphase_.size()) {
    *error = "attributes 'dist_rw' and 'dist_rphase': " + std::to_string(rw_.size()) + " and " +
             std::to_string(rphase_.size()) + " numbers: must be the same number (3 x N)";
    return false;
  }
  ncomp_ = static_cast<int>(rw_.size() / 3);
  random_ = dist_on_ && any_ramp;

  // The body and its planar root joints.
  int body = -1;
  for (int b = 1; b < m->nbody; ++b) {
    if (m->body_plugin[b] == instance) {
      if (body >= 0) {
        *error = std::string("attached to two bodies ('") + mj_id2name(m, mjOBJ_BODY, body) +
                 "', '" + mj_id2name(m, mjOBJ_BODY, b) + "'): attach it to the root body only";
        return false;
      }
      body = b;
    }
  }
  const char* body_name = mj_getPluginConfig(m, instance, "body");
  if (body_name && body_name[0]) {
    const int named = mj_name2id(m, mjOBJ_BODY, body_name);
    if (named < 0) {
      *error = std::string("attribute 'body' = '") + body_name + "': no body of that name";
      return false;
    }
    if (body >= 0 && body != named) {
      *error = std::string("attribute 'body' = '") + body_name +
               "' but the instance is attached to body '" + mj_id2name(m, mjOBJ_BODY, body) +
               "'";
      return false;
    }
    body = named;
  }
  if (body < 0) {
    *error = "acts on no body: attach the instance to the vehicle's root body "
             "(<body><plugin instance=\"...\"/>, MjSpec body.plugin) or name it in attribute "
             "'body'";
    return false;
  }
  const char* bname = mj_id2name(m, mjOBJ_BODY, body);
  const std::string where = std::string("body '") + (bname ? bname : "?") + "'";
  if (m->body_parentid[body] != 0) {
    *error = where + " is not a child of the world: the fluid model acts on a root body";
    return false;
  }
  const mjtNum* q = m->body_quat + 4 * body;
  if (!Near(q[0], 1) || !Near(q[1], 0) || !Near(q[2], 0) || !Near(q[3], 0)) {
    *error = where + " is rotated: its joints must be slides along world x, y and a hinge "
             "about world z";
    return false;
  }
  const int jntadr = m->body_jntadr[body], jntnum = m->body_jntnum[body];
  int jx = -1, jy = -1, jyaw = -1;
  for (int j = jntadr; j < jntadr + (jntnum > 0 ? jntnum : 0); ++j) {
    const mjtNum* a = m->jnt_axis + 3 * j;
    if (m->jnt_type[j] == mjJNT_SLIDE && Near(a[0], 1) && Near(a[1], 0) && Near(a[2], 0)) {
      jx = j;
    } else if (m->jnt_type[j] == mjJNT_SLIDE && Near(a[0], 0) && Near(a[1], 1) && Near(a[2], 0)) {
      jy = j;
    } else if (m->jnt_type[j] == mjJNT_HINGE && Near(a[0], 0) && Near(a[1], 0) && Near(a[2], 1)) {
      jyaw = j;
    }
  }
  if (jntnum != 3 || jx < 0 || jy < 0 || jyaw < 0 || jyaw < jx || jyaw < jy) {
    *error = where + " must have exactly three joints: a slide along x, a slide along y, then "
             "a hinge about z (found " + std::to_string(jntnum) + " joints)";
    return false;
  }
  dof_x_ = m->jnt_dofadr[jx];
  dof_y_ = m->jnt_dofadr[jy];
  dof_yaw_ = m->jnt_dofadr[jyaw];
  qpos_yaw_ = m->jnt_qposadr[jyaw];
  return true;
}

void RegisterFluid() {
  mjpPlugin plugin;
  mjp_defaultPlugin(&plugin);
  plugin.name = kPluginName;
  plugin.capabilityflags |= mjPLUGIN_PASSIVE;
  plugin.nattribute = sizeof(kAttributes) / sizeof(kAttributes[0]);
  plugin.attributes = kAttributes;
  plugin.nstate = +[](const mjModel* m, int instance) { return kNState; };
  plugin.init = +[](const mjModel* m, mjData* d, int instance) {
    auto* fluid = new Fluid;
    std::string error;
    if (!fluid->Init(m, instance, &error)) {
      delete fluid;
      mju_warning("%s: %s", InstanceLabel(m, instance, kPluginName).c_str(), error.c_str());
      return -1;
    }
    d->plugin_data[instance] = reinterpret_cast<uintptr_t>(fluid);
    return 0;
  };
  plugin.destroy = +[](mjData* d, int instance) {
    delete reinterpret_cast<Fluid*>(d->plugin_data[instance]);
    d->plugin_data[instance] = 0;
  };
  plugin.reset = +[](const mjModel* m, mjtNum* plugin_state, void* plugin_data, int instance) {
    for (int i = 0; i < kNState; ++i) plugin_state[i] = 0;
  };
  plugin.compute = +[](const mjModel* m, mjData* d, int instance, int capability_bit) {
    if (capability_bit & mjPLUGIN_PASSIVE) {
      reinterpret_cast<const Fluid*>(d->plugin_data[instance])->Compute(m, d, instance);
    }
  };
  mjp_registerPlugin(&plugin);
}

}  // namespace
}  // namespace ubvms

mjPLUGIN_LIB_INIT(ubvms_fluid) {
  if (ubvms::RuntimeMatchesHeaders(ubvms::kPluginName)) {
    ubvms::RegisterFluid();
  }
}
