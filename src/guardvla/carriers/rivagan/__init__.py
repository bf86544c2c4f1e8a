"""rivagan: invisible-watermark's learned RivaGAN encoder/decoder (optional extra)."""
