"""Fine-tuning recipes (setup / train / save), augmentation and multi-GPU glue."""
