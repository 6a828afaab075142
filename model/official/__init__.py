"""The network of the authors' released KITTI weights (HKUST-Aerial-Robotics/Stereo-RCNN,
``stereo_rcnn_*_6477.pth``), served through this project's checkpoint, export and service.

- :mod:`model.official.network`: the architecture (the ``official`` / ``official-tiny`` presets).
- :mod:`model.official.ops`: the release's anchors, box coding, RoI level rule and RoIAlign.
- :mod:`model.official.importer`: the release's pickle -> a checkpoint of this project
  (``stereo-rcnn import-official``).
- :mod:`model.official.release_file`: writes a file in the release's format (tests, benchmarks).
"""
