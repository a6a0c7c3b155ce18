"""The CAN layer: the DBC codec, E2E protection, bus access, bus load and fault injection."""
