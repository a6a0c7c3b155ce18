"""Telemetry: the sink protocol nodes take, column-wise traces, and Rerun behind the sink."""
