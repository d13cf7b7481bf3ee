"""Frame-0 detections: automatic (the meshes pick their clusters) or from a box or point prompt."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from spot_pipeline.errors import InputError
from spot_pipeline.geometry import invert, transform_points
from spot_pipeline.render import MeshRenderer
from spot_pipeline.segment.match import Match, ObjectTemplate, assign, register
from spot_pipeline.segment.scene import Cluster, TableScene, mask_box, table_scene


@dataclass
class Detection:
    """One object in one frame."""

    mask: np.ndarray  # (H, W) bool, the object's visible pixels
    box: tuple[int, int, int, int]  # x0, y0, x1, y1 inclusive, pixels of the frame
    confidence: float  # 0–1
    method: str
    X_CO: np.ndarray | None = None  # the mesh's pose in the camera when it was registered


def detect_auto(
    rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, templates: dict[str, ObjectTemplate], where
) -> dict[str, Detection]:
    """Each template's object, found among the clusters on the table; fails when unsure."""
    scene = table_scene(rgb, depth, K, where)
    chosen, problem = assign(scene.clusters, templates)
    if problem:
        roles = ", ".join(f"objects.{r}.prompt" for r in templates)
        raise InputError(
            where, f"cannot tell the objects apart: {problem}; give a prompt ({roles} in spot.yaml)"
        )
    return {role: _registered(scene, templates[role], match, "auto") for role, (_, match) in chosen.items()}


def detect_prompted(
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    prompt: dict,
    template: ObjectTemplate | None,
    where,
) -> Detection:
    """The object under a box or point prompt (pixels of this frame): the 3-D cluster it covers,
    refined by the mesh when there is one (a touching hand is cut away), else by GrabCut."""
    scene = table_scene(rgb, depth, K, where)
    candidates = _prompted_clusters(scene.clusters, prompt, depth.shape)
    if not candidates:
        raise InputError(where, f"the prompt {prompt} covers nothing standing on the table")
    if template is not None:  # the mesh decides among what the prompt covers (a hand, a neighbour)
        match = min((register(c, template) for c in candidates), key=lambda m: m.cost)
        detection = _registered(scene, template, match, "prompt")
        if "box" in prompt:  # the user's box bounds the object: nothing of it lies far outside
            detection.mask &= _grown_box(prompt["box"], depth.shape, 3)
            detection.box = mask_box(detection.mask) if detection.mask.any() else detection.box
        return detection
    cluster = candidates[0]
    mask = grabcut(rgb, cluster.pixels, _prompt_box(prompt, cluster))
    return Detection(mask, mask_box(mask), 1.0, "prompt")


def _registered(scene: TableScene, template: ObjectTemplate, match: Match, method: str) -> Detection:
    """The mask of the posed mesh where it is not hidden, joined with the points that lie on it
    (in any cluster: depth edges can split one object in two)."""
    X_CO = scene.X_CTab @ match.X_TabO
    h, w = scene.depth.shape
    rendered = MeshRenderer(template.mesh).depth(scene.K, X_CO, (w, h))
    in_front = (scene.depth > 0) & (scene.depth < rendered - 0.015)  # a hand, another object
    mask = (rendered > 0) & ~in_front
    X_OTab = invert(match.X_TabO)
    for cluster in scene.clusters:
        points_O = transform_points(X_OTab, cluster.points_Tab) - [0.0, 0.0, template.base_z]
        on_mesh = template.tree.query(points_O)[0] < cluster.tolerance
        mask[cluster.uv[on_mesh, 1], cluster.uv[on_mesh, 0]] = True
    if not mask.any():
        raise InputError(None, f"the {template.name} registered where nothing of it is visible")
    return Detection(mask, mask_box(mask), float(np.clip(1.0 - match.cost, 0.0, 1.0)), method, X_CO)


def _prompted_clusters(clusters: list[Cluster], prompt: dict, shape: tuple[int, int]) -> list[Cluster]:
    """The clusters a prompt touches, the likeliest first (most inside a box, nearest a point)."""
    if "box" in prompt:
        x0, y0, x1, y1 = prompt["box"]
        inside = np.zeros(shape, bool)
        inside[max(int(y0), 0) : int(y1) + 1, max(int(x0), 0) : int(x1) + 1] = True
        scored = [(np.sum(c.pixels & inside) / np.sum(c.pixels | inside), c) for c in clusters]
        scored = [(s, c) for s, c in scored if s > 0.05]
    else:
        u, v = prompt["point"]
        scored = [(-float(np.min(np.hypot(c.uv[:, 0] - u, c.uv[:, 1] - v))), c) for c in clusters]
        scored = [(s, c) for s, c in scored if s > -8]
    return [c for _, c in sorted(scored, key=lambda sc: -sc[0])]


def _grown_box(box: list[float], shape: tuple[int, int], pad: int) -> np.ndarray:
    inside = np.zeros(shape, bool)
    x0, y0, x1, y1 = (round(v) for v in box)
    inside[max(y0 - pad, 0) : y1 + pad + 1, max(x0 - pad, 0) : x1 + pad + 1] = True
    return inside


def _prompt_box(prompt: dict, cluster: Cluster) -> tuple[int, int, int, int]:
    return tuple(round(v) for v in prompt["box"]) if "box" in prompt else cluster.box


def grabcut(
    rgb: np.ndarray, seed: np.ndarray, box: tuple[int, int, int, int], iterations: int = 4
) -> np.ndarray:
    """Colour refinement of a depth mask: GrabCut with the mask as probable foreground, its core as
    sure foreground and everything outside the (grown) box as background."""
    h, w = seed.shape
    x0, y0, x1, y1 = box
    pad = max(4, (x1 - x0) // 8)
    labels = np.full((h, w), cv2.GC_BGD, np.uint8)
    labels[max(y0 - pad, 0) : y1 + pad + 1, max(x0 - pad, 0) : x1 + pad + 1] = cv2.GC_PR_BGD
    labels[seed] = cv2.GC_PR_FGD
    core = cv2.erode(seed.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    labels[core] = cv2.GC_FGD
    if not core.any():
        return seed
    background, foreground = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.grabCut(
        cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
        labels,
        None,
        background,
        foreground,
        iterations,
        cv2.GC_INIT_WITH_MASK,
    )
    return (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)


def redetect(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, template: ObjectTemplate) -> Detection | None:
    """Find one object again in a later frame (for a tracker that lost it): the cluster its mesh
    fits best, or None when nothing on the table looks like it."""
    scene = table_scene(rgb, depth, K, None)
    if not scene.clusters:
        return None
    match = min((register(c, template) for c in scene.clusters), key=lambda m: m.cost)
    return _registered(scene, template, match, "redetect") if match.cost < 1.2 else None
