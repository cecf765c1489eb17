"""SAM end to end with tiny random weights that the test builds, saves and loads through the
same loader users get (no download)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from warpgrasp.models.segmenters.sam import (
    SamArchitecture,
    SamCheckpointError,
    SamSegmenter,
    build_sam,
    infer_architecture,
    load_sam,
)

TINY = SamArchitecture(
    embed_dim=32,
    depth=2,
    num_heads=2,
    patch_size=16,
    img_size=128,
    window_size=4,
    global_attn_indexes=(1,),
    mlp_ratio=2.0,
    prompt_dim=32,
    mask_in_chans=8,
    decoder_depth=1,
    decoder_mlp_dim=64,
    iou_hidden_dim=32,
)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("sam") / "sam_tiny.pth"
    torch.save(build_sam(TINY).state_dict(), path)
    return path


@pytest.mark.slow
def test_architecture_is_read_back_from_the_checkpoint(tiny_checkpoint: Path) -> None:
    state = torch.load(tiny_checkpoint, weights_only=True)
    assert infer_architecture(state) == TINY
    assert TINY.model_type == "custom"


def test_segment_boxes_end_to_end(tiny_checkpoint: Path) -> None:
    seg = SamSegmenter(tiny_checkpoint)
    image = np.random.default_rng(0).integers(0, 255, (96, 160, 3), dtype=np.uint8)
    boxes = np.array([[10, 10, 60, 50], [80, 20, 150, 90]])
    masks, scores = seg.segment(image, boxes)
    assert masks.shape == (2, 96, 160) and masks.dtype == bool
    assert scores.shape == (2,) and np.isfinite(scores).all()
    empty, s = seg.segment(image, np.zeros((0, 4)))
    assert empty.shape == (0, 96, 160) and s.shape == (0,)


def test_bad_checkpoints_are_named(tmp_path: Path, tiny_checkpoint: Path) -> None:
    with pytest.raises(SamCheckpointError, match="not found"):
        load_sam(tmp_path / "missing.pth")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(SamCheckpointError, match="not a readable"):
        load_sam(junk)
    other = tmp_path / "other.pth"
    torch.save({"weight": torch.zeros(3)}, other)
    with pytest.raises(SamCheckpointError, match="not a Segment Anything"):
        load_sam(other)
    with pytest.raises(SamCheckpointError, match="model_type is vit_h"):
        load_sam(tiny_checkpoint, model_type="vit_h")


def test_pickled_code_in_a_checkpoint_is_refused(tmp_path: Path) -> None:
    evil = tmp_path / "evil.pth"
    torch.save({"x": Path("/etc/passwd")}, evil)  # an arbitrary object, not tensors
    with pytest.raises(SamCheckpointError, match="not a readable"):
        load_sam(evil)


def test_without_segment_anything_the_sam_backend_says_how_to_install_it(
    monkeypatch, tmp_path: Path
) -> None:
    """segment-anything is an extra: asking for SAM without it names the extra, at start-up
    (check_backends) and when the segmenter is built; the default pipeline never needs it."""
    from warpgrasp.models.detectors.base import MissingBackendError
    from warpgrasp.models.segmenters.sam import SamSegmenter
    from warpgrasp.pipelines.factory import check_backends
    from warpgrasp.settings import Settings

    for name in ("segment_anything", "segment_anything.modeling"):
        monkeypatch.setitem(__import__("sys").modules, name, None)  # import fails
    ckpt = tmp_path / "sam.pth"
    ckpt.write_bytes(b"")
    with pytest.raises(MissingBackendError, match=r"pip install 'warpgrasp\[sam\]'"):
        check_backends(Settings(segmenter="sam", sam_checkpoint=ckpt))
    with pytest.raises(MissingBackendError, match=r"warpgrasp\[sam\]"):
        SamSegmenter(ckpt)
    check_backends(Settings())  # the embedded default: nothing to import
