"""Synthetic indoor scenes with procedural furniture, rendered as annotated RGB-D frames.

World frame: metres, +Y up, the floor at ``y = 0`` (``SceneConfig.floor_height``); a room is the box
``[-X/2, X/2] x [0, height] x [-Z/2, Z/2]`` with textured floor, walls and ceiling. Each object
stands on the floor: ``T_world_from_cad = (R_y(yaw), t, s)`` with a per-axis scale jitter ``s``, so
the bottom of its CAD box lands exactly on the floor; footprints (the scaled CAD box's x/z
rectangle after the yaw) never overlap (separating-axis test with a margin) and lie inside the
room, so objects never interpenetrate. Cameras are ScanNet-like (640x480, fx = fy = 577.87, principal
point at the centre), 1.2-1.7 m high, looking slightly down at the objects, which are 1-5 m away.

- :func:`make_scene` (seed, :class:`SceneConfig`) -> :class:`Scene` (room, objects, camera views);
- :func:`render_frame` (scene, renderer, view) -> :class:`~sufleca.data.dataset.Frame` with GT
  depth, instance map, verified NOCs (docs/method.md, Feature model), degraded inputs when asked;
- :func:`make_counterpart` (scene, seed): the same objects at the same poses over random
  backgrounds with new colours/textures, occasionally an object swapped for a similar instance of
  its category (docs/method.md, Feature model "synthetic counterparts");
- the whole ``sufleca data make`` job (splits, workers, files on disk) is :mod:`sufleca.data.make`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..config import ConfigBase
from ..errors import ConfigError, InputError
from ..geometry.transforms import compose, inverse, rotation_about_axis
from ..render.mesh import Mesh, load_mesh
from ..render.renderer import Renderer
from ..render.views import look_at
from ..types import Camera, Transform9D
from . import degrade as dg
from .appearance import hsv_rgb, pattern
from .dataset import CATEGORIES, Frame, ObjectAnnotation
from .noc import derive_noc_at, noc_from_points, verify_noc_values
from .procedural import SYM_NONE, SYM_UP_2, SYM_UP_4, make_object, mesh_id

# Procedural shape seeds per split (disjoint; "test" and "real-assets" use the held-out range).
SPLITS: dict[str, tuple[int, int]] = {
    "train": (0, 800_000),
    "val": (800_000, 900_000),
    "test": (900_000, 1_000_000),
    "real-assets": (900_000, 1_000_000),
}

# The Poly Haven models of the real-assets split (file -> category, symmetry; docs/formats.md). The
# stool is four-fold symmetric to within 2 cm (measured: 180 deg 5 mm, 90 deg 19 mm Hausdorff),
# the table two-fold (0.3 mm), the cabinet not at all.
REAL_ASSETS: dict[str, tuple[str, str]] = {
    "painted_wooden_cabinet_1k.gltf": ("cabinet", SYM_NONE),
    "painted_wooden_stool_1k.gltf": ("chair", SYM_UP_4),
    "wooden_table_02_1k.gltf": ("table", SYM_UP_2),
}


@dataclasses.dataclass(frozen=True)
class SceneConfig(ConfigBase):
    """Scene and camera sampling (all lengths in metres, angles in degrees).

    image_size (W, H) and focal (fx = fy): the camera, principal point at the image centre
    (ScanNet's colour camera resized to 640x480: 577.87).
    n_objects: (min, max) objects per scene. categories / category_weights: what to draw (uniform
    when weights are None). seed_range: [lo, hi) of procedural shape seeds (set per split).
    scale_jitter: per-axis scale drawn uniformly in [min, max]. textured_probability: chance an
    object gets a procedural texture instead of per-part colours.
    room_size: (min, max) floor side lengths; room_height: (min, max). floor_height: the floor's y.
    stage_half_size: objects are placed within this half-size around the stage centre.
    placement_margin: minimum gap between footprints; wall_margin: between footprints and walls.
    n_views: camera views per scene. camera_height, camera_distance (horizontal, from the stage
    centre), object_distance (every object's box centre from the camera), target_height (the look-at
    point's height), target_jitter, roll_deg (max absolute roll).
    min_object_pixels: objects with fewer visible pixels in a view are not annotated in it.
    visibility_downscale: the visible fraction is measured on renders this many times smaller.
    ambient: (min, max) ambient light fraction. near / far: clipping planes of the renders.
    max_attempts: rejection-sampling attempts per object placement and per view.
    """

    image_size: tuple[int, int] = (640, 480)
    focal: float = 577.87
    n_objects: tuple[int, int] = (1, 6)
    categories: tuple[str, ...] = CATEGORIES
    category_weights: tuple[float, ...] | None = None
    seed_range: tuple[int, int] = SPLITS["train"]
    scale_jitter: tuple[float, float] = (0.85, 1.2)
    textured_probability: float = 0.3
    room_size: tuple[float, float] = (5.0, 8.0)
    room_height: tuple[float, float] = (2.4, 3.0)
    floor_height: float = 0.0
    stage_half_size: tuple[float, float] = (1.0, 1.8)
    placement_margin: float = 0.05
    wall_margin: float = 0.05
    n_views: int = 3
    camera_height: tuple[float, float] = (1.2, 1.7)
    camera_distance: tuple[float, float] = (2.0, 3.8)
    object_distance: tuple[float, float] = (1.0, 5.0)
    target_height: tuple[float, float] = (0.2, 0.8)
    target_jitter: float = 0.4
    roll_deg: float = 3.0
    min_object_pixels: int = 100
    visibility_downscale: int = 4
    ambient: tuple[float, float] = (0.3, 0.55)
    near: float = 0.05
    far: float = 20.0
    max_attempts: int = 60

    def __post_init__(self) -> None:
        bad = [c for c in self.categories if c not in CATEGORIES]
        if bad or not self.categories:
            raise ConfigError(f"SceneConfig.categories: {bad or 'empty'} not in {CATEGORIES}")
        if self.category_weights is not None and (len(self.category_weights) != len(self.categories)
                                                  or min(self.category_weights) < 0
                                                  or sum(self.category_weights) <= 0):
            raise ConfigError("SceneConfig.category_weights: one non-negative weight per category, not all 0")
        for name in ("n_objects", "seed_range", "scale_jitter", "room_size", "room_height", "stage_half_size",
                     "camera_height", "camera_distance", "object_distance", "target_height", "ambient"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ConfigError(f"SceneConfig.{name}={getattr(self, name)!r}: need min <= max")
        if self.n_objects[0] < 1 or self.n_views < 1 or self.scale_jitter[0] <= 0:
            raise ConfigError("SceneConfig: need n_objects >= 1, n_views >= 1, scale_jitter > 0")
        if self.seed_range[1] - self.seed_range[0] < 2:
            raise ConfigError(f"SceneConfig.seed_range={self.seed_range!r}: needs at least two seeds")
        if self.room_size[0] < 2 * self.stage_half_size[1] + 2 * self.wall_margin:
            raise ConfigError("SceneConfig: room_size[0] must exceed the stage (2 stage_half_size[1])")
        if not 0 < self.near < self.far:
            raise ConfigError(f"SceneConfig: need 0 < near < far, got {self.near}, {self.far}")
        if self.visibility_downscale < 1:
            raise ConfigError("SceneConfig.visibility_downscale must be >= 1")

    @property
    def camera(self) -> Camera:
        W, H = self.image_size
        return Camera(self.focal, self.focal, (W - 1) / 2, (H - 1) / 2, W, H)


@dataclasses.dataclass(frozen=True, eq=False)
class SceneObject:
    """One object of a scene: its GT mesh (the rendered one) and world pose.

    instance_id: stable id in every view's instance map; mesh_id: GT mesh id; params: procedural
    parameters (``{"asset": file}`` for a real asset); cad_mesh / cad_mesh_id: the CAD given to the
    aligner when it differs from the GT mesh (inexact CAD), else ``None``.
    """

    instance_id: int
    category: str
    symmetry: str
    mesh: Mesh
    mesh_id: str
    T_world_from_cad: Transform9D
    params: dict[str, Any]
    cad_mesh: Mesh | None = None
    cad_mesh_id: str | None = None

    @functools.cached_property
    def footprint_xz(self) -> np.ndarray:
        """(4,2) world (x, z) corners of the posed CAD box's floor rectangle."""
        return footprint(self.mesh, self.T_world_from_cad)


@dataclasses.dataclass(frozen=True)
class View:
    """A camera pose (rigid ``T_world_from_cam``) with its light (camera-frame direction the light
    travels) and ambient fraction."""

    T_world_from_cam: Transform9D
    light_dir_cam: tuple[float, float, float]
    ambient: float


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Objects in a room (``room_spec``; None for a counterpart, which has per-view
    ``backgrounds`` (H,W,3) uint8 instead), the camera intrinsics and the views."""

    scene_id: str
    objects: list[SceneObject]
    room_spec: RoomSpec | None
    views: list[View]
    camera: Camera
    config: SceneConfig
    backgrounds: list[np.ndarray] | None = None
    counterpart_of: str | None = None

    @functools.cached_property
    def room(self) -> list[Mesh]:
        """The room's meshes in world coordinates (built on first use); [] for a counterpart."""
        return [] if self.room_spec is None else self.room_spec.meshes()

    @property
    def room_xz(self) -> tuple[float, float]:
        """Floor size (x, z) in metres; for a counterpart, that of the scene it was made from."""
        return self._room_xz if self.room_spec is None else (self.room_spec.size_x, self.room_spec.size_z)

    _room_xz: tuple[float, float] = (0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# Geometry of placement
# ----------------------------------------------------------------------------------------------

def footprint(mesh: Mesh | np.ndarray, T_world_from_cad: Transform9D) -> np.ndarray:
    """(4,2) world (x, z) corners of the floor rectangle of ``mesh``'s box (or of the box given as
    its (2,3) bounds) posed by a yaw-only pose."""
    lo, hi = mesh.bounds if isinstance(mesh, Mesh) else np.asarray(mesh)
    corners = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], lo[1], hi[2]], [lo[0], lo[1], hi[2]]])
    return T_world_from_cad.apply(corners)[:, [0, 2]]


