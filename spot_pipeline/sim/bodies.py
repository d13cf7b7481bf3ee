"""PyBullet bodies from meshes: convex pieces for what moves, triangle meshes for what stands."""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pybullet as pb
import trimesh

from spot_pipeline.geometry import invert, make_pose, pose_from_quat, pose_to_quat

DENSITY_KG_M3 = 500.0  # a ceramic mug or a filled kettle, counted over its closed volume
MASS_RANGE_KG = (0.05, 0.8)  # what a Panda carries comfortably
VISUAL_FACES = 3000  # PyBullet's CPU renderer costs by the triangle
COLLISION_FACES = 3000
ROBOT_VISUAL_FACES = 1500  # per link


def _mesh_digest(mesh: trimesh.Trimesh) -> str:
    h = hashlib.sha256(f"{COLLISION_FACES}/{VISUAL_FACES}".encode())
    h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    return h.hexdigest()[:16]


def _scratch(path: Path) -> Path:
    """A temporary name beside `path`, this process's own: evaluation workers may write the same cached
    file at once, and each moves its finished copy into place."""
    return path.with_name(f"{path.stem}.{os.getpid()}.tmp{path.suffix}")


def _write_obj(mesh: trimesh.Trimesh, path: Path) -> None:
    tmp = _scratch(path)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(tmp)
    tmp.replace(path)


def _vertex_colours(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """(V, 3) uint8 vertex colours, or None for a mesh without them."""
    colours = getattr(mesh.visual, "vertex_colors", None)
    if colours is None or len(colours) != len(mesh.vertices):
        return None
    return np.asarray(colours, np.uint8)[:, :3]


def _decimated(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """The mesh with at most `faces` triangles (open3d's quadric decimation, which carries the vertex
    colours along), for the CPU renderer."""
    if len(mesh.faces) <= faces:
        return mesh
    o3d_mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)),
    )
    colours = _vertex_colours(mesh)
    if colours is not None:
        o3d_mesh.vertex_colors = o3d.utility.Vector3dVector(colours / 255.0)
    simple = o3d_mesh.simplify_quadric_decimation(faces)
    out = trimesh.Trimesh(np.asarray(simple.vertices), np.asarray(simple.triangles), process=False)
    if colours is not None:
        out.visual.vertex_colors = np.rint(np.asarray(simple.vertex_colors) * 255).astype(np.uint8)
    return out


