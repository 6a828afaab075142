"""stereo-rcnn: the console script's dispatcher. The code lives in geometry/, model/, export/, service/."""

from geometry.version import __version__

__all__ = ["__version__"]