def rectangles_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Separating-axis test for two convex quadrilaterals (4,2) (vertices in order): True when they
    overlap or come closer than ``margin`` along every edge normal of either."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    edges = np.concatenate([np.roll(a, -1, 0) - a, np.roll(b, -1, 0) - b])  # (8,2)
    normals = np.stack([-edges[:, 1], edges[:, 0]], 1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    pa, pb = a @ normals.T, b @ normals.T  # (4,8)
    separated = (pa.max(0) + margin <= pb.min(0)) | (pb.max(0) + margin <= pa.min(0))
    return not bool(separated.any())


def _yaw_pose(bounds: np.ndarray, yaw: float, scale: np.ndarray, xz: np.ndarray, floor: float) -> Transform9D:
    """Pose putting the bottom centre of the box ``bounds`` (2,3) at (x, floor, z) after scale and yaw."""
    R = rotation_about_axis([0, 1, 0], yaw)
    lo, hi = bounds
    b = np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])
    p = np.array([xz[0], floor, xz[1]])
    return Transform9D(R, p - R @ (scale * b), scale)


# ----------------------------------------------------------------------------------------------
# Room
# ----------------------------------------------------------------------------------------------

def _planks(rng: np.random.Generator, size: int, base: np.ndarray) -> np.ndarray:
    n = int(rng.integers(4, 9))
    rows = np.arange(size) * n // size
    tone = rng.uniform(0.8, 1.15, n)[rows][:, None]
    grain = pattern("wood", rng, size)
    img = base * (tone * grain)[..., None]
    img[(np.arange(size) * n % size) < 2] *= 0.55  # gaps between planks
    return img


