"""stegastamp: a learned encoder/decoder of the StegaStamp / HiDDeN kind, trained on rendered frames."""
