"""CPU ray-cast rendering of a tabletop scene: z-depth, instance ids and colour.

Two shading models: `lambert` (one white light, vertex colours; the generator's easy case) and
`phone` (linear radiance from a warm key light, a cool fill and a sky ambient, Blinn-Phong
highlights per material, albedo evaluated per pixel), which `synth.phone` turns into a camera image.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh

from spot_pipeline.geometry import invert, transform_points
from spot_pipeline.synth.meshes import MATTE, Albedo, Material, ObjectModel
from spot_pipeline.synth.texture import value_noise

# Instance ids in ground-truth masks; distractors take DISTRACTOR, DISTRACTOR + 1, …
BACKGROUND, TABLE, SOURCE, TARGET, HAND, DISTRACTOR = 0, 1, 2, 3, 4, 5
MAX_DISTRACTORS = 4
INSTANCE_NAMES = {
    BACKGROUND: "background",
    TABLE: "table",
    SOURCE: "source",
    TARGET: "target",
    HAND: "hand",
    **{DISTRACTOR + k: f"distractor_{k}" for k in range(MAX_DISTRACTORS)},
}
SKIN = Material(specular=0.12, shininess=8.0)
VARNISH = Material(specular=0.15, shininess=15.0)
TABLE_SIZE = (1.6, 1.2)  # metres, x by y in the table frame
ROOM_SIZE = 7.0


@dataclass(eq=False)
class MeshData:
    """A mesh ready for ray casting: vertices, faces, per-vertex colours (0–1) and normals."""

    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    colors: np.ndarray  # (V, 3)
    normals: np.ndarray  # (V, 3)
    albedo: Albedo | None = None  # per-pixel albedo for phone shading; None: the vertex colours
    material: Material = MATTE

    @classmethod
    def from_trimesh(cls, mesh: trimesh.Trimesh, material: Material = MATTE) -> MeshData:
        """Take geometry and vertex colours from a trimesh mesh."""
        colors = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0
        return cls(
            np.asarray(mesh.vertices, np.float64),
            np.asarray(mesh.faces, np.int64),
            colors,
            np.asarray(mesh.vertex_normals, np.float64),
            material=material,
        )

    @classmethod
    def from_model(cls, model: ObjectModel) -> MeshData:
        """A synthetic object's mesh with its per-pixel albedo and material."""
        data = cls.from_trimesh(model.mesh, model.material)
        data.albedo = model.albedo
        return data

    @functools.cached_property
    def colors32(self) -> np.ndarray:
        """Vertex colours as float32, for shading."""
        return self.colors.astype(np.float32)

    @functools.cached_property
    def normals32(self) -> np.ndarray:
        """Vertex normals as float32, for shading."""
        return self.normals.astype(np.float32)


@dataclass
class Hits:
    """Per-pixel results of a cast: z-depth (0 = nothing), instance id, and RGB when shaded."""

    depth: np.ndarray  # (H, W) float32 metres
    instance: np.ndarray  # (H, W) uint8
    rgb: np.ndarray | None = None  # (H, W, 3) float32: [0, 1] display colour, or linear radiance (phone)
    reflectance: np.ndarray | None = None  # (H, W) albedo luminance, linear (phone shading)
    glare: np.ndarray | None = None  # (H, W) specular strength × how mirror-like the view is (phone)


def _texture(rng_seed: int, size: int, stretch: tuple[float, float], base, accent) -> np.ndarray:
    u, v = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size))
    points = np.stack([u.ravel() * stretch[0], v.ravel() * stretch[1], np.zeros(u.size)], axis=1)
    grain = value_noise(points, 1.0, seed=rng_seed, octaves=3)
    blotch = value_noise(points * 0.15, 1.0, seed=rng_seed + 1, octaves=2)
    mix = np.clip(grain * 0.7 + blotch * 0.5 - 0.1, 0, 1)[:, None]
    rgb = np.asarray(base) * (1 - mix) + np.asarray(accent) * mix
    return rgb.reshape(size, size, 3).astype(np.float32)


