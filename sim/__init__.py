"""The simulated vehicle: 3-DOF nonlinear rear-drive plant, motors, drivers and maneuvers (see ``sim/MODEL.md``).

May import the shared pieces of :mod:`tvhil` (parameters, signals, codec); :mod:`tvhil`'s controller side never
imports this package.
"""

from tvhil.numba_cache import configure_numba_cache  # before the plant's modules import numba

configure_numba_cache()

#: the plant's integration step, s (a control period is a whole multiple of it)
PLANT_DT_S = 0.001
