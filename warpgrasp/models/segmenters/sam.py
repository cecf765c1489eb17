"""Segment Anything, prompted by boxes: one image embedding per frame, one mask per box (the
one SAM rates best), through segment-anything's own ``SamPredictor``.

The checkpoint is read with ``torch.load(weights_only=True)`` (no pickled code) and the network
is built from the shapes in the checkpoint, so the same loader takes the released vit_h / vit_l /
vit_b weights and any smaller SAM built from segment-anything's modelling classes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch

# the released checkpoints: (embed_dim, depth) -> model type
_RELEASED = {(1280, 32): "vit_h", (1024, 24): "vit_l", (768, 12): "vit_b"}


class SamCheckpointError(ValueError):
    """The checkpoint is missing, unreadable or not a SAM state dict."""


@dataclass(frozen=True)
class SamArchitecture:
    embed_dim: int
    depth: int
    num_heads: int
    patch_size: int
    img_size: int
    window_size: int
    global_attn_indexes: tuple[int, ...]
    mlp_ratio: float
    prompt_dim: int
    mask_in_chans: int
    decoder_depth: int
    decoder_mlp_dim: int
    iou_hidden_dim: int

    @property
    def model_type(self) -> str:
        return _RELEASED.get((self.embed_dim, self.depth), "custom")


def infer_architecture(state: dict[str, torch.Tensor]) -> SamArchitecture:
    """Read the network's dimensions from a SAM state dict."""
    try:
        proj = state["image_encoder.patch_embed.proj.weight"]  # (embed, 3, p, p)
        embed_dim, patch = int(proj.shape[0]), int(proj.shape[2])
        grid = int(state["image_encoder.pos_embed"].shape[1])
        blocks = sorted(
            {
                int(m.group(1))
                for k in state
                if (m := re.match(r"image_encoder\.blocks\.(\d+)\.", k))
            }
        )
        head_dim = int(state["image_encoder.blocks.0.attn.rel_pos_h"].shape[1])
        sizes = [
            (int(state[f"image_encoder.blocks.{i}.attn.rel_pos_h"].shape[0]) + 1) // 2
            for i in blocks
        ]
        window = min(sizes)
        global_idx = tuple(
            i for i, s in zip(blocks, sizes, strict=True) if s == grid and s != window
        )
        dec_layers = {
            int(m.group(1))
            for k in state
            if (m := re.match(r"mask_decoder\.transformer\.layers\.(\d+)\.", k))
        }
        return SamArchitecture(
            embed_dim=embed_dim,
            depth=len(blocks),
            num_heads=embed_dim // head_dim,
            patch_size=patch,
            img_size=grid * patch,
            window_size=window,
            global_attn_indexes=global_idx,
            mlp_ratio=int(state["image_encoder.blocks.0.mlp.lin1.weight"].shape[0]) / embed_dim,
            prompt_dim=int(state["image_encoder.neck.0.weight"].shape[0]),
            mask_in_chans=int(state["prompt_encoder.mask_downscaling.3.weight"].shape[0]),
            decoder_depth=len(dec_layers),
            decoder_mlp_dim=int(
                state["mask_decoder.transformer.layers.0.mlp.lin1.weight"].shape[0]
            ),
            iou_hidden_dim=int(state["mask_decoder.iou_prediction_head.layers.0.weight"].shape[0]),
        )
    except (KeyError, IndexError) as exc:
        raise SamCheckpointError(f"not a Segment Anything state dict (missing {exc})") from None


INSTALL_HINT = (
    "the SAM segmenter needs segment-anything and torchvision: pip install 'warpgrasp[sam]' "
    "(with the torchvision build that matches your torch)"
)


def import_segment_anything():  # type: ignore[no-untyped-def]
    """segment-anything, imported only when SAM is asked for; a clear error when it is absent
    (it is an extra: the embedded default does not need it)."""
    try:
        import segment_anything
        import segment_anything.modeling
    except ImportError as exc:
        from ..detectors.base import MissingBackendError

        raise MissingBackendError(f"{INSTALL_HINT} ({exc})") from None
    return segment_anything


