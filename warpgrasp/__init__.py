"""warpgrasp: grasp perception from one RGB-D frame by shape and interaction warping."""

__version__ = "0.1.0"
