"""The planner role: one process hosting the virtual leader, node N+1 of the graph (Sec. III-D).

It moves the virtual leader and publishes its reference and the scaling vector s of eq. (39). Without a
goal the virtual leader moves at a constant velocity, as in the paper's simulation study (Sec. IV,
:mod:`planner.virtual_leader`); with one, Algorithms 1 and 2 (:mod:`planner.planner`, the fields of
:mod:`planner.potentials`) steer it to the goal around the obstacles the leaders' beams report
(:mod:`planner.obstacle_map`) and shrink the formation through choke points. The planner never sees the
world: only the leaders' reports (docs/planner.md). :mod:`planner.process` is the process.
"""
