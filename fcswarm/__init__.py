"""fcswarm: distributed fixed-time formation-containment control for quadcopter swarms.

A Python implementation of Y.-H. Su, P. Bhowmick and A. Lanzon, "A Fixed-Time Formation-Containment
Control Scheme for Multi-Agent Systems With Motion Planning: Applications to Quadcopter UAVs", IEEE
Transactions on Vehicular Technology 73(7), 9495-9507, 2024.

This package is the contract every process shares (scenarios, topology, the run record) and the
``fcswarm`` command; the roles live in the sibling packages ``agent``, ``planner``, ``simworld`` and
``hwbridge``.
"""

__version__ = "0.1.0"
