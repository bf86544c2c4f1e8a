"""A run: its named presets (presets.py) and its benign stages (pipeline.py: demonstrations, the base model,
fine-tuning, rollouts), on which attacks and the owner's stages build."""
