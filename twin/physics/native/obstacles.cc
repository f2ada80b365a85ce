// ubvms.obstacle and ubvms.monitor: the twin's per-step Python work (twin/physics/sim.py Twin.step:
// obstacle motion, contact episodes, divergence check) inside MuJoCo, so that the loop can call
// mj_step(m, d, nstep=N) with nothing in Python per step. twin/physics/native/obstacles.py builds the
// attributes and reads the states; both plugins are model-level instances (attached to no
// element) with the passive capability and write no forces.
//
// When they run. MuJoCo calls `advance` from mj_advance, after the velocities, the positions
// and the time have been integrated (d->time += timestep), for every integrator (Euler,
// implicit, implicitfast, and RK4, which restores the stage-0 state and then calls the same
// mj_advance): the new time and the new qpos, what Twin.step hands MovingObstacle.update after
// mujoco.mj_step. d->contact there is the contact list Python reads after mj_step (the last
// mj_forward of the step: its start for Euler, RK4's last stage). Nothing after `advance` in
// mj_step touches mocap_pos or the contacts, so what is written there is what the next step's
// kinematics use, as with Python's write after mj_step. (Read in MuJoCo's engine_forward.c,
// mj_advance / mj_RungeKutta / mj_step, of the 3.12 development sources; for the installed 4.1
// tests/test_native_obstacles.py checks it: Euler and RK4 runs equal to the Python path bit for
// bit after every step.)
//
// ---------------------------------------------------------------------------------------------
// ubvms.obstacle: one instance per obstacle; twin/physics/obstacles.py MovingObstacle, operation for
// operation (no FMA contraction: CMakeLists.txt compiles with -ffp-contract=off, and the
// pragmas below say so again for a standalone build).
//   At rest at `start` until the vehicle's centre (the x/y slide joints' qpos) comes within
//   `activation_distance` (Python's math.hypot, ported: PyHypot below); "inf" = active at t = 0.
//   Activation at time t takes velocities[0]; then every `interval` s a segment ends:
//   p0 += v * interval, t0 += interval, and the next velocity is taken. Position
//   p = p0 + v * (t - t0), written to d->mocap_pos (x and y; z untouched).
//   The velocities are the obstacle's random draws, made in Python from its generator
//   (v0 + w_k, exactly as MovingObstacle._draw_velocity); if a run outlasts them the last one
//   is held (the state's segment index goes on counting, so a reader can tell).
// Attributes:
//   mocap_body           name of the obstacle's mocap body                         required
//   start                "x y" start position (m, world)                           required
//   activation_distance  (m), > 0, or "inf"                                        required
//   interval             noise_interval_s (s), > 0                                 required
//   velocities           "vx0 vy0 vx1 vy1 ..." (m/s), one pair or more             required
//   x_joint, y_joint     the vehicle's slide joints            default ubvms/x, ubvms/y
// State (nstate = 26): [0, 13) live, [13, 26) a copy the reset callback takes before it resets
// the live part (see "MuJoCo's auto-reset" below).
//   0 active (0/1)            1 activated_at (s; NaN until active)     2 segment t0 (s)
//   3, 4 segment p0 x, y (m)  5 segment index (-1 until active; the velocity used is
//   velocities[min(index, n - 1)])  6, 7 velocity x, y (m/s)  8, 9 position x, y (m)
//   10 sync: 0 reset, 1 placed by the passive stage, 2 advanced   11 time of that placement
//   12 held (1: MuJoCo reset the data for a bad value; the state from before is held)
// Reset: mj_resetData gives the rest state (active at 0.0 when activation is infinite, as
// MovingObstacle.reset). The passive stage (`compute`, inside every mj_forward) places the
// obstacle for (d->time, vehicle qpos) while no step has advanced it: mj_resetData, set qpos,
// mj_forward is then Twin.reset's _sync_obstacles + mj_forward (a repeated mj_forward at the same
// time starts again from the rest state, so it is idempotent). Once a step has advanced it, or
// at another time (RK4's intermediate stages), `compute` does nothing, as Python does nothing
// inside mj_step. (That mj_forward's kinematics see mocap_pos as mj_resetData left it, the
// body's pos; twin/physics/world.py puts the body at the start position, which is where the update puts
// it at any t with dt = 0, so this is Twin.reset's state.)
// The obstacles know nothing of the monitor: after a velocity-bound divergence (where Twin.step
// raises before moving them) they move on for the rest of a chunk of steps.
//
// ---------------------------------------------------------------------------------------------
// ubvms.monitor: one instance. In `advance`, after each step, like Twin.step after mj_step:
//   (1) divergence: the vehicle's planar speed^2 (qvel of the x and y slides, world frame)
//       > max_speed^2, or |yaw rate| > max_yaw_rate, NaN counting as a violation (Python's
//       `not (a <= b)`): the first time, record d->time (the time after the step, as
//       Twin._divergence reports), hypot(xd, yd), the yaw rate and the x, y qpos; from then on
//       nothing more is counted or recorded (Twin.step raises before counting).
//   (2) contact episodes, Twin._count_contacts: geoms are the vehicle's (their body's root body
//       is `vehicle_body`: body_rootid[geom_bodyid] == id of vehicle_body), walls (geoms named
//       in `wall_geoms`, owner = position in the list) and obstacles (geoms of the bodies in
//       `obstacle_bodies`, owner = position), in that order of precedence as in Twin.__init__.
//       A vehicle-wall or vehicle-obstacle pair touching now that was not touching at the
//       previous step starts an episode unless it last touched <= contact_gap s ago (chatter).
//       Contacts with a flex (geom id -1) are ignored (Python's kind[-1] would read the last
//       geom's kind; the twin has no flex).
// Attributes:
//   vehicle_body      body whose root identifies the vehicle's geoms          default ubvms/hull
//   wall_geoms        whitespace-separated geom names (may be empty)
//   obstacle_bodies   whitespace-separated body names (may be empty)
//   contact_gap       CONTACT_GAP_S (s), >= 0                                 default 1
//   x_joint, y_joint, yaw_joint   the vehicle's planar joints  default ubvms/x, ubvms/y, ubvms/yaw
//   max_speed         DIVERGED_SPEED_MPS (m/s), > 0                           default 50
//   max_yaw_rate      DIVERGED_YAW_RATE_RAD_S (rad/s), > 0                    default 100
// State (nstate = 2 L, L = 14 + n_obstacles + 2 n_pairs, n_pairs = n_walls + n_obstacles):
// [0, L) live, [L, 2 L) the reset callback's copy.
//   0 obstacle episodes   1 wall episodes   2 in contact now (0/1)
//   3 diverged: 0 no, 1 velocity bounds, 2 MuJoCo reset the data (bad qpos/qvel/qacc)
//   4 its time (s)   5 speed (m/s)   6 yaw rate (rad/s)   7, 8 x, y (m)  (5-8 NaN for kind 2)
//   9 time after the last advance (s; NaN since reset)   10 time of the last passive stage (s)
//   11 restored (1: the copy from before MuJoCo's reset was put back)
//   12 n_walls, 13 n_obstacles (constants, for readers)
//   14 .. 14+n_obstacles             episodes per obstacle
//   then n_pairs touching flags, walls first then obstacles; then n_pairs last-touch times (s,
//   NaN: never).
//
// MuJoCo's auto-reset. On a bad qpos, qvel or qacc (NaN, inf, > 1e10) mj_step resets the data
// (time 0, plugin states via their reset callbacks), counts the warning and steps on from there;
// in a chunk of steps the following steps too. Python's Twin.step raises at that step with the
// counts and obstacle positions it had. So both plugins' reset callbacks keep a copy of the
// state they reset, and when `advance` finds a bad-value warning counter non-zero (only an
// auto-reset sets them after the reset; mj_resetData clears them) the copy is put back and held:
// the monitor's counts are those before the failing step, its kind-2 record has the failing
// step's start time (Twin._divergence's t_before), the obstacles stay where they were.

