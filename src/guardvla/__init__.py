"""GuardVLA: ownership verification for Vision-Language-Action policies (docs/architecture.md: the layers)."""