def build_sam(arch: SamArchitecture) -> torch.nn.Module:
    """An untrained SAM of the given dimensions, from segment-anything's modelling classes."""
    m = import_segment_anything().modeling

    emb = arch.img_size // arch.patch_size
    return m.Sam(
        image_encoder=m.ImageEncoderViT(
            depth=arch.depth,
            embed_dim=arch.embed_dim,
            img_size=arch.img_size,
            mlp_ratio=arch.mlp_ratio,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6),
            num_heads=arch.num_heads,
            patch_size=arch.patch_size,
            qkv_bias=True,
            use_rel_pos=True,
            global_attn_indexes=arch.global_attn_indexes,
            window_size=arch.window_size,
            out_chans=arch.prompt_dim,
        ),
        prompt_encoder=m.PromptEncoder(
            embed_dim=arch.prompt_dim,
            image_embedding_size=(emb, emb),
            input_image_size=(arch.img_size, arch.img_size),
            mask_in_chans=arch.mask_in_chans,
        ),
        mask_decoder=m.MaskDecoder(
            num_multimask_outputs=3,
            transformer=m.TwoWayTransformer(
                depth=arch.decoder_depth,
                embedding_dim=arch.prompt_dim,
                mlp_dim=arch.decoder_mlp_dim,
                num_heads=8,
            ),
            transformer_dim=arch.prompt_dim,
            iou_head_depth=3,
            iou_head_hidden_dim=arch.iou_hidden_dim,
        ),
        pixel_mean=[123.675, 116.28, 103.53],
        pixel_std=[58.395, 57.12, 57.375],
    )


def load_sam(
    checkpoint: str | Path, model_type: str | None = None, device: str = "cpu"
) -> torch.nn.Module:
    """A SAM network from a checkpoint file, in eval mode on ``device``. ``model_type`` (vit_h,
    vit_l, vit_b), when given, must match the checkpoint."""
    path = Path(checkpoint)
    if not path.is_file():
        raise SamCheckpointError(f"SAM checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a bad file
        raise SamCheckpointError(
            f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(state, dict):
        raise SamCheckpointError(f"{path}: expected a state dict, got {type(state).__name__}")
    arch = infer_architecture(state)
    if model_type is not None and arch.model_type != model_type:
        raise SamCheckpointError(
            f"{path}: the checkpoint is {arch.model_type} "
            f"(embed {arch.embed_dim}, depth {arch.depth}) but model_type is {model_type}"
        )
    sam = build_sam(arch)
    try:
        sam.load_state_dict(state)
    except RuntimeError as exc:
        raise SamCheckpointError(
            f"{path}: weights do not fit a SAM of the inferred shape ({exc})"
        ) from None
    return sam.to(device).eval()


class SamSegmenter:
    """Box-prompted masks. ``segment(image, boxes)`` -> masks (D, H, W) bool, scores (D,)."""

    name = "sam"

    def __init__(self, checkpoint: str | Path, model_type: str | None = None, device: str = "cpu"):
        sam = import_segment_anything()
        self.model = load_sam(checkpoint, model_type, device)
        self.predictor = sam.SamPredictor(self.model)
        self.device = device

    @torch.no_grad()
    def segment(self, image: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h, w = image.shape[:2]
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if len(boxes) == 0:
            return np.zeros((0, h, w), dtype=bool), np.zeros(0)
        self.predictor.set_image(image)  # the image embedding, once for all boxes of this frame
        tb = self.predictor.transform.apply_boxes_torch(
            torch.as_tensor(boxes, device=self.device), (h, w)
        )
        masks, iou, _ = self.predictor.predict_torch(
            point_coords=None, point_labels=None, boxes=tb.float(), multimask_output=True
        )
        best = iou.argmax(1)  # (D,)
        idx = torch.arange(len(best))
        out = masks[idx, best].cpu().numpy().astype(bool)
        self.predictor.reset_image()
        return out, iou[idx, best].cpu().numpy()
