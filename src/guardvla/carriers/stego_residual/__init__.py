"""stego-residual: keyed spread-spectrum residual, amplitude following local texture."""