def _write_visual(mesh: trimesh.Trimesh, path: Path) -> None:
    """The mesh as an OBJ for the camera. A coloured mesh gets a texture of one texel per face, its
    vertices' mean colour, so the camera sees the colours the tracker renders (PyBullet draws an OBJ's
    texture, but not its vertex colours)."""
    colours = _vertex_colours(mesh)
    if colours is None:
        _write_obj(mesh, path)
        return
    faces = np.asarray(mesh.faces)
    face_rgb = colours[faces].astype(np.float64).mean(axis=1)  # (F, 3)
    side = int(np.ceil(np.sqrt(len(faces))))
    texture = np.zeros((side * side, 3), np.uint8)
    texture[: len(faces)] = np.rint(face_rgb)
    texel = np.arange(len(faces))
    uv = np.stack([(texel % side + 0.5) / side, 1.0 - (texel // side + 0.5) / side], axis=1)
    stem = path.name.removesuffix(".obj")
    png, mtl = path.with_name(f"{stem}.png"), path.with_name(f"{stem}.mtl")
    tmp_png = _scratch(png)
    cv2.imwrite(str(tmp_png), texture.reshape(side, side, 3)[..., ::-1])
    tmp_png.replace(png)
    tmp_mtl = _scratch(mtl)
    tmp_mtl.write_text(f"newmtl skin\nKa 1 1 1\nKd 1 1 1\nmap_Kd {png.name}\n")
    tmp_mtl.replace(mtl)
    lines = [f"mtllib {mtl.name}", "usemtl skin"]
    lines += [f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in np.asarray(mesh.vertices)]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in uv]
    lines += [f"f {a}/{t} {b}/{t} {c}/{t}" for (a, b, c), t in zip(faces + 1, texel + 1, strict=True)]
    tmp = _scratch(path)
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)


def mesh_files(mesh: trimesh.Trimesh, folder: Path, pieces: bool) -> tuple[Path, Path, Path | None]:
    """The mesh as OBJ files for PyBullet: exact (collision of what stands), decimated (what the camera
    renders) and, when `pieces`, its convex decomposition by PyBullet's V-HACD (collision of what moves);
    each written once per mesh content into `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    digest = _mesh_digest(mesh)
    colours = _vertex_colours(mesh)
    textured = "" if colours is None else "." + hashlib.sha256(colours.tobytes()).hexdigest()[:8]
    obj, visual = folder / f"{digest}.obj", folder / f"{digest}.visual{textured}.obj"
    if not obj.is_file():
        # Bullet tests a concave mesh triangle by triangle every step: 8000 keep a cavity's shape.
        _write_obj(_decimated(mesh, COLLISION_FACES), obj)
    if not visual.is_file():
        _write_visual(_decimated(mesh, VISUAL_FACES), visual)
    if not pieces:
        return obj, visual, None
    if mesh.is_convex:  # one piece already (PyBullet takes a moving mesh's convex hull); V-HACD takes minutes
        return obj, visual, obj
    hulls = folder / f"{digest}.vhacd.obj"
    if not hulls.is_file():
        tmp = _scratch(hulls)
        # Resolution and depth enough to keep a mug's cavity and a plant's pot apart from its leaves.
        pb.vhacd(str(obj), str(tmp), str(folder / f"{digest}.vhacd.log"), resolution=200000, depth=12)
        tmp.replace(hulls)
    return obj, visual, hulls


def light_urdf(urdf: Path, folder: Path, visual_faces: int = ROBOT_VISUAL_FACES) -> Path:
    """A copy of a URDF (written once into `folder`) whose visual meshes are decimated to at most
    `visual_faces` triangles each, its collision meshes unchanged: the Panda's visual meshes have
    100k triangles, which PyBullet's CPU renderer draws one by one in every camera frame."""
    text = urdf.read_text()
    key = hashlib.sha256(f"v2/{visual_faces}".encode() + text.encode()).hexdigest()[:12]
    out = folder / f"{urdf.stem}-{key}" / urdf.name
    if out.is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)

    def resolve(name: str) -> Path:
        return urdf.parent / name.removeprefix("package://")

    def replace(match: re.Match) -> str:
        block = match.group(0)
        name = re.search(r'filename="([^"]+)"', block).group(1)
        light = out.parent / f"{Path(name).parent.name}-{Path(name).stem}.obj"
        if not light.is_file():
            _write_obj(_decimated(trimesh.load(resolve(name), force="mesh"), visual_faces), light)
        return block.replace(name, str(light))

    text = re.sub(r"<visual>.*?</visual>", replace, text, flags=re.S)
    text = re.sub(
        r'(<collision>.*?filename=")([^"]+)(")',
        lambda m: m.group(1) + str(resolve(m.group(2))) + m.group(3),
        text,
        flags=re.S,
    )
    tmp = _scratch(out)
    tmp.write_text(text)
    tmp.replace(out)
    return out


def mean_colour(mesh: trimesh.Trimesh) -> list[float]:
    """The mesh's mean vertex colour as RGBA in [0, 1] (mid grey without colours)."""
    colours = _vertex_colours(mesh)
    if colours is None:
        return [0.6, 0.6, 0.6, 1.0]
    rgb = colours.astype(np.float64).mean(axis=0) / 255.0
    return [*rgb.tolist(), 1.0]