class Environment:
    """A textured table in a room; the table frame X_WTab has z up along world +Y."""

    def __init__(self, X_WTab: np.ndarray, seed: int) -> None:
        self.X_WTab = X_WTab
        rng = np.random.default_rng(seed)
        wood = rng.uniform([0.45, 0.3, 0.18], [0.7, 0.5, 0.32])
        self.table_texture = _texture(seed, 512, (8.0, 120.0), wood, wood * 0.6)
        wall = rng.uniform([0.6, 0.6, 0.55], [0.85, 0.85, 0.8])
        self.room_texture = _texture(seed + 7, 256, (30.0, 30.0), wall, wall * rng.uniform(0.5, 0.8, 3))
        table = trimesh.creation.box([*TABLE_SIZE, 0.04])
        table.apply_translation([0, 0, -0.02])
        room = trimesh.creation.box([ROOM_SIZE] * 3)
        room.apply_translation([0, 0, ROOM_SIZE / 2 - 0.8])
        self.meshes = [(TABLE, table.vertices, table.faces), (BACKGROUND, room.vertices, room.faces)]
        self.light_W = X_WTab[:3, :3] @ np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])
        # Phone shading: a warm key (a ceiling lamp or a window), a cool fill from the other side, sky.
        key = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.2), 1.0])
        fill = np.array([-key[0] * 2 + rng.uniform(-0.3, 0.3), rng.uniform(0.3, 1.0), 0.6])
        warm, cool = np.array([1.0, 0.9, 0.75]), np.array([0.75, 0.85, 1.0])
        self.lights_W = [
            (X_WTab[:3, :3] @ (key / np.linalg.norm(key)), warm * rng.uniform(2.2, 3.0)),
            (X_WTab[:3, :3] @ (fill / np.linalg.norm(fill)), cool * rng.uniform(0.5, 0.9)),
        ]
        self.up_W = X_WTab[:3, 2].copy()
        self.ambient = rng.uniform(0.25, 0.4)

    def colour_at(self, instance: int, points_W: np.ndarray) -> np.ndarray:
        """Albedo of the table or the room at world points (N, 3)."""
        X_TabW = invert(self.X_WTab).astype(np.float32)
        p = points_W @ X_TabW[:3, :3].T + X_TabW[:3, 3]
        if instance == TABLE:
            tex, size = self.table_texture, TABLE_SIZE
            i = np.clip(((p[:, 1] / size[1] + 0.5) * 511).astype(int), 0, 511)
            j = np.clip(((p[:, 0] / size[0] + 0.5) * 511).astype(int), 0, 511)
            return tex[i, j]
        direction = p - np.array([0, 0, 0.5])
        azimuth = np.arctan2(direction[:, 1], direction[:, 0])
        elevation = np.arctan2(direction[:, 2], np.linalg.norm(direction[:, :2], axis=1))
        i = np.clip(((elevation / np.pi + 0.5) * 255).astype(int), 0, 255)
        j = np.clip(((azimuth / (2 * np.pi) + 0.5) * 255).astype(int), 0, 255)
        return self.room_texture[i, j] * np.where(elevation < -0.3, 0.6, 1.0)[:, None]


