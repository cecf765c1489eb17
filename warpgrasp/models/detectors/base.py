"""The detector interface: ``detect(image, classes) -> Detections``."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


@dataclass
class Detections:
    """Boxes in pixels [x0, y0, x1, y1] (D, 4), scores (D,), one label per box."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    labels: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.boxes = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 4)
        self.scores = np.asarray(self.scores, dtype=np.float64).reshape(-1)
        if not (len(self.boxes) == len(self.scores) == len(self.labels)):
            raise ValueError(
                f"detections disagree: {len(self.boxes)} boxes, {len(self.scores)} scores, {len(self.labels)} labels"
            )

    def __len__(self) -> int:
        return len(self.labels)


class Detector(Protocol):
    """An open-vocabulary detector: boxes for the named classes in an RGB image (H, W, 3) uint8."""

    name: str

    def detect(self, image: np.ndarray, classes: Sequence[str]) -> Detections: ...


class MissingBackendError(RuntimeError):
    """A configured backend's library is not installed; the message says how to install it."""