def solid(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The closed volume a mesh bounds: itself where watertight, its convex hull otherwise (a scan)."""
    return mesh if mesh.is_watertight else mesh.convex_hull


def mass_of(mesh: trimesh.Trimesh) -> float:
    """A plausible mass from the closed volume."""
    return float(np.clip(abs(solid(mesh).volume) * DENSITY_KG_M3, *MASS_RANGE_KG))


def inertial_frame(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """X_OI (4, 4): the centre of mass and principal axes in the mesh frame, and the principal moments
    (3,) (kg m²) at `mass_of`'s mass. A potted plant's weight sits in its pot, not at its base's origin,
    and a kettle's towards its spout."""
    body = solid(mesh)
    axes = np.array(body.principal_inertia_vectors).T  # (3, 3): the axes as columns
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    moments = body.principal_inertia_components * mass_of(mesh) / abs(body.mass)  # trimesh's density: 1
    return make_pose(axes, body.center_mass), np.abs(moments)


def add_object(
    client: int,
    mesh: trimesh.Trimesh,
    X_WO: np.ndarray,
    folder: Path,
    dynamic: bool,
    friction: float = 1.0,
) -> int:
    """A body for the mesh at X_WO: dynamic ones collide through convex pieces, static ones through the
    exact triangle mesh (a vase's or an oven's cavity must stay open)."""
    obj, visual_obj, hulls = mesh_files(mesh, folder, pieces=dynamic)
    if dynamic:
        collision = pb.createCollisionShape(pb.GEOM_MESH, fileName=str(hulls), physicsClientId=client)
    else:
        collision = pb.createCollisionShape(
            pb.GEOM_MESH, fileName=str(obj), flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=client
        )
    # A coloured mesh's texture carries its colours; a tint would multiply them.
    colour = mean_colour(mesh) if _vertex_colours(mesh) is None else [1.0, 1.0, 1.0, 1.0]
    visual = pb.createVisualShape(
        pb.GEOM_MESH, fileName=str(visual_obj), rgbaColor=colour, physicsClientId=client
    )
    q, t = pose_to_quat(X_WO)
    X_OI, moments = inertial_frame(mesh) if dynamic else (np.eye(4), np.zeros(3))
    q_OI, t_OI = pose_to_quat(X_OI)
    body = pb.createMultiBody(
        baseMass=mass_of(mesh) if dynamic else 0.0,
        baseCollisionShapeIndex=collision,
        baseVisualShapeIndex=visual,
        basePosition=t.tolist(),
        baseOrientation=q.tolist(),
        baseInertialFramePosition=t_OI.tolist(),
        baseInertialFrameOrientation=q_OI.tolist(),
        physicsClientId=client,
    )
    extra = {"localInertiaDiagonal": moments.tolist()} if dynamic else {}
    pb.changeDynamics(
        body,
        -1,
        lateralFriction=friction,
        spinningFriction=0.05,
        rollingFriction=0.0005,
        restitution=0.0,
        physicsClientId=client,
        **extra,
    )
    return body


def inertial_pose(client: int, body: int) -> np.ndarray:
    """The body's inertial frame in its mesh frame: PyBullet's base pose is that of the inertial frame."""
    info = pb.getDynamicsInfo(body, -1, physicsClientId=client)
    return pose_from_quat(np.array(info[4]), np.array(info[3]))


def body_pose(client: int, body: int) -> np.ndarray:
    """(4, 4) world pose of a body's base frame (the mesh's own frame)."""
    t, q = pb.getBasePositionAndOrientation(body, physicsClientId=client)
    return pose_from_quat(np.array(q), np.array(t)) @ invert(inertial_pose(client, body))


def set_body_pose(client: int, body: int, X_WO: np.ndarray) -> None:
    """Move a body to X_WO and stop it."""
    q, t = pose_to_quat(X_WO @ inertial_pose(client, body))
    pb.resetBasePositionAndOrientation(body, t.tolist(), q.tolist(), physicsClientId=client)
    pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=client)
