"""oft-compact: an OpenVLA-OFT-like compact VLA."""
