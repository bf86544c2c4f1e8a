"""vla-adapter: VLA-Adapter checkpoints in their published layout (Prismatic with Qwen2.5 and the Pro head)."""
