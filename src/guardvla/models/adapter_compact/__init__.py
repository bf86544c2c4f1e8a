"""adapter-compact: a VLA-Adapter-like compact VLA."""
