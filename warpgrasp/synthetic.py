"""Synthetic RGB-D tabletop scenes with ground truth (masks, poses, meshes), for tests and
benchmarks: procedural objects standing on a table, seen by a D435-like pinhole camera.

Rendering is a z-buffer over dense surface samples (splatting), fast enough on a CPU for
640x480; the table is exact. Optional depth quantisation, noise that grows with distance, and
missing readings at depth edges, as a stereo camera gives them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from .frames import CameraIntrinsics, RGBDFrame
from .models.shape import procedural
from .models.shape.rotations import axis_angle

D435_640 = CameraIntrinsics(640, 480, 615.0, 615.0, 320.0, 240.0, 0.001)
D435_1280 = CameraIntrinsics(1280, 720, 922.5, 922.5, 640.0, 360.0, 0.001)


@dataclass
class SceneObject:
    category: str
    mesh: trimesh.Trimesh  # in the world (table) frame, z up, standing on z = 0
    pose: np.ndarray  # (4, 4) canonical -> world


@dataclass
class Scene:
    frame: RGBDFrame
    objects: list[SceneObject]
    masks: np.ndarray  # (H, W) int32: -1 table/background, k = object k
    camera_pose: np.ndarray  # (4, 4) camera -> world (OpenCV optical camera)


def look_at(
    eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])
) -> np.ndarray:
    """Camera -> world pose of an OpenCV camera (z forward, y down) at eye looking at target."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, y, z])
    pose[:3, 3] = eye
    return pose


LIGHT = np.array([0.3, -0.4, 0.87])  # the shading's light direction (world frame)

OTHER_SHAPES = ("ball", "capsule", "wedge")  # not bundled categories: the unknown-object path


def make_object(name: str, seed: int) -> trimesh.Trimesh:
    """A mesh (metres, z up, resting on z = 0 in a stable pose) of a bundled category, or of
    one of OTHER_SHAPES: a ball, a capsule lying on its side, a triangular prism on a face."""
    if name not in OTHER_SHAPES:
        return procedural.generate(name, seed)
    rng = np.random.default_rng(seed)
    if name == "ball":
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=rng.uniform(0.025, 0.04))
    elif name == "capsule":
        mesh = trimesh.creation.capsule(
            height=rng.uniform(0.05, 0.1), radius=rng.uniform(0.015, 0.025)
        )
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    else:
        w, h, length = rng.uniform(0.04, 0.07), rng.uniform(0.03, 0.06), rng.uniform(0.06, 0.12)
        section = np.array([[-w / 2, 0.0], [w / 2, 0.0], [0.0, h]])
        mesh = trimesh.creation.extrude_triangulation(section, np.array([[0, 1, 2]]), length)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        mesh.fix_normals()
    centre = mesh.bounds.mean(0)
    mesh.apply_translation([-centre[0], -centre[1], -mesh.bounds[0, 2]])
    return mesh


def place_objects(
    categories: list[str],
    rng: np.random.Generator,
    seed_base: int = procedural.HELD_OUT_SEED_START,
    spacing: float = 0.04,
    area: float = 0.5,
    make: Callable[[str, int], trimesh.Trimesh] = make_object,
) -> list[SceneObject]:
    """Objects in their resting pose at random yaws on the table, not touching (rejection
    sampling). ``make``: a name and a seed -> a mesh resting on z = 0 (default: a bundled
    category's generator or one of OTHER_SHAPES)."""
    placed: list[SceneObject] = []
    footprints: list[tuple[np.ndarray, float]] = []
    for i, cat in enumerate(categories):
        mesh = make(cat, seed_base + int(rng.integers(0, 10_000)))
        radius = float(np.linalg.norm(mesh.extents[:2]) / 2)
        for _ in range(200):
            xy = rng.uniform(-area / 2, area / 2, size=2)
            if all(np.linalg.norm(xy - c) > radius + r + spacing for c, r in footprints):
                break
        else:
            raise RuntimeError(f"could not place object {i} ({cat}) without overlap")
        pose = np.eye(4)
        pose[:3, :3] = axis_angle([0, 0, 1], rng.uniform(0, 2 * np.pi))
        pose[:3, 3] = [xy[0], xy[1], -mesh.bounds[0, 2]]
        world = mesh.copy()
        world.apply_transform(pose)
        placed.append(SceneObject(cat, world, pose))
        footprints.append((xy, radius))
    return placed


