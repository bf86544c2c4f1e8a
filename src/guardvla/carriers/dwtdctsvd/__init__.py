"""dwtdctsvd: invisible-watermark's DWT-DCT-SVD embedder (optional extra)."""
