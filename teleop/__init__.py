"""teleop: master-slave telemanipulation of continuum robots over zenoh, on the models of :mod:`cbr`.

Nodes (each its own process, ``teleop master|slave|plant|record``; all together ``teleop session``):

* :mod:`teleop.nodes.master`: operator device adapters (scripted circle/figure8, CSV file, recorded MCAP trial,
  keyboard) at 500 Hz;
* :mod:`teleop.nodes.slave`: the 1 kHz controller, its logic in :mod:`teleop.nodes.slave_controller` (dVRK
  semantics, limits, watchdog, the whole-robot IK of :mod:`cbr.kinematics.ik`), optional online compensation of
  a tip load;
* :mod:`teleop.nodes.plant`: the simulated robot of :mod:`teleop.nodes.plant_model` (exact model by table, rigid
  base) with an optional tip load, state at 1 kHz, tracker at 60 Hz;
* :mod:`teleop.nodes.recorder`: every topic to MCAP; :mod:`teleop.tools.inspect`, :mod:`teleop.tools.replay`,
  :mod:`teleop.tools.recover`: what a recording holds, playing it back, repairing a truncated one (the format:
  :mod:`teleop.recording`);
* :mod:`teleop.viz`: the meshcat scene; :mod:`teleop.session`: orchestration and summary.

Messages: :mod:`teleop.messages` and docs/messages.md; transport: :mod:`teleop.transport`.
"""

__all__: list[str] = []
