"""Batch prediction over KITTI-layout folders, locally or on a Ray cluster."""