#include <mujoco/mjplugin.h>
#include <mujoco/mujoco.h>

#include <cctype>
#include <cfloat>
#include <charconv>
#include <cmath>
#include <cstring>
#include <limits>
#include <string>
#include <system_error>
#include <vector>

#include "ubvms_plugins.h"

#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

namespace ubvms {
namespace {

constexpr char kObstacleName[] = "ubvms.obstacle";
constexpr char kMonitorName[] = "ubvms.monitor";
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// ------------------------------------------------------------------------------- utilities

// Python 3.11's math.hypot(x, y) (Modules/mathmodule.c vector_norm: power-of-two scaling,
// Veltkamp-Dekker squaring, compensated summation, one differential correction of the square
// root). glibc's hypot differs from it in the last bit for ~0.6 % of inputs; the activation
// test compares this distance with a threshold, so it has to be Python's number.
double PyHypot(double a, double b) {
  const double v[2] = {std::fabs(a), std::fabs(b)};
  double max = 0.0;
  bool found_nan = false;
  for (double x : v) {
    found_nan |= std::isnan(x);
    if (x > max) max = x;
  }
  if (std::isinf(max)) return max;
  if (found_nan) return kNaN;
  if (max == 0.0) return max;
  int max_e;
  std::frexp(max, &max_e);
  double csum = 1.0, frac1 = 0.0, frac2 = 0.0, frac3 = 0.0;
  if (max_e < -1023) {  // ldexp(1, -max_e) would overflow: divide by max instead
    for (double x : v) {
      x /= max;
      x = x * x;
      const double old = csum;
      csum += x;
      frac1 += (old - csum) + x;
    }
    return max * std::sqrt(csum - 1.0 + frac1);
  }
  const double T27 = 134217729.0;  // 2^27 + 1
  const double scale = std::ldexp(1.0, -max_e);
  for (double x : v) {
    x *= scale;
    const double t = x * T27;
    const double hi = t - (t - x);
    const double lo = x - hi;
    double old = csum;
    x = hi * hi;
    csum += x;
    frac1 += (old - csum) + x;
    x = 2.0 * hi * lo;
    old = csum;
    csum += x;
    frac2 += (old - csum) + x;
    frac3 += lo * lo;
  }
  const double h = std::sqrt(csum - 1.0 + (frac1 + frac2 + frac3));
  const double t = h * T27;
  const double hi = t - (t - h);
  const double lo = h - hi;
  double x = -hi * hi;
  double old = csum;
  csum += x;
  frac1 += (old - csum) + x;
  x = -2.0 * hi * lo;
  old = csum;
  csum += x;
  frac2 += (old - csum) + x;
  x = -lo * lo;
  old = csum;
  csum += x;
  frac3 += (old - csum) + x;
  x = csum - 1.0 + (frac1 + frac2 + frac3);
  return (h + x / (2.0 * h)) / scale;
}

bool BadValueReset(const mjData* d) {
  return d->warning[mjWARN_BADQPOS].number > 0 || d->warning[mjWARN_BADQVEL].number > 0 ||
         d->warning[mjWARN_BADQACC].number > 0;
}

std::string Config(const mjModel* m, int instance, const char* key) {
  const char* text = mj_getPluginConfig(m, instance, key);
  return text ? std::string(text) : std::string();
}

std::vector<std::string> Words(const std::string& text) {
  std::vector<std::string> out;
  size_t i = 0;
  while (i < text.size()) {
    while (i < text.size() && std::isspace(static_cast<unsigned char>(text[i]))) ++i;
    size_t j = i;
    while (j < text.size() && !std::isspace(static_cast<unsigned char>(text[j]))) ++j;
    if (j > i) out.push_back(text.substr(i, j - i));
    i = j;
  }
  return out;
}

std::string Shown(const std::string& text) {
  return text.size() > 40 ? text.substr(0, 37) + "..." : text;
}

// The numbers of attribute `key` (whitespace-separated, read with std::from_chars: exact and
// locale-independent; "inf" accepted, "nan" rejected). Empty: `fallback` if given.
bool Numbers(const mjModel* m, int instance, const char* key, const char* fallback,
             std::vector<double>* out, std::string* error) {
  std::string text = Config(m, instance, key);
  if (Words(text).empty()) {
    if (!fallback) {
      *error = std::string("attribute '") + key + "' is missing (required)";
      return false;
    }
    text = fallback;
  }
  out->clear();
  for (const std::string& w : Words(text)) {
    const char* first = w.data();
    const char* last = first + w.size();
    if (*first == '+') ++first;  // from_chars takes no leading '+'
    double v = 0;
    auto res = std::from_chars(first, last, v);
    if (res.ec != std::errc() || res.ptr != last || std::isnan(v)) {
      *error = std::string("attribute '") + key + "' = '" + Shown(text) + "': '" + w +
               "' is not a number";
      return false;
    }
    out->push_back(v);
  }
  return true;
}

bool Number(const mjModel* m, int instance, const char* key, const char* fallback, double* out,
            std::string* error) {
  std::vector<double> v;
  if (!Numbers(m, instance, key, fallback, &v, error)) return false;
  if (v.size() != 1) {
    *error = std::string("attribute '") + key + "': expected one number, got " +
             std::to_string(v.size());
    return false;
  }
  *out = v[0];
  return true;
}

std::string Name(const mjModel* m, int instance, const char* key, const char* fallback,
                 std::string* error) {
  std::vector<std::string> w = Words(Config(m, instance, key));
  if (w.empty() && fallback) return fallback;
  if (w.size() != 1) {
    *error = std::string("attribute '") + key + "': expected one name, got " +
             std::to_string(w.size());
    return std::string();
  }
  return w[0];
}

// A slide or hinge joint by name: its qpos and dof addresses.
bool FindJoint(const mjModel* m, const std::string& name, const char* key, int* qadr, int* dadr,
               std::string* error) {
  const int id = mj_name2id(m, mjOBJ_JOINT, name.c_str());
  if (id < 0) {
    *error = std::string("attribute '") + key + "': no joint named '" + name + "'";
    return false;
  }
  if (m->jnt_type[id] != mjJNT_SLIDE && m->jnt_type[id] != mjJNT_HINGE) {
    *error = std::string("attribute '") + key + "': joint '" + name + "' is not a slide or hinge";
    return false;
  }
  *qadr = m->jnt_qposadr[id];
  if (dadr) *dadr = m->jnt_dofadr[id];
  return true;
}

template <class T>
T* DataOf(const mjData* d, int instance) {
  return reinterpret_cast<T*>(d->plugin_data[instance]);
}

// ------------------------------------------------------------------------------- obstacle

namespace ob {
constexpr int kActive = 0, kActivatedAt = 1, kT0 = 2, kP0x = 3, kP0y = 4, kIndex = 5, kVx = 6,
              kVy = 7, kPx = 8, kPy = 9, kSync = 10, kSyncTime = 11, kHeld = 12;
constexpr int kLive = 13;
constexpr int kNState = 2 * kLive;
const char* const kAttributes[] = {"mocap_body", "start",   "activation_distance", "interval",
                                   "velocities", "x_joint", "y_joint"};
}  // namespace ob

class Obstacle {
 public:
  bool Init(const mjModel* m, int instance, std::string* error) {
    const std::string body = Name(m, instance, "mocap_body", nullptr, error);
    if (body.empty()) return false;
    const int bid = mj_name2id(m, mjOBJ_BODY, body.c_str());
    if (bid < 0 || m->body_mocapid[bid] < 0) {
      *error = "attribute 'mocap_body': no mocap body named '" + body + "'";
      return false;
    }
    mocap_ = m->body_mocapid[bid];
    std::vector<double> start;
    if (!Numbers(m, instance, "start", nullptr, &start, error)) return false;
    if (start.size() != 2 || !std::isfinite(start[0]) || !std::isfinite(start[1])) {
      *error = "attribute 'start': expected two finite numbers";
      return false;
    }
    start_[0] = start[0];
    start_[1] = start[1];
    if (!Number(m, instance, "activation_distance", nullptr, &activation_, error)) return false;
    if (!(activation_ > 0)) {
      *error = "attribute 'activation_distance': must be > 0 (or inf)";
      return false;
    }
    if (!Number(m, instance, "interval", nullptr, &interval_, error)) return false;
    if (!(interval_ > 0) || !std::isfinite(interval_)) {
      *error = "attribute 'interval': must be finite and > 0";
      return false;
    }
    if (!Numbers(m, instance, "velocities", nullptr, &velocities_, error)) return false;
    if (velocities_.size() % 2) {
      *error = "attribute 'velocities': expected pairs (vx vy), got an odd count";
      return false;
    }
    for (double v : velocities_) {
      if (!std::isfinite(v)) {
        *error = "attribute 'velocities': must be finite";
        return false;
      }
    }
    std::string xj = Name(m, instance, "x_joint", "ubvms/x", error);
    std::string yj = Name(m, instance, "y_joint", "ubvms/y", error);
    if (xj.empty() || yj.empty()) return false;
    return FindJoint(m, xj, "x_joint", &qx_, nullptr, error) &&
           FindJoint(m, yj, "y_joint", &qy_, nullptr, error);
  }

