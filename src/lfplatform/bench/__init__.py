"""``lfplatform bench``: side-by-side performance measurements (see :mod:`lfplatform.bench.run`) and the BEV
comparison network of the range-scaling benchmark (:mod:`lfplatform.bench.bev`)."""
