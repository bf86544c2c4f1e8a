"""openvla-oft: OpenVLA-OFT checkpoints in their published layout (Prismatic HF format + separate heads)."""
