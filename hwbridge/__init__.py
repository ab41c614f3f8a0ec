"""The hardware role: one bridge per Crazyradio that stands in for simworld on the same keys.

It will drive Crazyflies through cflib: their state estimates and multi-ranger readings in, full-state
setpoints (the agents' accelerations as feed-forward) out, with take-off, landing and a dead-man
watchdog. Nothing here yet: it arrives with the Crazyflie deployment issue.
"""
