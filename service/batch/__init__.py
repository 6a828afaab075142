"""The detector outside the HTTP server: one stereo pair (``detect``), or batch prediction over
KITTI-layout folders, locally or on a Ray cluster (``predict --model``)."""
