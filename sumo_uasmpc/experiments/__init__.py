"""Sweeps, batch evaluation and reports."""
