"""The pipeline's nodes, one process each, and the logic they run.

* :mod:`teleop.nodes.master`: the operator's device at 500 Hz;
* :mod:`teleop.nodes.slave`: the 1 kHz controller node; its logic, without transport, in
  :mod:`teleop.nodes.slave_controller`; online tip-load compensation in :mod:`teleop.nodes.compensator`;
* :mod:`teleop.nodes.plant`: the simulated robot node; the robot itself, without transport, in
  :mod:`teleop.nodes.plant_model`; its tip loads and their loaded truth in :mod:`teleop.nodes.tip_load`;
* :mod:`teleop.nodes.recorder`: every topic to an MCAP file.

Nothing is imported here: a process loads the node it runs, from its module.
"""

__all__: list[str] = []
