"""What engineers run around the controller and the simulated car: eval, KPIs, sweeps and the benchmarks."""