class FrameScene:
    """The scene at one instant: the environment plus posed objects, built once, cast many times."""

    def __init__(self, env: Environment, objects: list[tuple[int, MeshData, np.ndarray]]) -> None:
        """`objects`: (instance id, mesh, X_WO) of everything that is not the table or the room."""
        self.env = env
        self.scene = o3d.t.geometry.RaycastingScene()
        self.instances: list[int] = []
        self.objects: list[tuple[MeshData, np.ndarray] | None] = []
        for instance, vertices_Tab, faces in env.meshes:
            self._add(transform_points(env.X_WTab, vertices_Tab), faces)
            self.instances.append(instance)
            self.objects.append(None)
        for instance, mesh, X_WO in objects:
            self._add(transform_points(X_WO, mesh.vertices), mesh.faces)
            self.instances.append(instance)
            self.objects.append((mesh, X_WO))
        self._lookup = np.array([*self.instances, BACKGROUND], np.uint8)

    def _add(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.scene.add_triangles(
            o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
        )

    def cast(
        self,
        K: np.ndarray,
        width: int,
        height: int,
        X_WC: np.ndarray,
        shade: bool | str,
        rows: tuple[int, int] | None = None,
    ) -> Hits:
        """Cast one ray per pixel centre of a pinhole camera (OpenCV axes) at X_WC.

        `shade`: False (depth and ids only), True or "lambert", or "phone" (linear radiance and the
        surface facts the LiDAR model needs). `rows`: cast only image rows [a, b) (a rolling
        shutter's band); the results then have b − a rows.
        """
        # open3d puts pixel centres at u + ½; the project's K has them at integer coordinates.
        K_o3d = np.array(K, np.float64)
        K_o3d[:2, 2] += 0.5
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K_o3d), o3d.core.Tensor(invert(X_WC)), width, height
        )
        inv_length = _inverse_ray_lengths(K, width, height)
        if rows is not None:
            a, b = rows
            rays = rays[a:b].contiguous()
            inv_length = inv_length.reshape(height, width)[a:b].ravel()
            height = b - a
        result = self.scene.cast_rays(rays)
        t_hit = result["t_hit"].numpy()
        geometry = result["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t_hit)
        geometry = np.where(hit, geometry, len(self.instances))
        depth = np.where(hit, t_hit, 0.0).astype(np.float32)  # rays have camera z = 1: t is z-depth
        instance = self._lookup[geometry]
        if not shade:
            return Hits(depth, instance)
        if shade == "phone":
            radiance, reflectance, glare = self._shade_phone(
                rays.numpy().reshape(-1, 6), depth.ravel(), geometry.ravel(), result, inv_length
            )
            return Hits(
                depth,
                instance,
                radiance.reshape(height, width, 3),
                reflectance.reshape(height, width),
                glare.reshape(height, width),
            )
        rgb = self._shade(rays.numpy().reshape(-1, 6), depth.ravel(), geometry.ravel(), result, inv_length)
        return Hits(depth, instance, rgb.reshape(height, width, 3))

    def _shade(
        self, rays: np.ndarray, t_hit: np.ndarray, geometry: np.ndarray, result, inv_length: np.ndarray
    ) -> np.ndarray:
        primitive = result["primitive_ids"].numpy().ravel()
        uv = result["primitive_uvs"].numpy().reshape(-1, 2)
        normals = result["primitive_normals"].numpy().reshape(-1, 3).copy()  # unit face normals
        view = rays[:, 3:] * inv_length[:, None]
        albedo = np.zeros((len(rays), 3), np.float32)
        for g, instance in enumerate(self.instances):
            sel = np.nonzero(geometry == g)[0]
            if not len(sel):
                continue
            if self.objects[g] is None:
                points = rays[sel, :3] + rays[sel, 3:] * t_hit[sel, None]
                albedo[sel] = self.env.colour_at(instance, points)
                continue
            mesh, X_WO = self.objects[g]
            tri = mesh.faces[primitive[sel]]
            u, v = uv[sel, 0:1], uv[sel, 1:2]
            albedo[sel] = _barycentric(mesh.colors32, tri, u, v)
            n_O = _barycentric(mesh.normals32, tri, u, v)
            n_W = n_O @ X_WO[:3, :3].T.astype(np.float32)
            normals[sel] = n_W / np.maximum(np.linalg.norm(n_W, axis=1, keepdims=True), 1e-6)
        facing = np.einsum("ij,ij->i", normals, view)
        sign = np.where(facing > 0, -1.0, 1.0).astype(np.float32)  # turn normals to the camera
        diffuse = np.clip((normals @ self.env.light_W.astype(np.float32)) * sign, 0, None)
        light = 0.3 + 0.55 * diffuse + 0.25 * np.abs(facing)
        return np.clip(albedo * light[:, None], 0, 1)

    def _shade_phone(
        self, rays: np.ndarray, t_hit: np.ndarray, geometry: np.ndarray, result, inv_length: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linear radiance (N, 3), albedo luminance (N,) and glare (N,) of each ray's hit."""
        primitive = result["primitive_ids"].numpy().ravel()
        uv = result["primitive_uvs"].numpy().reshape(-1, 2)
        normals = result["primitive_normals"].numpy().reshape(-1, 3).copy()
        view = rays[:, 3:] * inv_length[:, None]  # unit, camera → surface
        n = len(rays)
        albedo = np.zeros((n, 3), np.float32)
        specular = np.zeros(n, np.float32)
        shininess = np.ones(n, np.float32)
        for g, instance in enumerate(self.instances):
            sel = np.nonzero(geometry == g)[0]
            if not len(sel):
                continue
            points_W = rays[sel, :3] + rays[sel, 3:] * t_hit[sel, None]
            if self.objects[g] is None:
                albedo[sel] = self.env.colour_at(instance, points_W)
                if instance == TABLE:
                    specular[sel], shininess[sel] = VARNISH.specular, VARNISH.shininess
                continue
            mesh, X_WO = self.objects[g]
            tri = mesh.faces[primitive[sel]]
            u, v = uv[sel, 0:1], uv[sel, 1:2]
            n_O = _barycentric(mesh.normals32, tri, u, v)
            n_W = n_O @ X_WO[:3, :3].T.astype(np.float32)
            normals[sel] = n_W / np.maximum(np.linalg.norm(n_W, axis=1, keepdims=True), 1e-6)
            if mesh.albedo is not None:
                points_O = transform_points(invert(X_WO), points_W.astype(np.float64))
                albedo[sel] = np.clip(mesh.albedo(points_O), 0, 1)
            else:
                albedo[sel] = _barycentric(mesh.colors32, tri, u, v)
            specular[sel], shininess[sel] = mesh.material.specular, mesh.material.shininess
        facing = np.einsum("ij,ij->i", normals, view)
        normals *= np.where(facing > 0, -1.0, 1.0).astype(np.float32)[:, None]  # towards the camera
        linear = albedo**2.2  # the albedos are display (sRGB-like) colours
        sky = self.env.ambient * (0.6 + 0.4 * (normals @ self.env.up_W.astype(np.float32)))
        radiance = linear * sky[:, None]
        for direction, colour in self.env.lights_W:
            d = direction.astype(np.float32)
            lambert = np.clip(normals @ d, 0, None)
            half = d[None, :] - view
            half /= np.maximum(np.linalg.norm(half, axis=1, keepdims=True), 1e-6)
            gloss = np.clip(np.einsum("ij,ij->i", normals, half), 0, 1) ** shininess * (lambert > 0)
            # Normalised Blinn-Phong: a sharper highlight is brighter, as on glaze and metal.
            highlight = specular * gloss * (shininess + 8) / 8 * 0.25
            radiance += (linear * lambert[:, None] + highlight[:, None]) * colour.astype(np.float32)[None]
        # How directly the LiDAR's own pulse comes back off a mirror-like surface (head-on) or leaves it.
        glare = specular * np.abs(facing)
        reflectance = linear @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        missed = geometry >= len(self.instances)
        radiance[missed] = 0
        return radiance.astype(np.float32), reflectance.astype(np.float32), glare.astype(np.float32)


def _barycentric(values: np.ndarray, tri: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Per-vertex values (V, C) interpolated at hits on triangles tri (N, 3) with coordinates u, v (N, 1)."""
    return values[tri[:, 0]] * (1 - u - v) + values[tri[:, 1]] * u + values[tri[:, 2]] * v


@functools.lru_cache(maxsize=8)
def _inverse_ray_lengths_cached(key: tuple) -> np.ndarray:
    fx, fy, cx, cy, width, height = key
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    x, y = (u - cx) / fx, (v - cy) / fy
    return (1.0 / np.sqrt(x * x + y * y + 1.0)).ravel().astype(np.float32)


def _inverse_ray_lengths(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """1/|d| of each pinhole ray with camera z = 1; independent of the camera pose."""
    return _inverse_ray_lengths_cached(
        (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), width, height)
    )
