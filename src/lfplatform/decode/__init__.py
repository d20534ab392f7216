"""From per-pixel network outputs to objects: trajectory decoding, clustering, NMS."""
