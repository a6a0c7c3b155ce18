"""The simulated car: 3-DOF nonlinear rear-drive plant, tyres, motors, sensors, drivers, maneuvers and its CAN node.
The controller side of tvhil never imports it. Design notes: docs/design/sim.md (equations: sim/MODEL.md)."""

from tvhil.numba_cache import configure_numba_cache  # before the plant's modules import numba

configure_numba_cache()

#: the plant's integration step, s (a control period is a whole multiple of it)
PLANT_DT_S = 0.001
