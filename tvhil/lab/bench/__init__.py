"""Every benchmark behind ``tvhil bench``, one module per section (plant, controller, mpc, codec, link and real
time, telemetry, replay, sweep), the summary of their targets and the docs page they are rendered into."""
