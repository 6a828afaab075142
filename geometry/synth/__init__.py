"""The synthetic stereo world: numpy-only scenes rendered in KITTI layout (``stereo-rcnn synth``)."""
