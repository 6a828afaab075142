"""stereo-rcnn: the console script's dispatcher. The code lives in geometry/, model/, export/, service/."""

__version__ = "0.1.0"
