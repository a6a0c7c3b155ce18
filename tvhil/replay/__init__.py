"""Replay: the controller run open loop on a recorded CAN log, and signal maps for any car's DBC."""
