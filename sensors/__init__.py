"""What the instruments report (overhead camera, scanning sonar); never what the filters believe."""

import os

# The camera renders offscreen through EGL (headless, CPU); mujoco picks its GL backend when it
# is first imported, so this must come first. A user's MUJOCO_GL wins.
os.environ.setdefault("MUJOCO_GL", "egl")
