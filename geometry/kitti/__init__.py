"""KITTI file formats: labels, the dataset folder layout and splits, result records and lines."""
