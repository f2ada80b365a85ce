"""The physical world: the scenario's MuJoCo model composed with MjSpec (:mod:`~twin.physics.world`),
the fluid forces (:mod:`~twin.physics.fluid`, the Python reference of the native plugin),
kinematic obstacles (:mod:`~twin.physics.obstacles`), the native MuJoCo plugins
(:mod:`~twin.physics.native`) and :class:`~twin.physics.sim.Twin`, which steps them."""