def _surface_texture(kind: str, rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """(size,size,3) uint8 tileable-looking texture for a room surface."""
    if kind == "floor":
        style = ("planks", "tiles", "carpet")[int(rng.integers(3))]
        if style == "planks":
            img = _planks(rng, size, hsv_rgb(rng.uniform(0.05, 0.11), rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.8)))
        elif style == "tiles":
            base = hsv_rgb(rng.uniform(0, 1), rng.uniform(0, 0.3), rng.uniform(0.45, 0.95))
            img = base * pattern("checker" if rng.uniform() < 0.4 else "noise", rng, size)[..., None]
            n = int(rng.integers(2, 6))
            grid = (np.arange(size) * n % size) < 3
            img[grid] *= 0.7
            img[:, grid] *= 0.7
        else:
            base = hsv_rgb(rng.uniform(0, 1), rng.uniform(0.1, 0.5), rng.uniform(0.25, 0.7))
            img = base * pattern("fabric", rng, size)[..., None]
    elif kind == "wall":
        base = hsv_rgb(rng.uniform(0, 1), rng.uniform(0, 0.35), rng.uniform(0.55, 0.95))
        img = base * pattern(("plain", "noise", "stripes")[int(rng.integers(3))], rng, size)[..., None]
    else:  # ceiling
        img = hsv_rgb(0, 0, rng.uniform(0.8, 0.97)) * pattern("plain", rng, size)[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def _quad(corners: np.ndarray, uv: np.ndarray, texture: np.ndarray, name: str) -> Mesh:
    return Mesh(vertices=corners, faces=np.array([[0, 1, 2], [0, 2, 3]]), uv=uv, texture=texture, name=name)


@dataclasses.dataclass(frozen=True)
class RoomSpec:
    """A room's size (metres) and the seed of its textures; ``meshes()`` builds it."""

    size_x: float
    size_z: float
    height: float
    floor: float
    seed: tuple[int, ...]

    def meshes(self) -> list[Mesh]:
        """Build the floor, walls and ceiling (deterministic in ``seed``)."""
        return make_room(np.random.default_rng(list(self.seed)), self.size_x, self.size_z, height=self.height,
                         floor=self.floor)


def make_room(rng: np.random.Generator, size_x: float, size_z: float, *, height: float,
              floor: float = 0.0) -> list[Mesh]:
    """Floor, four walls and a ceiling (world frame), textured, uv repeating every ~1 m."""
    hx, hz = size_x / 2, size_z / 2
    y0, y1 = floor, floor + height
    tile = float(rng.uniform(0.6, 1.5))
    floor_tex = _surface_texture("floor", rng, 256)  # the floor fills most of a view: more texels
    wall_tex = _surface_texture("wall", rng, 128)
    ceil_tex = _surface_texture("ceiling", rng, 64)
    meshes = [_quad(np.array([[-hx, y0, -hz], [hx, y0, -hz], [hx, y0, hz], [-hx, y0, hz]]),
                    np.array([[0, 0], [size_x, 0], [size_x, size_z], [0, size_z]]) / tile, floor_tex, "floor"),
              _quad(np.array([[-hx, y1, -hz], [hx, y1, -hz], [hx, y1, hz], [-hx, y1, hz]]),
                    np.array([[0, 0], [size_x, 0], [size_x, size_z], [0, size_z]]) / 1.0, ceil_tex, "ceiling")]
    walls = [((-hx, -hz), (hx, -hz)), ((hx, -hz), (hx, hz)), ((hx, hz), (-hx, hz)), ((-hx, hz), (-hx, -hz))]
    for k, ((ax, az), (bx, bz)) in enumerate(walls):
        length = math.hypot(bx - ax, bz - az)
        V = np.array([[ax, y0, az], [bx, y0, bz], [bx, y1, bz], [ax, y1, az]])
        uv = np.array([[0, 0], [length, 0], [length, height], [0, height]]) / tile
        meshes.append(_quad(V, uv, wall_tex, f"wall{k}"))
    return meshes


# ----------------------------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------------------------

def rng_from(seed: int | Sequence[int] | np.random.SeedSequence) -> np.random.Generator:
    """A generator of the seed: an int, a sequence of ints (one ``SeedSequence``) or a ``SeedSequence``."""
    if isinstance(seed, np.random.SeedSequence):
        return np.random.default_rng(seed)
    return np.random.default_rng(np.random.SeedSequence(seed if not isinstance(seed, int) else [seed]))


def _draw_object(rng: np.random.Generator, cfg: SceneConfig, category: str,
                 assets: dict[str, Mesh] | None) -> tuple[Mesh, str, str, dict[str, Any]]:
    """(mesh, mesh_id, symmetry, params) of a procedural instance or, with ``assets``, a real one."""
    if assets is not None:
        name = sorted(assets)[int(rng.integers(len(assets)))]
        _, sym = REAL_ASSETS[name]
        return assets[name], real_asset_id(name), sym, {"asset": name}
    seed = int(rng.integers(*cfg.seed_range))
    textured = bool(rng.uniform() < cfg.textured_probability)
    obj = make_object(category, seed, textured=textured)
    return obj.mesh, mesh_id(category, seed, textured=textured), obj.symmetry, obj.params


def real_asset_id(filename: str) -> str:
    """Mesh id of a real asset file (``painted_wooden_stool_1k.gltf`` -> ``real-painted_wooden_stool``)."""
    stem = filename.split(".")[0]
    return "real-" + (stem.removesuffix("_1k"))


def sample_view(objects: Sequence[SceneObject], room_xz: tuple[float, float], cfg: SceneConfig,
                rng: np.random.Generator) -> View | None:
    """A camera looking at the objects (see ``SceneConfig``), or None when ``cfg.max_attempts``
    draws all violate a constraint (inside the room, outside every footprint, every object's box
    centre within ``object_distance`` and in front of the camera, every box centre in the image)."""
    cam = cfg.camera
    centres = np.array([o.T_world_from_cad.apply(o.mesh.center[None])[0] for o in objects])
    stage = centres[:, [0, 2]].mean(0)
    hx, hz = room_xz[0] / 2 - 0.3, room_xz[1] / 2 - 0.3
    for _ in range(cfg.max_attempts):
        az = rng.uniform(0, 2 * math.pi)
        dist = rng.uniform(*cfg.camera_distance)
        eye_xz = stage + dist * np.array([math.cos(az), math.sin(az)])
        h = rng.uniform(*cfg.camera_height)
        target = np.array([stage[0], 0.0, stage[1]]) + np.r_[rng.uniform(-1, 1), 0, rng.uniform(-1, 1)] * cfg.target_jitter
        target[1] = cfg.floor_height + rng.uniform(*cfg.target_height)
        if abs(eye_xz[0]) > hx or abs(eye_xz[1]) > hz:
            continue
        head = np.array([[-0.25, -0.25], [0.25, -0.25], [0.25, 0.25], [-0.25, 0.25]]) + eye_xz
        if any(rectangles_overlap(o.footprint_xz, head) for o in objects):
            continue  # the camera (and whoever holds it) would stand inside an object
        eye = np.array([eye_xz[0], cfg.floor_height + h, eye_xz[1]])
        T_cam_from_world = look_at(eye, target, np.array([0.0, 1.0, 0.0]))
        roll = math.radians(rng.uniform(-cfg.roll_deg, cfg.roll_deg))
        T_cam_from_world = Transform9D.rigid(rotation_about_axis([0, 0, 1], roll) @ T_cam_from_world.R,
                                             rotation_about_axis([0, 0, 1], roll) @ T_cam_from_world.t)
        X = T_cam_from_world.apply(centres)
        d = np.linalg.norm(X, axis=1)
        if np.any(X[:, 2] <= 0.3) or np.any(d < cfg.object_distance[0]) or np.any(d > cfg.object_distance[1]):
            continue
        u = cam.fx * X[:, 0] / X[:, 2] + cam.cx
        v = cam.fy * X[:, 1] / X[:, 2] + cam.cy
        if np.any(u < 0) or np.any(u > cam.width - 1) or np.any(v < 0) or np.any(v > cam.height - 1):
            continue
        # light from above and a little from the side, in the camera frame
        light_world = np.array([rng.uniform(-0.6, 0.6), -1.0, rng.uniform(-0.6, 0.6)])
        light_cam = T_cam_from_world.R @ (light_world / np.linalg.norm(light_world))
        light_cam = 0.5 * light_cam + 0.5 * np.array([0.0, 0.0, 1.0])  # keep the camera side lit
        return View(inverse(T_cam_from_world), tuple(float(x) for x in light_cam / np.linalg.norm(light_cam)),
                    float(rng.uniform(*cfg.ambient)))
    return None


def make_scene(seed: int | Sequence[int] | np.random.SeedSequence, cfg: SceneConfig | None = None, *,
               scene_id: str = "scene", assets: dict[str, Mesh] | None = None,
               n_assets: tuple[int, int] = (1, 3)) -> Scene:
    """A room with 1-6 objects on its floor and ``cfg.n_views`` cameras; deterministic in ``seed``.

    assets: real meshes by file name (keys of ``REAL_ASSETS``): when given, ``n_assets`` (min, max)
    of the objects are drawn from them, the rest procedurally. Raises ``InputError`` when no view
    satisfying the camera constraints is found (try another seed).
    """
    cfg = cfg or SceneConfig()
    rng = rng_from(seed)
    room_x, room_z = rng.uniform(*cfg.room_size, size=2)
    room_h = rng.uniform(*cfg.room_height)
    room = RoomSpec(float(room_x), float(room_z), float(room_h), float(cfg.floor_height),
                    tuple(int(x) for x in rng.integers(0, 2**31 - 1, size=2)))
    half = rng.uniform(*cfg.stage_half_size)
    stage_c = rng.uniform(-1, 1, 2) * np.maximum(np.array([room_x, room_z]) / 2 - half - cfg.wall_margin, 0)
    k = int(rng.integers(cfg.n_objects[0], cfg.n_objects[1] + 1))
    weights = None if cfg.category_weights is None else np.asarray(cfg.category_weights) / sum(cfg.category_weights)
    n_real = 0
    if assets is not None:
        n_real = min(int(rng.integers(n_assets[0], n_assets[1] + 1)), k)
    objects: list[SceneObject] = []
    for i in range(k):
        category = cfg.categories[int(rng.choice(len(cfg.categories), p=weights))]
        mesh, mid, sym, params = _draw_object(rng, cfg, category, assets if i < n_real else None)
        if i < n_real:
            category = REAL_ASSETS[params["asset"]][0]
        bounds = mesh.bounds
        for _ in range(cfg.max_attempts):
            s = rng.uniform(*cfg.scale_jitter, size=3)
            yaw = rng.uniform(0, 2 * math.pi)
            xz = stage_c + rng.uniform(-half, half, 2)
            T = _yaw_pose(bounds, yaw, s, xz, cfg.floor_height)
            fp = footprint(bounds, T)
            if (np.abs(fp[:, 0]).max() > room_x / 2 - cfg.wall_margin
                    or np.abs(fp[:, 1]).max() > room_z / 2 - cfg.wall_margin):
                continue
            if any(rectangles_overlap(fp, o.footprint_xz, cfg.placement_margin) for o in objects):
                continue
            objects.append(SceneObject(len(objects) + 1, category, sym, mesh, mid, T, params))
            break
    if not objects:
        raise InputError(f"scene {scene_id}: no object could be placed (room too small for the stage?)")
    views: list[View] = []
    while len(views) < cfg.n_views:
        view = sample_view(objects, (room_x, room_z), cfg, rng)
        if view is not None:
            views.append(view)
            continue
        if len(objects) == 1:
            raise InputError(f"scene {scene_id}: no camera satisfies the view constraints; try another seed")
        # the objects are spread too far for one view: drop the one farthest from the others
        # (a procedural one while there is one, so that real assets stay)
        centres = np.array([o.footprint_xz.mean(0) for o in objects])
        dist = np.linalg.norm(centres - centres.mean(0), axis=1)
        procedural = np.array(["asset" not in o.params for o in objects])
        if procedural.any():
            dist = np.where(procedural, dist, -1.0)
        far = int(np.argmax(dist))
        objects = [dataclasses.replace(o, instance_id=k + 1)
                   for k, o in enumerate(objects[:far] + objects[far + 1:])]
    return Scene(scene_id, objects, room, views, cfg.camera, cfg)


def random_background(rng: np.random.Generator, W: int, H: int) -> np.ndarray:
    """(H,W,3) uint8: a colour gradient with blotches and random rectangles."""
    c0 = hsv_rgb(rng.uniform(), rng.uniform(0, 0.8), rng.uniform(0.1, 1.0))
    c1 = hsv_rgb(rng.uniform(), rng.uniform(0, 0.8), rng.uniform(0.1, 1.0))
    ang = rng.uniform(0, 2 * math.pi)
    yy, xx = np.mgrid[0:H, 0:W]
    t = (xx * math.cos(ang) + yy * math.sin(ang))
    t = (t - t.min()) / max(np.ptp(t), 1)
    img = c0 * (1 - t[..., None]) + c1 * t[..., None]
    n = pattern("noise", rng, 128)
    img *= np.kron(n, np.ones((math.ceil(H / 128), math.ceil(W / 128))))[:H, :W, None]
    for _ in range(int(rng.integers(0, 12))):
        x0, y0 = int(rng.integers(0, W)), int(rng.integers(0, H))
        w, h = int(rng.integers(10, W // 3)), int(rng.integers(10, H // 3))
        img[y0:y0 + h, x0:x0 + w] = hsv_rgb(rng.uniform(), rng.uniform(0, 1), rng.uniform(0, 1))
    return np.clip(img, 0, 255).astype(np.uint8)


def make_counterpart(scene: Scene, seed: int | Sequence[int], *, swap_probability: float = 0.2,
                     textured_probability: float = 0.5, n_candidates: int = 8) -> Scene:
    """The synthetic counterpart of ``scene`` (docs/method.md, Feature model): the same views and object poses, no room
    but a random background per view, procedural objects re-coloured (new appearance seed, textured
    with ``textured_probability``) and, with ``swap_probability``, swapped for the most similar of
    ``n_candidates`` other instances of the category (closest box aspect), posed to fill the same box
    (same rotation, the bottom centre at the same place, per-axis scale rescaled by the extents)."""
    if not 0 <= swap_probability <= 1 or not 0 <= textured_probability <= 1:
        raise InputError("make_counterpart: probabilities must lie in [0, 1]")
    rng = rng_from(seed)
    cfg = scene.config
    objects = []
    for o in scene.objects:
        swap = rng.uniform() < swap_probability
        textured = bool(rng.uniform() < textured_probability)
        app_seed = int(rng.integers(0, 2**31 - 1))
        if swap or "asset" not in o.params:
            if swap:
                best = None
                for _ in range(n_candidates):
                    s = int(rng.integers(*cfg.seed_range))
                    cand = make_object(o.category, s, appearance_seed=app_seed, textured=textured)
                    err = float(np.abs(np.log(cand.mesh.extents / o.mesh.extents)).sum())
                    if best is None or err < best[0]:
                        best = (err, s, cand)
                _, shape_seed, new = best
            else:
                shape_seed = int(o.params["seed"])
                new = make_object(o.category, shape_seed, appearance_seed=app_seed, textured=textured)
            s_new = o.T_world_from_cad.s * o.mesh.extents / new.mesh.extents
            lo, hi = o.mesh.bounds
            b = np.array([(lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2])
            p = o.T_world_from_cad.apply(b[None])[0]
            lo_n, hi_n = new.mesh.bounds
            b_new = np.array([(lo_n[0] + hi_n[0]) / 2, lo_n[1], (lo_n[2] + hi_n[2]) / 2])
            R = o.T_world_from_cad.R
            T = Transform9D(R, p - R @ (s_new * b_new), s_new)
            objects.append(SceneObject(o.instance_id, o.category, new.symmetry, new.mesh,
                                       mesh_id(o.category, shape_seed, app_seed, textured), T, new.params,
                                       o.cad_mesh, o.cad_mesh_id))
        else:
            objects.append(o)
    W, H = scene.camera.width, scene.camera.height
    backgrounds = [random_background(rng, W, H) for _ in scene.views]
    return Scene(scene.scene_id + "-cp", objects, None, list(scene.views), scene.camera, cfg, backgrounds,
                 counterpart_of=scene.scene_id, _room_xz=scene.room_xz)


def assign_inexact_cads(scene: Scene, cfg: dg.InexactCadConfig, seed: int | Sequence[int]) -> Scene:
    """Give each object, with probability ``cfg.probability``, another procedural instance of its
    category (a different shape seed from the scene's seed range) as the aligner's CAD. The GT mesh
    and pose are unchanged."""
    if cfg.probability <= 0:
        return scene
    rng = rng_from(seed)
    objects = []
    for o in scene.objects:
        true_seed = int(o.params.get("seed", -1))
        other = dg.pick_inexact_cad(rng, true_seed, scene.config.seed_range, cfg)
        if other is None:
            objects.append(o)
            continue
        sub = make_object(o.category, other)
        objects.append(dataclasses.replace(o, cad_mesh=sub.mesh, cad_mesh_id=mesh_id(o.category, other)))
    return dataclasses.replace(scene, objects=objects)


def mesh_relpath(mesh_id_: str, mesh: Mesh) -> str:
    """Where a mesh is stored in a dataset folder: ``meshes/<id>.glb`` if textured, else ``.ply``."""
    return f"meshes/{mesh_id_}.{'glb' if mesh.has_texture else 'ply'}"


def _pixel_counts(instance: np.ndarray, n: int) -> np.ndarray:
    return np.bincount(instance.ravel(), minlength=n + 1)[: n + 1]


def render_frame(scene: Scene, renderer: Renderer, view: int | View = 0, *,
                 degrade: dg.DegradeConfig | None = None, seed: int | Sequence[int] = 0,
                 frame_id: str | None = None, visibility_renderer: Renderer | None = None,
                 background: np.ndarray | None = None) -> Frame:
    """Render ``view`` (an index into ``scene.views`` or another :class:`View` of the scene) into an
    annotated :class:`Frame`.

    GT: ``depth_gt`` and ``instance_gt`` from the render (room surfaces are depth, not instances);
    per instance with at least ``min_object_pixels`` visible pixels an :class:`ObjectAnnotation`
    (pose ``T_cam_from_cad = T_cam_from_world ∘ T_world_from_cad``) and NOCs derived from
    ``depth_gt`` (docs/method.md, Feature model), kept where they verify against the rendered NOCs. Inputs: ``depth``
    and ``masks`` are degraded per ``degrade`` (seeded by ``seed``), else copies of the GT.
    ``visibility_renderer`` (a renderer ``config.visibility_downscale`` times smaller) measures the
    visible fractions; without it they are measured at full size. ``background``: (H,W,3) uint8 to
    render over instead of the scene's own (counterparts). The caller decides whether to keep the
    frame (:func:`~sufleca.data.noc.keep_frame`).
    """
    cfg = scene.config
    view_index = 0
    if not isinstance(view, View):
        view_index = int(view)
        if not 0 <= view_index < len(scene.views):
            raise InputError(f"view {view_index} outside the scene's {len(scene.views)} views")
        view = scene.views[view_index]
    cam = scene.camera
    T_cam_from_world = inverse(view.T_world_from_cam)
    poses = [compose(T_cam_from_world, o.T_world_from_cad) for o in scene.objects]
    k = len(scene.objects)
    items = [(o.mesh, T) for o, T in zip(scene.objects, poses)] + [(m, T_cam_from_world) for m in scene.room]
    if background is None:
        background = scene.backgrounds[view_index] if scene.backgrounds else (0, 0, 0)
    out = renderer.render(cam, items, background=background, near=cfg.near, far=cfg.far,
                          light_dir_cam=view.light_dir_cam, ambient=view.ambient)
    lut = np.zeros(k + len(scene.room) + 1, dtype=np.int32)
    lut[1:k + 1] = [o.instance_id for o in scene.objects]
    render_index = np.where(out.instance <= k, out.instance, 0)
    instance_gt = lut[render_index]
    depth_gt = out.depth.astype(np.float32)
    counts = _pixel_counts(render_index, k)
    annotated = [i for i in range(k) if counts[i + 1] >= cfg.min_object_pixels]
    fractions = _visible_fractions(scene, renderer, visibility_renderer, items[:k], annotated, counts)
    noc, objects = _annotate(scene, out, render_index, depth_gt, poses, annotated, fractions)
    depth, masks = _inputs(depth_gt, instance_gt, objects, degrade or dg.DegradeConfig(), seed)
    return Frame(frame_id=frame_id or f"{scene.scene_id}-{view_index:02d}", rgb=out.rgb, depth=depth,
                 depth_gt=depth_gt, masks=masks, instance_gt=instance_gt, noc=noc, camera=cam,
                 objects=objects, T_world_from_cam=view.T_world_from_cam, scene_id=scene.scene_id)


def _visible_fractions(scene: Scene, renderer: Renderer, visibility_renderer: Renderer | None,
                       obj_items: list, annotated: list[int], counts: np.ndarray) -> dict[int, float]:
    """Per annotated object (index into ``scene.objects``): visible pixels / pixels of the object
    rendered alone (at the visibility renderer's size when given)."""
    fractions: dict[int, float] = {}
    if not annotated:
        return fractions
    cfg, cam = scene.config, scene.camera
    vr = visibility_renderer
    vcam = cam if vr is None else cam.resized(vr.width, vr.height)
    vr = vr or renderer
    k = len(scene.objects)
    if vr is renderer:
        vis_counts = counts
    else:
        vis = vr.render(vcam, obj_items, near=cfg.near, far=cfg.far)
        vis_counts = _pixel_counts(vis.instance, k)
    for i in annotated:
        alone = int((vr.render(vcam, [obj_items[i]], near=cfg.near, far=cfg.far).instance > 0).sum())
        fractions[i] = 1.0 if alone == 0 else min(1.0, vis_counts[i + 1] / alone)
    return fractions


def _annotate(scene: Scene, out: Any, render_index: np.ndarray, depth_gt: np.ndarray, poses: list[Transform9D],
              annotated: list[int], fractions: dict[int, float]) -> tuple[np.ndarray, list[ObjectAnnotation]]:
    """The frame's NOC map (H,W,3) float32 (NaN where unannotated or not verified) and the
    annotations of the annotated objects."""
    cam = scene.camera
    noc = np.full(depth_gt.shape + (3,), np.nan, dtype=np.float32)
    noc_flat = noc.reshape(-1, 3)
    flat_index = render_index.ravel()
    points_flat = out.points_cad.reshape(-1, 3)
    depth_flat = depth_gt.ravel()
    objects = []
    for i in annotated:
        o = scene.objects[i]
        idx = np.flatnonzero(flat_index == i + 1)
        idx = idx[depth_flat[idx] > 0]
        v, u = np.divmod(idx, cam.width)
        rendered = noc_from_points(points_flat[idx], o.mesh)
        derived = derive_noc_at(u, v, depth_flat[idx], camera=cam, T_cam_from_cad=poses[i], mesh=o.mesh)
        if verify_noc_values(derived, rendered).accepted:
            noc_flat[idx] = derived
        gt_file = mesh_relpath(o.mesh_id, o.mesh)
        cad_file = gt_file if o.cad_mesh is None else mesh_relpath(o.cad_mesh_id, o.cad_mesh)
        objects.append(ObjectAnnotation(o.instance_id, o.category, o.symmetry, poses[i], cad_file, gt_file,
                                        o.mesh_id, round(float(fractions[i]), 4)))
    return noc, objects


def _inputs(depth_gt: np.ndarray, instance_gt: np.ndarray, objects: list[ObjectAnnotation],
            degrade: dg.DegradeConfig, seed: int | Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """The input depth and masks: degraded per ``degrade`` (seeded by ``seed``) or copies of the GT;
    instances too small to annotate are not offered as inputs either."""
    ss = np.random.SeedSequence(seed if not isinstance(seed, int) else [seed])
    depth_seed, mask_seed = ss.spawn(2)
    depth = dg.degrade_depth(depth_gt, degrade.depth, depth_seed) if degrade.depth_enabled else depth_gt.copy()
    masks = (dg.degrade_masks(instance_gt, depth_gt, degrade.masks, mask_seed) if degrade.masks_enabled
             else instance_gt.copy())
    annotated_ids = np.array([0] + [o.instance_id for o in objects])
    return depth, np.where(np.isin(masks, annotated_ids), masks, 0).astype(np.int32)


# ----------------------------------------------------------------------------------------------
# Real assets (the real-assets split of ``data.make``)
# ----------------------------------------------------------------------------------------------

def load_real_assets(folder: str | os.PathLike) -> dict[str, Mesh]:
    """The meshes of ``REAL_ASSETS`` from ``folder``; ``InputError`` naming what is missing."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"real assets: folder {str(root)!r} not found (the real-assets split needs the "
                         f"Poly Haven furniture: {', '.join(sorted(REAL_ASSETS))})")
    missing = [f for f in REAL_ASSETS if not (root / f).is_file()]
    if missing:
        raise InputError(f"real assets: {str(root)!r} lacks {', '.join(missing)}")
    return {f: load_mesh(root / f, up_axis="+y", name=real_asset_id(f)) for f in sorted(REAL_ASSETS)}
