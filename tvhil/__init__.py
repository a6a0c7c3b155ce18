"""tvhil: a CAN-bus hardware-in-the-loop torque-vectoring controller for a rear-wheel-drive EV.
Imports point inwards only; the controller side never imports sim. Design notes: docs/design/core.md."""

__version__ = "0.1.0"

from tvhil.numba_cache import configure_numba_cache  # noqa: E402  (before anything imports numba)

configure_numba_cache()
