"""Pure control code (numpy, and osqp behind :mod:`tvhil.control.solver`): no CAN, no Rerun."""
