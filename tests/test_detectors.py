"""Detector backends: Detic's lazy import and its install hint, Grounding DINO end to end with a
tiny random model the test builds and saves, and backend selection by settings."""

from __future__ import annotations

import importlib.util
import inspect
from pathlib import Path

import numpy as np
import pytest

from warpgrasp.models.detectors.base import Detections, MissingBackendError
from warpgrasp.settings import Settings, SettingsError

HAS_DETECTRON2 = importlib.util.find_spec("detectron2") is not None
HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None


def test_importing_warpgrasp_does_not_need_detectron2() -> None:
    import warpgrasp.models.detectors.detic as detic  # the module imports without it

    assert "detectron2" in detic.INSTALL_HINT and "PYTHONPATH" in detic.INSTALL_HINT


@pytest.mark.skipif(HAS_DETECTRON2, reason="detectron2 is installed here")
def test_detic_without_detectron2_says_how_to_install(tmp_path: Path) -> None:
    from warpgrasp.models.detectors.detic import DeticDetector

    with pytest.raises(MissingBackendError, match=r"not on PyPI.*git clone"):
        DeticDetector(tmp_path / "cfg.yaml", tmp_path / "w.pth")


@pytest.mark.skipif(
    not HAS_DETECTRON2, reason="detectron2 is not installed (not on PyPI; see README 'Detic')"
)
def test_detic_imports_when_installed() -> None:
    from warpgrasp.models.detectors.detic import import_detectron2

    assert import_detectron2() is not None


def test_settings_select_and_validate_backends(tmp_path: Path) -> None:
    with pytest.raises(SettingsError, match="sam_checkpoint"):
        Settings.from_env({"WARPGRASP_SEGMENTER": "sam"})
    with pytest.raises(SettingsError, match="detic_config"):
        Settings.from_env({"WARPGRASP_DETECTOR": "detic"})
    with pytest.raises(SettingsError, match="path does not exist"):
        Settings.from_env(
            {
                "WARPGRASP_DETECTOR": "grounding-dino",
                "WARPGRASP_GROUNDING_DINO_DIR": str(tmp_path / "x"),
            }
        )
    with pytest.raises(SettingsError, match="detector"):
        Settings.from_env({"WARPGRASP_DETECTOR": "yolo"})
    with pytest.raises(SettingsError, match="workers"):
        Settings.from_env({"WARPGRASP_WORKERS": "0"})
    cfg = tmp_path / "c.json"
    cfg.write_text('{"queue_size": 9, "workers": 2}')
    s = Settings.from_env({"WARPGRASP_CONFIG": str(cfg), "WARPGRASP_WORKERS": "3"})
    assert s.queue_size == 9 and s.workers == 3  # the environment wins over the file
    cfg.write_text("{bad")
    with pytest.raises(SettingsError, match="not valid JSON"):
        Settings.from_env({"WARPGRASP_CONFIG": str(cfg)})
    assert Settings().resolved_device() in ("cpu", "cuda")


def test_detections_check_their_lengths() -> None:
    with pytest.raises(ValueError, match="disagree"):
        Detections(np.zeros((2, 4)), np.zeros(2), ["a"])


@pytest.fixture(scope="module")
def tiny_grounding_dino(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not HAS_TRANSFORMERS:
        pytest.skip("transformers is not installed (pip install 'warpgrasp[hf]')")
    import torch
    from transformers import (
        BertConfig,
        BertTokenizerFast,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        SwinConfig,
    )

    folder = tmp_path_factory.mktemp("gdino")
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "mug", "bowl", "box", "a", "cup"]
    (folder / "vocab.txt").write_text("\n".join(words) + "\n")
    # transformers 5 takes the vocabulary itself and ignores vocab_file (every word became
    # [UNK]); 4.x takes the file
    if "vocab" in inspect.signature(BertTokenizerFast.__init__).parameters:
        tokenizer = BertTokenizerFast(vocab={w: i for i, w in enumerate(words)})
    else:
        tokenizer = BertTokenizerFast(vocab_file=str(folder / "vocab.txt"))
    assert tokenizer.tokenize("mug. bowl.") == ["mug", ".", "bowl", "."]
    image_processor = GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 96})
    GroundingDinoProcessor(image_processor=image_processor, tokenizer=tokenizer).save_pretrained(
        folder
    )
    config = GroundingDinoConfig(
        backbone_config=SwinConfig(
            embed_dim=16,
            depths=[1, 1, 1, 1],
            num_heads=[1, 1, 1, 1],
            window_size=2,
            out_features=["stage2", "stage3", "stage4"],
        ),
        text_config=BertConfig(
            vocab_size=len(words),
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            max_position_embeddings=64,
        ),
        d_model=32,
        encoder_layers=1,
        decoder_layers=2,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        num_queries=12,
        max_text_len=32,
        encoder_n_points=1,
        decoder_n_points=1,
        use_timm_backbone=False,
    )
    torch.manual_seed(0)
    GroundingDinoForObjectDetection(config).save_pretrained(folder)
    return folder


@pytest.mark.slow
def test_grounding_dino_end_to_end_with_tiny_weights(tiny_grounding_dino: Path) -> None:
    from warpgrasp.models.detectors.grounding_dino import GroundingDinoDetector

    det = GroundingDinoDetector(tiny_grounding_dino, box_threshold=0.0, text_threshold=0.0)
    image = np.random.default_rng(0).integers(0, 255, (60, 80, 3), dtype=np.uint8)
    out = det.detect(image, ["mug", "bowl"])
    assert len(out) > 0
    assert out.boxes.shape == (len(out), 4)
    assert (out.boxes[:, [0, 2]] <= 80).all() and (out.boxes[:, [1, 3]] <= 60).all()
    # every phrase the model picked out of the prompt comes back as a requested class
    assert set(out.labels) <= {"mug", "bowl"}
    assert ((out.scores >= 0) & (out.scores <= 1)).all()
    with pytest.raises(ValueError, match="class names"):
        det.detect(image, [])


@pytest.mark.slow
def test_grounding_dino_pipeline_through_settings(tiny_grounding_dino: Path) -> None:
    from warpgrasp.models.zoo import load_model
    from warpgrasp.pipelines.factory import build_pipeline
    from warpgrasp.results import PredictOptions
    from warpgrasp.synthetic import tabletop_scene

    settings = Settings(detector="grounding-dino", grounding_dino_dir=tiny_grounding_dino)
    pipe = build_pipeline(settings, {"mug": load_model("mug")})
    scene = tabletop_scene(["mug"], seed=2)
    res = pipe.predict(scene.frame, PredictOptions(classes=["mug"], max_objects=2))
    assert "detect_ms" in res.timings_ms  # the detector ran; random weights may find nothing usable


def test_grounding_dino_phrases_map_to_the_requested_classes() -> None:
    from warpgrasp.models.detectors.grounding_dino import _match

    classes = ["mug", "Teal Bowl"]
    assert _match(" MUG ", classes) == "mug"  # exact, any case
    assert _match("teal bowl", classes) == "Teal Bowl"
    assert _match("a mug", classes) == "mug"  # the phrase holds the class
    assert _match("bowl", classes) == "Teal Bowl"  # the class holds the phrase
    assert _match("plate", classes) == "plate"  # neither: the phrase itself
    assert _match("  ", classes) == "mug"
