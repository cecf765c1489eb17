"""Build the pipeline the settings ask for (detector, segmenter, device)."""

from __future__ import annotations

from typing import Any

from ..models.detectors.base import Detector
from ..settings import Settings
from .perception import Perception
from .predict import Pipeline


def check_backends(settings: Settings) -> None:
    """Import the libraries the configured backends need, before anything is loaded: a missing
    one is a MissingBackendError saying how to install it (at start-up, not in a traceback
    from the first request or from the service's loading)."""
    if settings.detector == "detic":
        from ..models.detectors.detic import import_detectron2

        import_detectron2()
    elif settings.detector == "grounding-dino":
        from ..models.detectors.grounding_dino import import_transformers

        import_transformers()
    if settings.segmenter == "sam":
        from ..models.segmenters.sam import import_segment_anything

        import_segment_anything()


def bundled_models() -> dict[str, Any]:
    """Every category model of the bundled zoo, by name."""
    from ..models.zoo import available, load_model

    return {name: load_model(name) for name in available()}


def load_pipeline(settings: Settings, device: str | None = None) -> tuple[dict[str, Any], Pipeline]:
    """The bundled models and the pipeline the settings ask for (on the settings' device
    unless ``device`` is given): what the service, ``predict`` and ``demo add`` run."""
    models = bundled_models()
    return models, build_pipeline(settings, models, device or settings.resolved_device())


def build_pipeline(
    settings: Settings, shape_models: dict[str, Any], device: str = "cpu"
) -> Pipeline:
    detector: Detector | None = None
    segmenter = None
    if settings.detector == "grounding-dino":
        from ..models.detectors.grounding_dino import GroundingDinoDetector

        assert settings.grounding_dino_dir is not None
        detector = GroundingDinoDetector(settings.grounding_dino_dir, device=device)
    elif settings.detector == "detic":
        from ..models.detectors.detic import DeticDetector

        assert settings.detic_config is not None and settings.detic_checkpoint is not None
        detector = DeticDetector(settings.detic_config, settings.detic_checkpoint, device=device)
    if settings.segmenter == "sam":
        from ..models.segmenters.sam import SamSegmenter

        assert settings.sam_checkpoint is not None
        segmenter = SamSegmenter(settings.sam_checkpoint, settings.sam_model_type, device=device)
    from ..models.grasping.gripper import load_gripper

    return Pipeline(
        shape_models,
        Perception(
            detector=detector,
            segmenter=segmenter,
            default_segmenter=settings.geometric_segmenter,
        ),
        gripper=load_gripper(settings.gripper),
    )
