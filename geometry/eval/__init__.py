"""Evaluation: KITTI AP, the geometry oracle, the diagnosis by substitution, the 3D confidence fit."""