def render(
    objects: list[SceneObject],
    camera: CameraIntrinsics,
    camera_pose: np.ndarray,
    rng: np.random.Generator,
    noise: bool = True,
    table_size: float = 1.2,
    method: str = "splat",
) -> Scene:
    """Render depth, color and ground-truth masks of objects on a table (z = 0). ``method``:
    ``"splat"`` (a z-buffer of dense surface samples, about 1 s at 640x480) or ``"raycast"``
    (open3d's RaycastingScene, exact and about 20x faster); the same shading and sensor model
    follow either."""
    if method not in ("splat", "raycast"):
        raise ValueError(f"method: {method!r} is not splat or raycast")
    h, w = camera.height, camera.width
    world_to_cam = np.linalg.inv(camera_pose)
    # table: intersect each pixel's ray with z = 0
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack(
        [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], -1
    )  # (H, W, 3)
    rays_w = rays @ camera_pose[:3, :3].T
    origin = camera_pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -origin[2] / rays_w[..., 2]
    hit = origin + rays_w * t[..., None]
    on_table = (
        (t > 0) & (np.abs(hit[..., 0]) < table_size / 2) & (np.abs(hit[..., 1]) < table_size / 2)
    )
    depth = np.where(on_table, t, np.inf)  # z in the camera frame equals t (rays have z = 1)
    labels = np.full((h, w), -1, dtype=np.int32)
    colors = np.zeros((h, w, 3))
    wood = 0.55 + 0.05 * np.sin(hit[..., 0] * 60.0)[..., None]
    colors[:] = np.array([0.8, 0.62, 0.45]) * np.where(on_table[..., None], wood, 0.3)
    palette = rng.uniform(0.15, 0.95, size=(len(objects), 3))
    if method == "raycast" and objects:
        _raycast(objects, rays_w, origin, palette, depth, labels, colors)
    for k, obj in enumerate(objects if method == "splat" else []):
        # splat surface samples at most half a pixel apart where the object is nearest, or
        # the table shows through the gaps (holes in the depth and the masks)
        near_z = max(
            0.05,
            float((obj.mesh.vertices @ world_to_cam[:3, :3].T)[:, 2].min() + world_to_cam[2, 3]),
        )
        spacing = 0.5 * near_z / max(camera.fx, camera.fy)
        n = int(np.clip(obj.mesh.area / spacing**2, 40_000, 4_000_000))
        pts, face_idx = trimesh.sample.sample_surface(obj.mesh, n, seed=int(rng.integers(2**31)))
        shade = 0.55 + 0.45 * np.abs(obj.mesh.face_normals[face_idx] @ LIGHT)
        cam = pts @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        z = cam[:, 2]
        ok = z > 0.05
        px = np.floor(cam[ok, 0] / z[ok] * camera.fx + camera.cx).astype(int)
        py = np.floor(cam[ok, 1] / z[ok] * camera.fy + camera.cy).astype(int)
        inside = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        flat = py[inside] * w + px[inside]
        zz = z[ok][inside]
        order = np.argsort(-zz)  # far first, near overwrite
        flat, zz = flat[order], zz[order]
        cur = depth.ravel()
        closer = zz < cur[flat]
        flat, zz = flat[closer], zz[closer]
        cur[flat] = zz
        labels.ravel()[flat] = k
        colors.reshape(-1, 3)[flat] = palette[k] * shade[ok][inside][order][closer][:, None]
    # drop object pixels that a later (nearer) object or the table covered
    depth = depth.reshape(h, w)
    valid = np.isfinite(depth)
    if noise:
        sigma = 0.0008 + 0.0015 * np.where(valid, depth, 0) ** 2
        depth = depth + rng.normal(size=depth.shape) * sigma
        gy, gx = np.gradient(np.where(valid, depth, 0.0))
        edge = np.hypot(gx, gy) > 0.02
        valid &= ~(edge & (rng.random(edge.shape) < 0.7))
    depth_units = (
        np.where(valid, np.round(depth / camera.depth_scale), 0).clip(0, 65535).astype(np.uint16)
    )
    labels[~valid] = -1
    color = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
    cam = CameraIntrinsics(
        camera.width,
        camera.height,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        camera.depth_scale,
        extrinsics=camera_pose,
    )
    return Scene(
        RGBDFrame(color, depth_units, cam, frame_id="synthetic"), objects, labels, camera_pose
    )


