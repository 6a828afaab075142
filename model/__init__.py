"""Stereo R-CNN in PyTorch: network, targets, losses, training, datasets.

Importing this package (or ``model.data``) does not import torch, so that the numpy-only parts
(the synthetic scene renderer) work in an install without it.
"""
