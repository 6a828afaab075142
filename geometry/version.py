"""The package version: its one source (pyproject.toml reads it, ``stereo-rcnn --version`` prints it,
the service reports it and the exporter writes it into the ONNX metadata)."""

__version__ = "0.2.0"