  // MovingObstacle.reset.
  void Rest(mjtNum* s) const {
    s[ob::kActive] = 0;
    s[ob::kActivatedAt] = kNaN;
    s[ob::kT0] = 0.0;
    s[ob::kP0x] = start_[0];
    s[ob::kP0y] = start_[1];
    s[ob::kIndex] = -1;
    s[ob::kVx] = 0.0;
    s[ob::kVy] = 0.0;
    s[ob::kPx] = start_[0];
    s[ob::kPy] = start_[1];
    s[ob::kSync] = 0;
    s[ob::kSyncTime] = kNaN;
    s[ob::kHeld] = 0;
    if (std::isinf(activation_)) Activate(s, 0.0);
  }

  void Reset(mjtNum* s) const {
    std::memcpy(s + ob::kLive, s, sizeof(mjtNum) * ob::kLive);
    Rest(s);
  }

  void Compute(const mjModel* m, mjData* d, int instance) const {
    mjtNum* s = d->plugin_state + m->plugin_stateadr[instance];
    if (BadValueReset(d)) return;  // `advance` puts the state from before MuJoCo's reset back
    const int sync = static_cast<int>(s[ob::kSync]);
    if (sync == 0 || (sync == 1 && d->time == s[ob::kSyncTime])) {
      if (sync == 1) Rest(s);  // again from rest: idempotent
      Update(s, d->time, d->qpos[qx_], d->qpos[qy_]);
      s[ob::kSync] = 1;
      s[ob::kSyncTime] = d->time;
      Write(d, s);
    }
  }

