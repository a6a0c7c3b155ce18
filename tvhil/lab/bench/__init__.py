"""Every benchmark behind ``tvhil bench``: controller, MPC, codec, replay, link and real time."""
