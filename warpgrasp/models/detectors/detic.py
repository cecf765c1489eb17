"""Detic (Zhou et al., 2022), the paper's open-vocabulary detector, on detectron2.

detectron2 is not on PyPI and its PyPI forks do not build, so this module imports it only when
the backend is built, and says how to install it when it is missing (README "Detic").
The vocabulary is the request's class names, embedded with Detic's CLIP text encoder.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .base import Detections, MissingBackendError

INSTALL_HINT = (
    "the Detic backend needs detectron2 and Detic, which are not on PyPI. Install them from source "
    "into this environment: pip install 'git+https://github.com/facebookresearch/detectron2.git'; "
    "git clone --recursive https://github.com/facebookresearch/Detic.git; pip install -r Detic/requirements.txt; "
    "and put Detic and Detic/third_party/CenterNet2 on PYTHONPATH (see README, 'Detic')."
)


def import_detectron2() -> Any:
    """The detectron2 module, or :class:`MissingBackendError` with the install steps."""
    try:
        import detectron2
        from detectron2 import config, engine  # noqa: F401
    except ImportError as exc:
        raise MissingBackendError(f"{INSTALL_HINT} (import failed: {exc})") from None
    try:
        from centernet.config import add_centernet_config  # noqa: F401
        from detic.config import add_detic_config  # noqa: F401
    except ImportError as exc:
        raise MissingBackendError(
            f"detectron2 is installed but Detic/CenterNet2 are not importable: {INSTALL_HINT} "
            f"(import failed: {exc})"
        ) from None
    return detectron2


class DeticDetector:
    name = "detic"

    def __init__(
        self,
        config_file: str | Path,
        checkpoint: str | Path,
        device: str = "cpu",
        score_threshold: float = 0.3,
    ):
        import_detectron2()
        from centernet.config import add_centernet_config
        from detectron2.config import get_cfg
        from detectron2.engine import DefaultPredictor
        from detic.config import add_detic_config

        cfg = get_cfg()
        add_centernet_config(cfg)
        add_detic_config(cfg)
        cfg.merge_from_file(str(config_file))
        cfg.MODEL.WEIGHTS = str(checkpoint)
        cfg.MODEL.DEVICE = device
        cfg.MODEL.ROI_HEADS.SCORE_THRESH_TEST = score_threshold
        cfg.MODEL.ROI_BOX_HEAD.ZEROSHOT_WEIGHT_PATH = "rand"  # replaced per request below
        cfg.MODEL.ROI_HEADS.ONE_CLASS_PER_PROPOSAL = True
        self.cfg = cfg
        self.predictor = DefaultPredictor(cfg)
        self._vocabulary: tuple[str, ...] = ()
        self._text_encoder: Any = None

    def _set_vocabulary(self, classes: Sequence[str]) -> None:
        import torch
        from detic.modeling.text.text_encoder import build_text_encoder
        from detic.modeling.utils import reset_cls_test

        if tuple(classes) == self._vocabulary:
            return
        if self._text_encoder is None:
            self._text_encoder = build_text_encoder(pretrain=True).eval()
        with torch.no_grad():
            emb = (
                self._text_encoder([f"a {c}" for c in classes])
                .detach()
                .permute(1, 0)
                .contiguous()
                .cpu()
            )
        reset_cls_test(self.predictor.model, emb, len(classes))
        self._vocabulary = tuple(classes)

    def detect(self, image: np.ndarray, classes: Sequence[str]) -> Detections:
        if not classes:
            raise ValueError('Detic needs class names: pass options.classes, e.g. ["mug", "bowl"]')
        self._set_vocabulary(classes)
        out = self.predictor(image[:, :, ::-1])["instances"].to("cpu")  # detectron2 expects BGR
        boxes = out.pred_boxes.tensor.numpy()
        return Detections(
            boxes, out.scores.numpy(), [classes[int(i)] for i in out.pred_classes.numpy()]
        )