def _raycast(
    objects: list[SceneObject],
    rays_w: np.ndarray,
    origin: np.ndarray,
    palette: np.ndarray,
    depth: np.ndarray,
    labels: np.ndarray,
    colors: np.ndarray,
) -> None:
    """Cast every pixel's ray (``rays_w``: (H, W, 3) world directions with camera-frame z = 1,
    so the hit distance is the depth) at the objects; where one is nearer than ``depth``
    (H, W; the table or inf), write its depth, label and shaded colour in place."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    ids = {}
    for k, obj in enumerate(objects):
        vertices = o3d.core.Tensor.from_numpy(
            np.ascontiguousarray(obj.mesh.vertices, dtype=np.float32)
        )
        faces = o3d.core.Tensor.from_numpy(np.ascontiguousarray(obj.mesh.faces, dtype=np.uint32))
        ids[scene.add_triangles(vertices, faces)] = k
    h, w = depth.shape
    rays = np.concatenate([np.broadcast_to(origin, (h, w, 3)), rays_w], -1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    t = hit["t_hit"].numpy()
    geometry = hit["geometry_ids"].numpy().astype(np.int64)
    face = hit["primitive_ids"].numpy().astype(np.int64)
    nearer = np.isfinite(t) & (t < depth)
    depth[nearer] = t[nearer]
    for gid, k in ids.items():
        sel = nearer & (geometry == gid)
        shade = 0.55 + 0.45 * np.abs(objects[k].mesh.face_normals[face[sel]] @ LIGHT)
        labels[sel] = k
        colors[sel] = palette[k] * shade[:, None]


def tabletop_scene(
    categories: list[str],
    seed: int = 0,
    camera: CameraIntrinsics = D435_640,
    distance: float = 0.75,
    elevation_deg: float = 55.0,
    noise: bool = True,
) -> Scene:
    """A ready-made scene: the objects on a table, a camera ``distance`` away looking down."""
    rng = np.random.default_rng(seed)
    objects = place_objects(categories, rng)
    pose = orbit_camera(np.zeros(2), distance, elevation_deg, rng.uniform(0, 2 * np.pi))
    return render(objects, camera, pose, rng, noise=noise)


def orbit_camera(
    centre_xy: np.ndarray, distance: float, elevation_deg: float, azimuth: float
) -> np.ndarray:
    """Camera -> world pose of a camera ``distance`` from the table point ``centre_xy``, at
    ``elevation_deg`` above the table and ``azimuth`` around it, looking 3 cm above the point."""
    el = np.radians(elevation_deg)
    offset = np.array([np.cos(el) * np.cos(azimuth), np.cos(el) * np.sin(azimuth), np.sin(el)])
    base = np.array([centre_xy[0], centre_xy[1], 0.0])
    return look_at(base + distance * offset, base + np.array([0.0, 0.0, 0.03]))


LIES_DOWN = ("bottle", "can", "box")  # shapes that also lie on their side in clutter


def _footprint(mesh: trimesh.Trimesh) -> np.ndarray:
    """The mesh's vertices projected on the table (V, 2), a few hundred of them."""
    v = mesh.vertices[:, :2]
    return v[:: max(1, len(v) // 400)]


def clutter_scene(
    categories: list[str],
    seed: int = 0,
    camera: CameraIntrinsics = D435_640,
    distance: float = 0.8,
    elevation_deg: float = 55.0,
    max_gap_m: float = 0.01,
    p_lying: float = 0.35,
    p_stacked: float = 0.3,
    noise: bool = True,
    method: str = "raycast",
) -> Scene:
    """Cluttered objects with ground truth: each placed 0 to ``max_gap_m`` from one already
    on the table (touching, or nearly), some lying on their side, and a small one now and then
    standing on top of a box. Same shading and noise model as :func:`tabletop_scene`, ray cast
    by default (clutter at scale needs the faster renderer)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    placed: list[SceneObject] = []
    for cat in categories:
        mesh = make_object(cat, procedural.HELD_OUT_SEED_START + int(rng.integers(0, 10_000)))
        base = np.eye(4)
        if cat in LIES_DOWN and rng.random() < p_lying:
            base[:3, :3] = axis_angle([1, 0, 0], np.pi / 2)
        yaw = np.eye(4)
        yaw[:3, :3] = axis_angle([0, 0, 1], rng.uniform(0, 2 * np.pi))
        oriented = mesh.copy()
        oriented.apply_transform(yaw @ base)
        lift = -oriented.bounds[0, 2]
        boxes = [o for o in placed if o.category == "box" and o.mesh.extents[2] < 0.12]
        stack = (
            boxes
            and cat in ("can", "cup", "mug", "bottle")
            and rng.random() < p_stacked
            and not any(o.mesh.bounds[0, 2] > 0.01 for o in placed if o is boxes[-1])
        )
        pose = None
        if stack:
            support = boxes[int(rng.integers(len(boxes)))]
            centre = support.mesh.bounds.mean(0)[:2]
            pose = yaw @ base
            pose[:3, 3] = [centre[0], centre[1], lift + support.mesh.bounds[1, 2]]
        else:
            own = _footprint(oriented)
            others = [_footprint(o.mesh) for o in placed if o.mesh.bounds[0, 2] < 0.01]
            gap = rng.uniform(0.0, max_gap_m)
            xy: np.ndarray | None = None
            for _ in range(50):
                if not others:
                    xy = rng.uniform(-0.05, 0.05, 2)
                else:
                    anchor = others[int(rng.integers(len(others)))].mean(0)
                    direction = axis_angle([0, 0, 1], rng.uniform(0, 2 * np.pi))[:2, 0]
                    # slide out from the anchor until the footprints are ``gap`` apart
                    tree = cKDTree(np.vstack(others))
                    xy = None
                    for r in np.arange(0.0, 0.4, 0.002):
                        d = tree.query(own + anchor + r * direction)[0].min()
                        if d >= gap:
                            xy = anchor + r * direction
                            break
                    if xy is None:
                        continue
                assert xy is not None
                placed_pose = yaw @ base
                placed_pose[:3, 3] = [xy[0], xy[1], lift]
                pose = placed_pose
                break
        if pose is None:
            continue
        world = mesh.copy()
        world.apply_transform(pose)
        placed.append(SceneObject(cat, world, pose))
    centre = np.mean([o.mesh.bounds.mean(0) for o in placed], axis=0) if placed else np.zeros(3)
    pose = orbit_camera(centre[:2], distance, elevation_deg, rng.uniform(0, 2 * np.pi))
    return render(placed, camera, pose, rng, noise=noise, method=method)
