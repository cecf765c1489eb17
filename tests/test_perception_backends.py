"""Perception with a fake detector and segmenter (fast tier): what the stage does with the
boxes, masks, labels and scores a backend gives, on a rendered frame with known masks. The
real backends are tested in test_detectors.py and test_sam.py."""

from __future__ import annotations

import numpy as np
import pytest

from warpgrasp.models.detectors.base import Detections
from warpgrasp.pipelines.perception import Perception
from warpgrasp.synthetic import tabletop_scene


@pytest.fixture(scope="module")
def scene():
    return tabletop_scene(["mug", "box", "bowl"], seed=4, distance=0.75)


def truth_boxes(scene) -> np.ndarray:
    boxes = []
    for k in range(len(scene.objects)):
        ys, xs = np.nonzero(scene.masks == k)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    return np.asarray(boxes, float)


class FakeDetector:
    name = "fake"

    def __init__(self, detections: Detections):
        self.detections = detections
        self.asked: list[list[str]] = []

    def detect(self, image, classes):
        self.asked.append(list(classes))
        return self.detections


class FakeSegmenter:
    """The true masks, grown by ``spill`` pixels onto the table (as a loose SAM mask is)."""

    def __init__(self, scene, spill: int = 0):
        self.scene, self.spill = scene, spill
        self.boxes: list[np.ndarray] = []

    def segment(self, image, boxes):
        from scipy.ndimage import binary_dilation

        self.boxes.append(np.asarray(boxes))
        masks = np.stack([self.scene.masks == k for k in range(len(boxes))])
        if self.spill:
            masks = np.stack([binary_dilation(m, iterations=self.spill) for m in masks])
        return masks, np.ones(len(boxes))


def object_pixels(scene, obj) -> np.ndarray:
    """Which true object each of ``obj``'s points was seen on (-1: the table), by projecting
    the points back into the image."""
    cam = scene.frame.camera
    x, y, z = obj.points.T
    u = np.clip(np.round(cam.fx * x / z + cam.cx).astype(int), 0, cam.width - 1)
    v = np.clip(np.round(cam.fy * y / z + cam.cy).astype(int), 0, cam.height - 1)
    return scene.masks[v, u]


@pytest.mark.slow
def test_each_detection_becomes_its_object_with_label_and_score(scene) -> None:
    boxes = truth_boxes(scene)
    det = FakeDetector(Detections(boxes, np.array([0.9, 0.8, 0.7]), ["mug", "box", "bowl"]))
    seg = FakeSegmenter(scene, spill=6)  # masks reach 6 px onto the table
    seen = Perception(detector=det, segmenter=seg)(scene.frame, ["mug", "box", "bowl"])
    assert det.asked == [["mug", "box", "bowl"]]
    np.testing.assert_array_equal(seg.boxes[0], boxes)  # the detector's boxes prompt the masks
    assert {o.label for o in seen.objects} == {"mug", "box", "bowl"}
    assert seen.plane is not None and {"detect_ms", "segment_ms"} <= set(seen.timings_ms)
    for obj in seen.objects:
        k = ["mug", "box", "bowl"].index(obj.label)
        assert obj.score == pytest.approx([0.9, 0.8, 0.7][k])
        on = object_pixels(scene, obj)
        # the table under the spilled mask is cut away: the points are the object's own
        assert len(on) > 100 and (on == k).mean() > 0.98, (obj.label, (on == k).mean())


def test_without_a_segmenter_the_boxes_are_the_masks_less_the_table(scene) -> None:
    boxes = truth_boxes(scene)
    det = FakeDetector(Detections(boxes[:1], np.array([0.5]), ["mug"]))
    (obj,) = Perception(detector=det)(scene.frame, ["mug"]).objects
    on = object_pixels(scene, obj)
    assert obj.label == "mug" and (on == 0).mean() > 0.95


def test_max_objects_keeps_the_most_confident_and_no_detections_is_no_objects(scene) -> None:
    boxes = truth_boxes(scene)
    det = FakeDetector(Detections(boxes, np.array([0.2, 0.9, 0.5]), ["mug", "box", "bowl"]))
    seen = Perception(detector=det, segmenter=FakeSegmenter(scene))(scene.frame, ["x"], 1)
    assert [o.label for o in seen.objects] == ["box"]
    empty = Perception(detector=FakeDetector(Detections()), segmenter=FakeSegmenter(scene))
    assert empty(scene.frame, ["mug"]).objects == []
