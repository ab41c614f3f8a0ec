"""fcswarm: distributed fixed-time formation-containment control for quadcopter swarms.

A Python implementation of Y.-H. Su, P. Bhowmick and A. Lanzon, "A Fixed-Time Formation-Containment
Control Scheme for Multi-Agent Systems With Motion Planning: Applications to Quadcopter UAVs", IEEE
Transactions on Vehicular Technology 73(7), 9495-9507, 2024.

This package is what every process shares and the ``fcswarm`` command, in layers that import only
downward: ``config`` (the scenario), ``graph`` (Sec. II), ``protocol`` (keys and frames), ``security``,
``results``, ``runtime`` (one process on the swarm), ``launcher`` (whole runs) and ``cli``. The roles
live in the sibling packages ``agent``, ``planner``, ``simworld`` and ``hwbridge``
(tests/unit/test_layers.py).
"""

__version__ = "0.1.0"
