"""Grounding DINO (Liu et al., 2023) through Hugging Face ``transformers``, from a local folder:
the pip-installable open-vocabulary detector (extra ``hf``). Nothing is downloaded: the folder
must hold the model and processor files (``save_pretrained`` output)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .base import Detections, MissingBackendError


def import_transformers():  # type: ignore[no-untyped-def]
    try:
        import transformers
    except ImportError as exc:
        raise MissingBackendError(
            f"the Grounding DINO backend needs transformers: pip install 'warpgrasp[hf]' ({exc})"
        ) from None
    return transformers


def _match(label: str, classes: Sequence[str]) -> str:
    """The request's class a predicted phrase refers to (the phrase itself when none)."""
    low = label.strip().lower()
    for c in classes:
        if low == c.lower():
            return c
    for c in classes:
        if c.lower() in low or low in c.lower():
            return c
    return label.strip() or (classes[0] if classes else "object")


class GroundingDinoDetector:
    name = "grounding-dino"

    def __init__(
        self,
        folder: str | Path,
        device: str = "cpu",
        box_threshold: float = 0.3,
        text_threshold: float = 0.25,
    ):
        tf = import_transformers()
        folder = Path(folder)
        if not folder.is_dir():
            raise FileNotFoundError(f"Grounding DINO folder not found: {folder}")
        self.processor = tf.AutoProcessor.from_pretrained(folder, local_files_only=True)
        self.model = tf.AutoModelForZeroShotObjectDetection.from_pretrained(
            folder, local_files_only=True
        )
        self.model.to(device).eval()
        self.device = device
        self.box_threshold = box_threshold
        self.text_threshold = text_threshold

    def detect(self, image: np.ndarray, classes: Sequence[str]) -> Detections:
        import torch

        if not classes:
            raise ValueError(
                'Grounding DINO needs class names: pass options.classes, e.g. ["mug", "bowl"]'
            )
        text = ". ".join(c.strip().lower() for c in classes) + "."
        inputs = self.processor(images=image, text=text, return_tensors="pt").to(self.device)
        with torch.no_grad():
            outputs = self.model(**inputs)
        h, w = image.shape[:2]
        post = self.processor.post_process_grounded_object_detection
        try:
            res = post(
                outputs,
                inputs["input_ids"],
                threshold=self.box_threshold,
                text_threshold=self.text_threshold,
                target_sizes=[(h, w)],
            )[0]
        except TypeError:  # transformers < 4.51 named it box_threshold
            res = post(
                outputs,
                inputs["input_ids"],
                box_threshold=self.box_threshold,
                text_threshold=self.text_threshold,
                target_sizes=[(h, w)],
            )[0]
        labels = res.get("text_labels", res.get("labels", []))
        names = [_match(str(lab), classes) for lab in labels]
        boxes = res["boxes"].detach().cpu().numpy().reshape(-1, 4)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        return Detections(boxes, res["scores"].detach().cpu().numpy(), names)