  void Advance(const mjModel* m, mjData* d, int instance) const {
    mjtNum* s = d->plugin_state + m->plugin_stateadr[instance];
    if (BadValueReset(d)) {
      if (!s[ob::kHeld]) {
        std::memcpy(s, s + ob::kLive, sizeof(mjtNum) * ob::kLive);
        s[ob::kHeld] = 1;
      }
      Write(d, s);
      return;
    }
    Update(s, d->time, d->qpos[qx_], d->qpos[qy_]);
    s[ob::kSync] = 2;
    Write(d, s);
  }

 private:
  void Draw(mjtNum* s) const {
    const int n = static_cast<int>(velocities_.size() / 2);
    const int k = static_cast<int>(s[ob::kIndex]) + 1;
    s[ob::kIndex] = k;
    const int j = k < n ? k : n - 1;  // past the last draw: hold it
    s[ob::kVx] = velocities_[2 * j];
    s[ob::kVy] = velocities_[2 * j + 1];
  }

  void Activate(mjtNum* s, double t) const {
    s[ob::kActive] = 1;
    s[ob::kActivatedAt] = t;
    s[ob::kT0] = t;
    s[ob::kP0x] = s[ob::kPx];
    s[ob::kP0y] = s[ob::kPy];
    Draw(s);
  }

