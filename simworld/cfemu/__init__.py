"""An emulated Crazyflie 2.1 that speaks CRTP over UDP, so that the real cflib (``udp://`` driver) can
connect to it and fly it like a vehicle (docs/crazyflie.md §2).

Layers, from the wire inwards:

* :mod:`simworld.cfemu.crtp` — packet header, type codes, value packing, quaternion decompression (pure);
* :mod:`simworld.cfemu.toc` — the log and parameter tables of contents the emulator exposes (pure);
* :mod:`simworld.cfemu.firmware` — one vehicle's firmware behaviour: packets in → packets out, the log
  engine, parameters, commanders, watchdogs, emergency stop, and its dynamics (pure, no I/O);
* :mod:`simworld.cfemu.server` — the socket loop: one UDP socket per vehicle on 127.0.0.1, the clock,
  optional latency and loss on streaming traffic.
"""
