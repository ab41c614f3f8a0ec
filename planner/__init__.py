"""The planner role: one process hosting the virtual leader, node N+1 of the graph (Sec. III-D).

It integrates the virtual leader's motion and publishes its state (and later the scaling vector s of
eq. 39). For now the virtual leader moves at a constant velocity, as in the paper's simulation study
(Sec. IV); Algorithms 1 and 2 (goal seeking, obstacle avoidance from the leaders' detections, choke
points) build on :mod:`planner.virtual_leader`.
"""
