"""The hardware role: a bridge that stands in for simworld on the same keys, driving Crazyflies through
cflib (docs/design.md §10).

* :mod:`hwbridge.convert` — log values in the firmware's units → fcswarm's SI world frame (pure);
* :mod:`hwbridge.setpoint` — u_i → the full-state setpoint's references (pure);
* :mod:`hwbridge.vehicle` — one Crazyflie over cflib: bounded connect, parameters, log blocks, setpoints,
  high-level commander, emergency stop, link health;
* :mod:`hwbridge.bridge` — all the vehicles of a scenario through the mission phases (arm checks,
  take-off, hand-over, landing, watchdogs, lost vehicles, emergency stop);
* :mod:`hwbridge.process` — the process on the swarm's keys (``fcswarm hwbridge``);
* :mod:`hwbridge.preflight` — every vehicle connected and checked as before take-off, as one table
  (``fcswarm preflight``);
* :mod:`hwbridge.mocap` — the motion-capture adapter (``fcswarm mocap``): Qualisys QTM's rigid bodies as
  each vehicle's pose on the swarm's keys;
* :mod:`hwbridge.extpos` — those poses forwarded to each vehicle's estimator as external positions.

cflib and Qualisys's SDK are imported lazily (``pip install -e ".[hw]"``).
"""
