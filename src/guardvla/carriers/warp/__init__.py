"""warp: a WaNet-style smooth image warp derived from the secret."""
