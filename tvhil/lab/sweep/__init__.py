"""Sweeps: the spec (axes, Monte Carlo, gates), the engine (local pool or Ray) and the report."""
