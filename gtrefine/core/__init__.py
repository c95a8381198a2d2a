"""The math: geometry, filters, ICP, GICP and the pose graph. Arrays and small typed parameters in,
arrays out; no config, dataset or file."""
