"""Analyses of fits: stability tables, Fisher forecasts, prior sensitivity, sweeps."""
