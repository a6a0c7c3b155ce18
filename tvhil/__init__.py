"""tvhil: a CAN-bus hardware-in-the-loop torque-vectoring controller for a rear-wheel-drive EV.

Layers (imports point inwards only):

* pure model and control code (numpy only): :mod:`tvhil.config.vehicle`, :mod:`tvhil.control.linear`, :mod:`tvhil.control`;
* adapters, one per outside library: :mod:`tvhil.can.transport` (python-can), :mod:`tvhil.can.codec` (cantools),
  :mod:`tvhil.control.solver` (osqp), :mod:`tvhil.telemetry.rerun_sink` (rerun);
* nodes and the command line.

The controller side never imports :mod:`sim`; only CLI entry points that start the simulated car do, lazily.
"""

__version__ = "0.1.0"

from tvhil.numba_cache import configure_numba_cache  # noqa: E402  (before anything imports numba)

configure_numba_cache()
