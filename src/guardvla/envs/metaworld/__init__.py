"""Meta-World (MT1) backend: the embedded default."""
