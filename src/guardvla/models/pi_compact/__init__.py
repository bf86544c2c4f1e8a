"""pi-compact: a pi0.5-like compact VLA (SigLIP, Gemma, flow-matching action expert)."""
