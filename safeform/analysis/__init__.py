"""Judging a recorded flight: the per-sample limits, the mission metrics, the lower bounds, the audit."""
