"""The GuardVLA method: variants, trigger modules, thresholds, keys, verification."""
