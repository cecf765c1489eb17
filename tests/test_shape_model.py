"""The shape model file format: round trips, and every malformed file is rejected by name."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from warpgrasp.models.shape.model import ShapeModel, ShapeModelError, load_shape_model
from warpgrasp.models.zoo import available, load_model


def tiny_model(n: int = 30, v: int = 8, lat: int = 3) -> ShapeModel:
    rng = np.random.default_rng(0)
    comps = np.linalg.qr(rng.normal(size=(3 * n, lat)))[0].T
    return ShapeModel(
        canonical_points=rng.normal(size=(n, 3)) * 0.05,
        num_vertices=v,
        faces=np.array([[0, 1, 2], [2, 3, 4], [5, 6, 7]]),
        pca_mean=rng.normal(size=3 * n) * 1e-3,
        pca_components=comps,
        explained_variance=np.array([3.0, 2.0, 1.0]) * 1e-4,
        metadata={"category": "thing", "alpha": 0.01},
    )


def write_npz(path: Path, **arrays: np.ndarray) -> Path:
    np.savez(path, **arrays)
    return path


def arrays_of(m: ShapeModel) -> dict[str, np.ndarray]:
    return dict(
        canonical_points=m.canonical_points,
        num_vertices=np.array(m.num_vertices),
        mesh_faces=m.faces,
        pca_mean=m.pca_mean,
        pca_components=m.pca_components,
        explained_variance=m.explained_variance,
    )


def test_round_trip_keeps_arrays_and_metadata(tmp_path: Path) -> None:
    m = tiny_model()
    path = m.save(tmp_path / "thing.npz")
    back = load_shape_model(path)
    np.testing.assert_allclose(back.canonical_points, m.canonical_points, atol=1e-7)
    np.testing.assert_array_equal(back.faces, m.faces)
    np.testing.assert_allclose(back.pca_components, m.pca_components, atol=1e-7)
    assert back.num_vertices == 8 and back.num_components == 3
    assert back.metadata["category"] == "thing"
    assert back.metadata["units"] == "m" and back.metadata["format_version"] == 1
    latent = np.array([0.01, -0.02, 0.005])
    np.testing.assert_allclose(back.instance_points(latent), m.instance_points(latent), atol=1e-6)
    verts, faces = back.instance_mesh(latent)
    assert verts.shape == (8, 3) and faces.shape == (3, 3)
    assert not (tmp_path / "thing.npz.partial").exists()


def test_missing_file_and_not_a_zip(tmp_path: Path) -> None:
    with pytest.raises(ShapeModelError, match="not found"):
        load_shape_model(tmp_path / "nope.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"this is not a zip archive")
    with pytest.raises(ShapeModelError, match="not a readable"):
        load_shape_model(bad)


def test_truncated_file_is_rejected(tmp_path: Path) -> None:
    path = tiny_model().save(tmp_path / "m.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShapeModelError):
        load_shape_model(path)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.pop("pca_mean"), "missing arrays"),
        (
            lambda a: a.update(canonical_points=a["canonical_points"][:, :2]),
            "canonical_points must be",
        ),
        (lambda a: a.update(pca_mean=a["pca_mean"][:-3]), "pca_mean must be"),
        (lambda a: a.update(pca_components=a["pca_components"][:, :-1]), "pca_components must be"),
        (
            lambda a: a.update(explained_variance=a["explained_variance"][:2]),
            "explained_variance must be",
        ),
        (lambda a: a.update(mesh_faces=a["mesh_faces"] + 100), "index out of range"),
        (lambda a: a.update(mesh_faces=a["mesh_faces"].astype(np.float32)), "must be integer"),
        (lambda a: a.update(num_vertices=np.array(10_000)), "num_vertices"),
        (lambda a: a["canonical_points"].__setitem__((0, 0), np.nan), "NaN"),
        (lambda a: a.update(explained_variance=-a["explained_variance"]), "non-negative"),
        (lambda a: a.update(metadata=np.array("{not json")), "metadata is not valid JSON"),
        (lambda a: a.update(metadata=np.array(json.dumps({"format_version": 99}))), "newer"),
    ],
)
def test_malformed_models_are_rejected_with_a_reason(tmp_path: Path, change, message: str) -> None:
    arrays = arrays_of(tiny_model())
    arrays = {k: v.copy() for k, v in arrays.items()}
    change(arrays)
    path = write_npz(tmp_path / "m.npz", **arrays)
    with pytest.raises(ShapeModelError, match=message):
        load_shape_model(path)


def test_pickled_object_arrays_are_refused(tmp_path: Path) -> None:
    arrays = arrays_of(tiny_model())
    arrays["metadata"] = np.array([{"evil": object()}], dtype=object)
    path = tmp_path / "m.npz"
    np.savez(path, **arrays)
    with pytest.raises(ShapeModelError):
        load_shape_model(path)
    assert zipfile.is_zipfile(path)


def test_bundled_models_load_and_are_small() -> None:
    names = available()
    assert {"mug", "cup", "bowl", "bottle", "box", "plate"} <= set(names)
    for name in names:
        m = load_model(name)
        assert m.category == name and m.num_components == 8
        assert m.metadata["units"] == "m"
        ext = m.canonical_points.max(0) - m.canonical_points.min(0)
        assert 0.02 < ext.max() < 0.4, (name, ext)
        assert m.metadata["procedural_seeds"] == [0, 16]
    from warpgrasp.models.zoo import ZOO_DIR

    for p in ZOO_DIR.glob("*.npz"):
        assert p.stat().st_size < 2_000_000, p


def test_unknown_bundled_name_lists_the_choices() -> None:
    with pytest.raises(ShapeModelError, match=r"available: .*mug"):
        load_model("teapot")


@pytest.mark.shared_data
@pytest.mark.parametrize("name", ["mugs", "bowls", "bottles", "boxes"])
def test_paper_models_load(shared_data: Path, name: str) -> None:
    m = load_shape_model(shared_data / "paper_models" / f"{name}.npz")
    assert m.num_components == 8
    assert m.metadata["source"] == "paper"
    with np.load(shared_data / "paper_models" / f"{name}.npz") as raw:
        np.testing.assert_allclose(
            m.instance_mesh()[0] - m.pca_mean.reshape(-1, 3)[: m.num_vertices],
            raw["mesh_vertices"],
            atol=1e-6,
        )


def test_yaw_symmetry_is_measured_from_the_shapes() -> None:
    """Upright fits start once per distinct yaw, so the symmetry must be right: the bundled
    round categories (those whose demonstrations get rotated copies) map onto themselves at
    every yaw, a tray at a half turn, a mug's handle at none."""
    from warpgrasp.models.shape.model import yaw_symmetry
    from warpgrasp.models.zoo import available, load_model
    from warpgrasp.models.zoo.demos import SYMMETRIC

    orders = {name: yaw_symmetry(load_model(name)) for name in available()}
    assert {n for n, o in orders.items() if o == 0} == SYMMETRIC
    assert orders["mug"] == 1
    assert orders["open_box"] == 2
    # the bundled box's shape components break even the half turn: it keeps every yaw start
    assert orders["box"] == 1


@pytest.mark.shared_data
def test_the_papers_mug_model_is_not_taken_for_a_round_one(shared_data) -> None:
    """A handle is a few percent of a mug's points: the paper's mug model, rotated, has a mean
    distance of 1.3-1.5 point spacings, which a mean-based test took for round (and gave one
    yaw start: upright Chamfer 3.2 -> 5.1 mm in the shape-fit bench)."""
    from warpgrasp.models.shape.model import load_shape_model, yaw_symmetry

    model = load_shape_model(shared_data / "paper_models" / "mugs.npz")
    assert yaw_symmetry(model) == 1
