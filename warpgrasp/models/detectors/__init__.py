"""Open-vocabulary detectors behind one interface (``base.Detector``). Backends import their
libraries lazily, so that warpgrasp runs without them."""

from .base import Detections, Detector, MissingBackendError

__all__ = ["Detections", "Detector", "MissingBackendError"]
