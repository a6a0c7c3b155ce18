"""Configuration: vehicle and sensor parameters, TOML reading with named errors, accepted ranges, .tir files."""
