"""The controller node: CAN parsing (car state), the control cycle, output safety and clocks."""
