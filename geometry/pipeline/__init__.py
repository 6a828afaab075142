"""The run-time 3D pipeline after the network: box estimator, dense alignment, dimension fit, plausibility, 3D confidence."""
