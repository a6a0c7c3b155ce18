"""Configuration: vehicle and sensor parameters, accepted ranges, .tir tyre files."""
