"""The agent role: one process per UAV (Sec. III).

An agent hears only its in-neighbours of the directed graph, computes the formation-containment errors
of eqs. (3)–(6) and its acceleration command of eq. (15), eq. (23) or the prescribed-time variant, and
sends the command to its body. This package holds the pure laws (:mod:`agent.gains`,
:mod:`agent.protocol`) and the agent process that runs them over Zenoh (:mod:`agent.process`).
``agent`` never imports ``simworld`` or ``hwbridge``: it cannot tell a simulated body from a Crazyflie.
"""