  // MovingObstacle.update(t, vehicle_x, vehicle_y).
  void Update(mjtNum* s, double t, double vehicle_x, double vehicle_y) const {
    if (!s[ob::kActive]) {
      const double px = s[ob::kPx], py = s[ob::kPy];
      if (PyHypot(vehicle_x - px, vehicle_y - py) <= activation_) {
        Activate(s, t);
      } else {
        return;
      }
    }
    const double interval = interval_;
    while (t >= s[ob::kT0] + interval) {
      s[ob::kP0x] = s[ob::kP0x] + s[ob::kVx] * interval;
      s[ob::kP0y] = s[ob::kP0y] + s[ob::kVy] * interval;
      s[ob::kT0] += interval;
      Draw(s);
    }
    const double dt = t - s[ob::kT0];
    s[ob::kPx] = s[ob::kP0x] + s[ob::kVx] * dt;
    s[ob::kPy] = s[ob::kP0y] + s[ob::kVy] * dt;
  }

  void Write(mjData* d, const mjtNum* s) const {
    d->mocap_pos[3 * mocap_] = s[ob::kPx];
    d->mocap_pos[3 * mocap_ + 1] = s[ob::kPy];
  }

  int mocap_ = -1, qx_ = -1, qy_ = -1;
  double start_[2] = {0, 0};
  double activation_ = 0, interval_ = 0;
  std::vector<double> velocities_;
};

// ------------------------------------------------------------------------------- monitor

namespace mon {
constexpr int kObstacles = 0, kWalls = 1, kInContact = 2, kDiverged = 3, kDivTime = 4,
              kDivSpeed = 5, kDivYawRate = 6, kDivX = 7, kDivY = 8, kTimeAdvance = 9,
              kTimeForward = 10, kRestored = 11, kNWalls = 12, kNObstacles = 13,
              kPerObstacle = 14;
const char* const kAttributes[] = {"vehicle_body", "wall_geoms", "obstacle_bodies",
                                   "contact_gap",  "x_joint",    "y_joint",
                                   "yaw_joint",    "max_speed",  "max_yaw_rate"};
constexpr signed char kNone = 0, kVehicle = 1, kWall = 2, kObstacle = 3;

int LiveSize(int n_walls, int n_obstacles) {
  return kPerObstacle + n_obstacles + 2 * (n_walls + n_obstacles);
}

int NState(const mjModel* m, int instance) {
  const int nw = static_cast<int>(Words(Config(m, instance, "wall_geoms")).size());
  const int no = static_cast<int>(Words(Config(m, instance, "obstacle_bodies")).size());
  return 2 * LiveSize(nw, no);
}
}  // namespace mon

class Monitor {
 public:
  bool Init(const mjModel* m, int instance, std::string* error) {
    const std::string hull = Name(m, instance, "vehicle_body", "ubvms/hull", error);
    if (hull.empty()) return false;
    const int hull_id = mj_name2id(m, mjOBJ_BODY, hull.c_str());
    if (hull_id < 0) {
      *error = "attribute 'vehicle_body': no body named '" + hull + "'";
      return false;
    }
    const std::vector<std::string> walls = Words(Config(m, instance, "wall_geoms"));
    const std::vector<std::string> obstacles = Words(Config(m, instance, "obstacle_bodies"));
    n_walls_ = static_cast<int>(walls.size());
    n_obstacles_ = static_cast<int>(obstacles.size());
    live_ = mon::LiveSize(n_walls_, n_obstacles_);
    kind_.assign(m->ngeom, mon::kNone);
    pair_.assign(m->ngeom, -1);
    for (int g = 0; g < m->ngeom; ++g) {
      if (m->body_rootid[m->geom_bodyid[g]] == hull_id) kind_[g] = mon::kVehicle;
    }
    for (int i = 0; i < n_walls_; ++i) {
      const int g = mj_name2id(m, mjOBJ_GEOM, walls[i].c_str());
      if (g < 0) {
        *error = "attribute 'wall_geoms': no geom named '" + walls[i] + "'";
        return false;
      }
      kind_[g] = mon::kWall;
      pair_[g] = i;
    }
    for (int i = 0; i < n_obstacles_; ++i) {
      const int b = mj_name2id(m, mjOBJ_BODY, obstacles[i].c_str());
      if (b < 0) {
        *error = "attribute 'obstacle_bodies': no body named '" + obstacles[i] + "'";
        return false;
      }
      for (int g = 0; g < m->ngeom; ++g) {
        if (m->geom_bodyid[g] == b) {
          kind_[g] = mon::kObstacle;
          pair_[g] = n_walls_ + i;
        }
      }
    }
    if (!Number(m, instance, "contact_gap", "1", &gap_, error)) return false;
    if (!(gap_ >= 0)) {
      *error = "attribute 'contact_gap': must be >= 0";
      return false;
    }
    if (!Number(m, instance, "max_speed", "50", &max_speed_, error)) return false;
    if (!Number(m, instance, "max_yaw_rate", "100", &max_yaw_rate_, error)) return false;
    if (!(max_speed_ > 0) || !(max_yaw_rate_ > 0)) {
      *error = "attributes 'max_speed' and 'max_yaw_rate': must be > 0";
      return false;
    }
    max_speed_sq_ = max_speed_ * max_speed_;  // Python's DIVERGED_SPEED_MPS**2
    std::string xj = Name(m, instance, "x_joint", "ubvms/x", error);
    std::string yj = Name(m, instance, "y_joint", "ubvms/y", error);
    std::string rj = Name(m, instance, "yaw_joint", "ubvms/yaw", error);
    if (xj.empty() || yj.empty() || rj.empty()) return false;
    return FindJoint(m, xj, "x_joint", &qx_, &dx_, error) &&
           FindJoint(m, yj, "y_joint", &qy_, &dy_, error) &&
           FindJoint(m, rj, "yaw_joint", &qr_, &dr_, error);
  }

