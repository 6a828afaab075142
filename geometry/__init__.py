"""Stereo geometry in numpy: KITTI formats, 3D boxes, the box estimator, dense alignment, evaluation.

This package imports numpy, OpenCV and numba (the alignment's compiled loops) only, and no other package
of the project.
"""
