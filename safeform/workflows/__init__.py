"""Campaigns built on plan: variant comparison, the paper's reproduction, sweeps, benchmarks."""