  int live() const { return live_; }

  void Clear(mjtNum* s) const {
    for (int i = 0; i < live_; ++i) s[i] = 0;
    for (int i = mon::kDivTime; i <= mon::kTimeForward; ++i) s[i] = kNaN;
    s[mon::kNWalls] = n_walls_;
    s[mon::kNObstacles] = n_obstacles_;
    mjtNum* last = s + LastTouch();
    for (int i = 0; i < NPairs(); ++i) last[i] = kNaN;
  }

  void Reset(mjtNum* s) const {
    std::memcpy(s + live_, s, sizeof(mjtNum) * live_);
    Clear(s);
  }

  void Compute(const mjModel* m, mjData* d, int instance) const {
    d->plugin_state[m->plugin_stateadr[instance] + mon::kTimeForward] = d->time;
  }

  void Advance(const mjModel* m, mjData* d, int instance) const {
    mjtNum* s = d->plugin_state + m->plugin_stateadr[instance];
    if (BadValueReset(d)) {
      if (!s[mon::kRestored]) {
        std::memcpy(s, s + live_, sizeof(mjtNum) * live_);
        s[mon::kRestored] = 1;
        if (!s[mon::kDiverged]) {
          // The failing step started after the last advance (or at the reset's mj_forward).
          double t = s[mon::kTimeAdvance];
          if (std::isnan(t)) t = s[mon::kTimeForward];
          if (std::isnan(t)) t = 0.0;
          s[mon::kDiverged] = 2;
          s[mon::kDivTime] = t;
          for (int i = mon::kDivSpeed; i <= mon::kDivY; ++i) s[i] = kNaN;
        }
      }
      return;
    }
    if (s[mon::kDiverged]) return;
    const double t = d->time;
    // Twin.step's check, same expression and order.
    const double xd = d->qvel[dx_], yd = d->qvel[dy_], r = d->qvel[dr_];
    if (!(xd * xd + yd * yd <= max_speed_sq_ && -max_yaw_rate_ <= r && r <= max_yaw_rate_)) {
      s[mon::kDiverged] = 1;
      s[mon::kDivTime] = t;
      s[mon::kDivSpeed] = PyHypot(xd, yd);
      s[mon::kDivYawRate] = r;
      s[mon::kDivX] = d->qpos[qx_];
      s[mon::kDivY] = d->qpos[qy_];
      s[mon::kTimeAdvance] = t;
      return;
    }
    Count(d, s, t);
    s[mon::kTimeAdvance] = t;
  }

