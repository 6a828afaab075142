"""Datasets: the synthetic stereo scene renderer (numpy only) and the torch datasets."""
