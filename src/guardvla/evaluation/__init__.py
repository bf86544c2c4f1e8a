"""Simulator rollouts with fixed seeds, success rates with Wilson intervals, videos."""