 private:
  int NPairs() const { return n_walls_ + n_obstacles_; }
  int Touching() const { return mon::kPerObstacle + n_obstacles_; }
  int LastTouch() const { return Touching() + NPairs(); }

  // Twin._count_contacts.
  void Count(const mjData* d, mjtNum* s, double t) const {
    const int np = NPairs();
    if (np == 0) return;
    now_.assign(np, 0);
    bool any = false;
    for (int i = 0; i < d->ncon; ++i) {
      const int g1 = d->contact[i].geom[0], g2 = d->contact[i].geom[1];
      if (g1 < 0 || g2 < 0) continue;
      const signed char k1 = kind_[g1], k2 = kind_[g2];
      if (k1 == mon::kVehicle && (k2 == mon::kWall || k2 == mon::kObstacle)) {
        now_[pair_[g2]] = 1;
        any = true;
      } else if (k2 == mon::kVehicle && (k1 == mon::kWall || k1 == mon::kObstacle)) {
        now_[pair_[g1]] = 1;
        any = true;
      }
    }
    mjtNum* touching = s + Touching();
    mjtNum* last = s + LastTouch();
    if (!any && !s[mon::kInContact]) return;  // nothing now, nothing before: no change
    for (int p = 0; p < np; ++p) {
      if (now_[p] && !touching[p]) {
        const double l = last[p];
        if (!std::isnan(l) && t - l <= gap_) continue;  // the same episode, after chatter
        if (p >= n_walls_) {
          s[mon::kObstacles] += 1;
          s[mon::kPerObstacle + (p - n_walls_)] += 1;
        } else {
          s[mon::kWalls] += 1;
        }
      }
    }
    for (int p = 0; p < np; ++p) {
      if (now_[p]) last[p] = t;
      touching[p] = now_[p];
    }
    s[mon::kInContact] = any ? 1 : 0;
  }

