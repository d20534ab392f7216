"""The LaserFlow network: multi-sweep fusion, range-view backbone and prediction heads."""
