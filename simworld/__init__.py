"""The simulated world: bodies that stand in for the quadcopters, and the in-process reference runner.

A body follows eq. (1), the double integrator that the paper's inner PID loop makes of a quadcopter,
optionally with a first-order acceleration lag and measurement noise (:mod:`simworld.bodies`). The
reference runner (:mod:`simworld.reference`) composes the agents' laws, the virtual leader and the bodies
in one process; the simworld process that serves the distributed agents arrives with the runtime, and
the obstacle world and range sensors with the planner.
"""
