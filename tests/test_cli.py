"""The ``warpgrasp`` command end to end, through the installed entry point."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpgrasp.models.shape import procedural
from warpgrasp.models.shape.inference import FitConfig, ShapeFitter
from warpgrasp.models.shape.learning import sample_surface
from warpgrasp.models.zoo import load_model

pytestmark = pytest.mark.e2e

EXE = shutil.which("warpgrasp") or str(Path(sys.executable).with_name("warpgrasp"))


def run(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=timeout)


def test_fit_prints_the_object_json(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    mesh = procedural.generate("mug", procedural.HELD_OUT_SEED_START + 1)
    mesh.apply_translation([0.2, 0.1, 0.05])
    cloud = procedural.partial_view(mesh, 1500, rng, view_dir=[0.5, 0.5, -0.7])
    np.save(tmp_path / "cloud.npy", cloud)
    out = run("fit", str(tmp_path / "cloud.npy"), "--class", "mug", "--up", "0,0,1")
    assert out.returncode == 0, out.stderr
    obj = json.loads(out.stdout)
    assert obj["label"] == "mug" and obj["num_points"] == 1500
    m = np.asarray(obj["pose"]["matrix"])
    assert m.shape == (4, 4)
    np.testing.assert_allclose(m[:3, 3], obj["pose"]["position"])
    # the pose's origin is the mug's axis: near the true centre, in the cloud's frame
    assert np.linalg.norm(m[:3, 3] - [0.2, 0.1, 0.05]) < 0.01
    verts = np.asarray(obj["mesh"]["vertices"])
    assert verts.shape == (load_model("mug").num_vertices, 3)
    assert obj["fit"]["mode"] == "upright" and obj["fit"]["observed_chamfer_mm"] < 3.0
    q = np.asarray(obj["pose"]["quaternion_xyzw"])
    assert abs(np.linalg.norm(q) - 1) < 1e-6 and q[3] >= 0


def test_fit_accepts_a_model_file_path(tmp_path: Path) -> None:
    cloud = procedural.partial_view(
        procedural.generate("box", 10_000), 600, np.random.default_rng(1)
    )
    np.save(tmp_path / "c.npy", cloud)
    from warpgrasp.models.zoo import ZOO_DIR

    out = run(
        "fit",
        str(tmp_path / "c.npy"),
        "--class",
        str(ZOO_DIR / "box.npz"),
        "--json",
        str(tmp_path / "o.json"),
        "--mode",
        "so3",
    )
    assert out.returncode == 0, out.stderr
    assert json.loads((tmp_path / "o.json").read_text())["label"] == "box"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (lambda p: np.save(p, np.zeros((10, 2))), "expected an (N, 3)"),
        (lambda p: p.write_bytes(b"garbage"), "not a readable"),
        (lambda p: np.save(p, np.array(["a", "b", "c"]).reshape(1, 3)), "numeric"),
    ],
)
def test_fit_fails_clearly_on_a_malformed_cloud(tmp_path: Path, content, message: str) -> None:
    path = tmp_path / "bad.npy"
    content(path)
    out = run("fit", str(path), "--class", "mug")
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr


def test_fit_rejects_unknown_class_and_bad_up(tmp_path: Path) -> None:
    np.save(tmp_path / "c.npy", np.random.default_rng(0).normal(size=(100, 3)) * 0.03)
    out = run("fit", str(tmp_path / "c.npy"), "--class", "teapot")
    assert out.returncode == 2 and "no bundled shape model 'teapot'" in out.stderr
    out = run("fit", str(tmp_path / "c.npy"), "--class", "mug", "--up", "0,0")
    assert out.returncode == 2 and "--up" in out.stderr
    out = run("fit", str(tmp_path / "missing.npy"), "--class", "mug")
    assert out.returncode == 2 and "not found" in out.stderr


def test_learn_writes_a_model_that_fit_can_use(tmp_path: Path) -> None:
    mesh_dir = tmp_path / "cans"
    mesh_dir.mkdir()
    for s in range(4):
        procedural.generate("can", s).export(mesh_dir / f"{s}.stl")
    out = run(
        "learn",
        str(mesh_dir),
        "--class",
        "can",
        "--out",
        str(tmp_path / "can.npz"),
        "--components",
        "3",
        "--centre",
        "none",
        "--round",
    )
    assert out.returncode == 0, out.stderr
    assert "wrote" in out.stdout and (tmp_path / "can.npz").is_file()
    assert "warping canonical" in out.stderr  # the progress bar
    model = load_model(tmp_path / "can.npz")
    assert model.num_components == 3 and len(model.metadata["source_sha256"]) == 4
    # --round: a fit keeps the can's two horizontal scales equal
    assert model.metadata["round_section"]
    cloud = sample_surface(procedural.generate("can", 9), 800, seed=0) * [1.3, 0.8, 1.0]
    fit = ShapeFitter(model, FitConfig(mode="upright")).fit(cloud, up=np.array([0.0, 0.0, 1.0]))
    assert fit.scale[0] == fit.scale[1]
    out = run("learn", str(tmp_path / "empty"), "--class", "x", "--out", str(tmp_path / "x.npz"))
    assert out.returncode == 2 and "not found" in out.stderr


def test_models_lists_the_zoo() -> None:
    out = run("models", "--json")
    assert out.returncode == 0
    names = {r["name"] for r in json.loads(out.stdout)["shape_models"]}
    assert {"mug", "bowl", "box"} <= names
