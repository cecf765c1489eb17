"""Settings: which pipeline runs (detector, segmenter, weights, device) and service limits.

Read from ``WARPGRASP_*`` environment variables and, optionally, a JSON file named by
``WARPGRASP_CONFIG`` (environment wins). Validated once at start-up, with errors that name the
setting.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class SettingsError(ValueError):
    """A setting is missing or wrong; the message names it."""


class Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    detector: Literal["none", "detic", "grounding-dino"] = "none"
    segmenter: Literal["none", "sam"] = "none"
    # the weight-free segmenter used when no detector is set: "tabletop" (DBSCAN above the
    # table) or "clutter" (boundary cues, for objects that touch, stack and hide each other)
    geometric_segmenter: Literal["tabletop", "clutter"] = "clutter"
    device: Literal["auto", "cpu", "cuda"] = "auto"
    sam_checkpoint: Path | None = None
    sam_model_type: Literal["vit_h", "vit_l", "vit_b"] = "vit_h"
    detic_config: Path | None = None
    detic_checkpoint: Path | None = None
    grounding_dino_dir: Path | None = None
    api_key: str | None = Field(default=None, repr=False)
    max_upload_mb: float = Field(default=32.0, gt=0)
    workers: int = Field(default=1, ge=1, le=64)
    queue_size: int = Field(default=4, ge=0, le=1024)
    deadline_s: float = Field(default=60.0, gt=0)
    demonstrations_dir: Path = Path("~/.local/share/warpgrasp/demonstrations")
    # a bundled gripper (robotiq_2f85, franka_hand) or a .json/.yaml description file
    gripper: str = "robotiq_2f85"

    @field_validator("sam_checkpoint", "detic_config", "detic_checkpoint", "grounding_dino_dir")
    @classmethod
    def _exists(cls, v: Path | None) -> Path | None:
        if v is not None and not Path(v).exists():
            raise ValueError(f"path does not exist: {v}")
        return v

    @field_validator("gripper")
    @classmethod
    def _gripper(cls, v: str) -> str:
        from .models.grasping.gripper import load_gripper

        load_gripper(v)  # raises ValueError naming the problem
        return v

    @model_validator(mode="after")
    def _backends_have_weights(self) -> Settings:
        if self.segmenter == "sam" and self.sam_checkpoint is None:
            raise ValueError("segmenter=sam needs sam_checkpoint (WARPGRASP_SAM_CHECKPOINT)")
        if self.detector == "detic" and (
            self.detic_config is None or self.detic_checkpoint is None
        ):
            raise ValueError("detector=detic needs detic_config and detic_checkpoint")
        if self.detector == "grounding-dino" and self.grounding_dino_dir is None:
            raise ValueError(
                "detector=grounding-dino needs grounding_dino_dir (a local Hugging Face folder)"
            )
        return self

    def resolved_device(self) -> str:
        """``cuda`` when asked for or when auto and a GPU is present; ``cpu`` otherwise."""
        if self.device != "auto":
            if self.device == "cuda":
                import torch

                if not torch.cuda.is_available():
                    raise SettingsError("device=cuda but torch sees no CUDA device")
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    @classmethod
    def from_env(cls, environ: dict[str, str] | None = None) -> Settings:
        env = dict(os.environ if environ is None else environ)
        values: dict[str, object] = {}
        config_path = env.get("WARPGRASP_CONFIG")
        if config_path:
            try:
                values.update(json.loads(Path(config_path).read_text()))
            except FileNotFoundError:
                raise SettingsError(f"WARPGRASP_CONFIG: file not found: {config_path}") from None
            except json.JSONDecodeError as exc:
                raise SettingsError(
                    f"WARPGRASP_CONFIG: {config_path} is not valid JSON ({exc})"
                ) from None
        for name in cls.model_fields:
            key = f"WARPGRASP_{name.upper()}"
            if env.get(key, "") != "":
                values[name] = env[key]
        try:
            return cls(**values)  # type: ignore[arg-type]
        except ValidationError as exc:
            parts = []
            for err in exc.errors():
                loc = ".".join(str(x) for x in err["loc"]) or "settings"
                parts.append(
                    f"{loc} (WARPGRASP_{loc.upper()}): {err['msg']}" if err["loc"] else err["msg"]
                )
            raise SettingsError("invalid settings: " + "; ".join(parts)) from None