  int n_walls_ = 0, n_obstacles_ = 0, live_ = 0;
  int qx_ = -1, qy_ = -1, qr_ = -1, dx_ = -1, dy_ = -1, dr_ = -1;
  double gap_ = 1.0, max_speed_ = 50, max_yaw_rate_ = 100, max_speed_sq_ = 2500;
  std::vector<signed char> kind_;
  std::vector<int> pair_;
  mutable std::vector<char> now_;  // scratch (one mjData per instance object: no sharing)
};

// ------------------------------------------------------------------------------- registration

template <class T>
int InitInstance(const mjModel* m, mjData* d, int instance, const char* plugin) {
  T* obj = new T();
  std::string error;
  if (!obj->Init(m, instance, &error)) {
    mju_warning("%s: %s", InstanceLabel(m, instance, plugin).c_str(), error.c_str());
    delete obj;
    return -1;
  }
  d->plugin_data[instance] = reinterpret_cast<uintptr_t>(obj);
  return 0;
}

template <class T>
void DestroyInstance(mjData* d, int instance) {
  delete DataOf<T>(d, instance);
  d->plugin_data[instance] = 0;
}

void RegisterObstacle() {
  mjpPlugin p;
  mjp_defaultPlugin(&p);
  p.name = kObstacleName;
  p.capabilityflags |= mjPLUGIN_PASSIVE;
  p.nattribute = sizeof(ob::kAttributes) / sizeof(ob::kAttributes[0]);
  p.attributes = ob::kAttributes;
  p.nstate = +[](const mjModel* m, int instance) { return ob::kNState; };
  p.init = +[](const mjModel* m, mjData* d, int instance) {
    const int rc = InitInstance<Obstacle>(m, d, instance, kObstacleName);
    if (rc == 0) {
      // Initial state (mj_makeData calls reset right after init; this keeps its copy defined).
      mjtNum* s = d->plugin_state + m->plugin_stateadr[instance];
      DataOf<Obstacle>(d, instance)->Rest(s);
    }
    return rc;
  };
  p.destroy = +[](mjData* d, int instance) { DestroyInstance<Obstacle>(d, instance); };
  p.reset = +[](const mjModel* m, mjtNum* state, void* data, int instance) {
    static_cast<Obstacle*>(data)->Reset(state);
  };
  p.compute = +[](const mjModel* m, mjData* d, int instance, int capability_bit) {
    DataOf<Obstacle>(d, instance)->Compute(m, d, instance);
  };
  p.advance = +[](const mjModel* m, mjData* d, int instance) {
    DataOf<Obstacle>(d, instance)->Advance(m, d, instance);
  };
  mjp_registerPlugin(&p);
}

void RegisterMonitor() {
  mjpPlugin p;
  mjp_defaultPlugin(&p);
  p.name = kMonitorName;
  p.capabilityflags |= mjPLUGIN_PASSIVE;
  p.nattribute = sizeof(mon::kAttributes) / sizeof(mon::kAttributes[0]);
  p.attributes = mon::kAttributes;
  p.nstate = +[](const mjModel* m, int instance) { return mon::NState(m, instance); };
  p.init = +[](const mjModel* m, mjData* d, int instance) {
    const int rc = InitInstance<Monitor>(m, d, instance, kMonitorName);
    if (rc == 0) {
      mjtNum* s = d->plugin_state + m->plugin_stateadr[instance];
      DataOf<Monitor>(d, instance)->Clear(s);
    }
    return rc;
  };
  p.destroy = +[](mjData* d, int instance) { DestroyInstance<Monitor>(d, instance); };
  p.reset = +[](const mjModel* m, mjtNum* state, void* data, int instance) {
    static_cast<Monitor*>(data)->Reset(state);
  };
  p.compute = +[](const mjModel* m, mjData* d, int instance, int capability_bit) {
    DataOf<Monitor>(d, instance)->Compute(m, d, instance);
  };
  p.advance = +[](const mjModel* m, mjData* d, int instance) {
    DataOf<Monitor>(d, instance)->Advance(m, d, instance);
  };
  mjp_registerPlugin(&p);
}

}  // namespace
}  // namespace ubvms

// For the tests (ctypes): the activation distance as the plugin computes it.
UBVMS_EXPORT double ubvms_py_hypot(double x, double y) { return ubvms::PyHypot(x, y); }

mjPLUGIN_LIB_INIT(ubvms_obstacles) {
  if (!ubvms::RuntimeMatchesHeaders(ubvms::kObstacleName)) return;
  ubvms::RegisterObstacle();
  ubvms::RegisterMonitor();
}
