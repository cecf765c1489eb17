"""A fit held to the table its object is seen resting on (FitConfig.support_weight): the term's
gradient, what it does to a rendered box whose sides hide below its top, and which real
objects it applies to (those resting on the table, not those standing on or in others)."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from warpgrasp.models.shape import inference
from warpgrasp.models.shape.inference import FitConfig, ShapeFitter, fit_batch
from warpgrasp.models.zoo import load_model
from warpgrasp.pipelines.clouds import resting_on
from warpgrasp.pipelines.tabletop import SupportPlane


def test_the_support_terms_gradient_is_autograds() -> None:
    """The term adds weight · gap² per start (gap: the lowest model point's height over the
    floor, along the plane's normal), and its gradient with respect to the model points is
    autograd's; a cloud with no floor (NaN) gets neither."""
    gen = torch.Generator().manual_seed(0)
    s, m, k = 6, 80, 40
    x = 0.05 * torch.randn(s, m, 3, generator=gen)
    up = torch.nn.functional.normalize(torch.tensor([0.2, -0.9, 0.3]), dim=0)
    owner = torch.tensor([0, 0, 1, 1, 2, 2])
    floor = torch.tensor([-0.08, 0.01, float("nan")])  # cloud 2 is not seen resting
    st = SimpleNamespace(
        obs=0.05 * torch.randn(s, k, 3, generator=gen),
        owner=owner,
        params={"z": torch.zeros(s, 4)},
    )
    cfg = FitConfig()
    base, grad0 = inference._objective(x, st, cfg, None, None)
    held, grad1 = inference._objective(x, st, cfg, None, None, inference._Support(up, floor))

    xr = x.clone().requires_grad_(True)
    low = (xr @ up).amin(-1)
    f = floor[owner]
    has = torch.isfinite(f)
    term = has * cfg.support_weight * (low - torch.nan_to_num(f)).square()
    term.sum().backward()
    torch.testing.assert_close(held - base, term.detach())
    torch.testing.assert_close(grad1 - grad0, xr.grad)
    assert float((held - base)[:4].min()) > 0.0  # the floors it has pull
    assert float((grad1 - grad0)[4:].abs().max()) == 0.0  # no floor, no pull


def test_support_is_checked_against_the_clouds() -> None:
    fitter = ShapeFitter(load_model("can"))
    cloud = np.random.default_rng(0).normal(0.0, 0.03, (200, 3)) + np.array([0.0, 0.0, 0.6])
    cfg = FitConfig(mode="so3", starts=1, coarse_steps=2, fine_steps=1)
    with pytest.raises(ValueError, match="support has 2 entries for 1 clouds"):
        fit_batch([fitter], [cloud], None, cfg, support=[0.1, 0.2])
    with pytest.raises(ValueError, match="support needs the up direction"):
        fit_batch([fitter], [cloud], None, cfg, support=[0.1])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_box_seen_resting_on_the_table_is_fitted_standing_on_it(seed: int) -> None:
    """A rendered box (SYNTHETIC) seen from 55 degrees up: its far sides hide behind it and the
    near one shows only down to the segmenter's 6 mm, and its fit floated 12.5-14.1 mm over the
    table (measured, seeds 0-2) with its centre 9-13 mm off; held to the table, its lowest
    point is 2.4-4.3 mm over it and its centre 4-9 mm off."""
    from warpgrasp.pipelines.factory import build_pipeline, bundled_models
    from warpgrasp.settings import Settings
    from warpgrasp.synthetic import tabletop_scene

    pipe = build_pipeline(Settings(), bundled_models())
    scene = tabletop_scene(["box"], seed=seed, distance=0.7, elevation_deg=55.0)
    seen = pipe.perception(scene.frame)
    (obj,) = seen.objects
    assert obj.rests_on is not None  # its near side's foot is in view
    up, d = seen.plane.normal, seen.plane.offset
    held = pipe.shapes.shape_many([obj], up, d)[0]
    free = pipe.shapes.shape_many([replace(obj, rests_on=None)], up, d)[0]
    assert held.label == free.label == "box"
    lowest_mm = 1000.0 * seen.plane.height(held.fit.completed).min()
    assert abs(lowest_mm) < 9.0, lowest_mm
    assert 1000.0 * seen.plane.height(free.fit.completed).min() > 10.0  # what it fixes


@pytest.mark.shared_data
@pytest.mark.slow
def test_real_objects_standing_on_or_in_others_are_not_held_to_the_table(shared_data) -> None:
    """REAL frames: the shaker standing in the teal bowl (tabletop_02) and the eraser on the
    red container (tabletop_06) are not seen resting on the table (their lowest points 52-86
    mm over it, measured); the bowl and the container under them, and the mug and the white
    bowl beside them, are."""
    from warpgrasp.frames import RGBDFrame
    from warpgrasp.pipelines.perception import Perception

    ann = json.loads((shared_data / "annotations.json").read_text())
    on_others = {"pepper shaker in the bowl", "eraser on the red container"}
    on_table = {
        "teal bowl (with shaker inside)",
        "white bowl",
        "blue mug, handle visible",
        "red container under the eraser",
    }
    perception = Perception()
    seen_any = set()
    for name in ("tabletop_02", "tabletop_06"):
        seen = perception(RGBDFrame.load(shared_data / "frames" / name))
        for o in ann[name]:
            if o["what"] not in on_others | on_table:
                continue
            x, y = o["xy"]
            obj = next(c for c in seen.objects if c.mask[y, x])
            assert (obj.rests_on is not None) == (o["what"] in on_table), (name, o["what"])
            seen_any.add(o["what"])
    assert seen_any == on_others | on_table


def test_resting_is_read_from_the_points_near_the_plane() -> None:
    plane = SupportPlane(np.array([0.0, 0.0, 1.0]), -0.2, 1000)  # the table at z = 0.2
    rng = np.random.default_rng(0)
    cup = np.column_stack([rng.uniform(-0.04, 0.04, (500, 2)), rng.uniform(0.207, 0.3, 500)])
    assert resting_on(cup, plane)
    assert not resting_on(cup + np.array([0.0, 0.0, 0.05]), plane)  # on a 5 cm box
    few = cup[cup[:, 2] > 0.221]
    assert not resting_on(np.vstack([few, cup[cup[:, 2] <= 0.22][:5]]), plane)  # 5 stray points
