"""Metrics computed from episode logs: closed-loop (nuPlan-style) and prediction."""
