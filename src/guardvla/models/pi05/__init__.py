"""pi05: openpi pi0.5 checkpoints in openpi's PyTorch layout (PaliGemma + a Gemma action expert)."""
