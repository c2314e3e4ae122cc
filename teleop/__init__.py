"""teleop: master-slave telemanipulation of continuum robots over zenoh, on the models of :mod:`cbr`.

Nodes (each its own process, ``teleop master|slave|plant|record``; all together ``teleop session``):

* :mod:`teleop.master`: operator device adapters (scripted circle/figure8, CSV file, recorded MCAP trial,
  keyboard) at 500 Hz;
* :mod:`teleop.slave`: the 1 kHz controller (dVRK semantics, limits, watchdog, the whole-robot IK of
  :mod:`cbr.ik`, optional online compensation of a tip load);
* :mod:`teleop.plant`: the simulated robot (exact model by table, rigid base, optional tip load), state at
  1 kHz, tracker at 60 Hz;
* :mod:`teleop.recorder`: every topic to MCAP; :mod:`teleop.inspect`, :mod:`teleop.replay`,
  :mod:`teleop.recover`: what a recording holds, playing it back, repairing a truncated one;
* :mod:`teleop.viz`: the meshcat scene; :mod:`teleop.session`: orchestration and summary.

Messages: :mod:`teleop.messages` and docs/messages.md; transport: :mod:`teleop.transport`.
"""

#: The robot every node uses unless told otherwise (the paper's 7.5 mm robot), relative to the repository.
DEFAULT_ROBOT_FILE = "robots/xu_simaan_7p5mm.toml"

__all__ = ["DEFAULT_ROBOT_FILE", "messages", "transport", "clock", "geometry", "master", "slave", "plant", "recorder", "session", "errors"]
