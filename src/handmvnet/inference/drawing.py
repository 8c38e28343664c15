"""Drawing 2D hand skeletons and rendering a mesh over an image (OpenCV; no GPU needed)."""

from __future__ import annotations

import cv2
import numpy as np

from ..skeleton import PARENTS

#: one colour per finger (RGB): thumb, index, middle, ring, little
FINGER_COLORS = [(255, 80, 80), (255, 200, 0), (80, 220, 80), (0, 180, 255), (200, 80, 255)]


def _finger_of(j: int) -> int:
    return (j - 1) // 4 if j > 0 else 0


def draw_skeleton(image: np.ndarray, joints_2d: np.ndarray, color: tuple[int, int, int] | None = None,
                  thickness: int = 2, radius: int | None = None) -> np.ndarray:
    """Draw 21 MANO21 joints (J, 2) image px (pixel centres at integers) with their bones, in place.

    ``color`` None colours each finger differently. Non-finite joints are skipped. Returns ``image``.
    """
    pts = np.asarray(joints_2d, np.float64)
    r = radius if radius is not None else max(1, thickness + 1)
    shift = 4  # sub-pixel drawing
    scale = 1 << shift

    def p(j: int) -> tuple[int, int]:
        return int(round(pts[j, 0] * scale)), int(round(pts[j, 1] * scale))

    ok = np.isfinite(pts).all(-1) & (np.abs(pts) < 1e6).all(-1)
    for j in range(1, len(pts)):
        parent = PARENTS[j]
        if ok[j] and ok[parent]:
            c = color or FINGER_COLORS[_finger_of(j)]
            cv2.line(image, p(parent), p(j), c, thickness, cv2.LINE_AA, shift)
    for j in range(len(pts)):
        if ok[j]:
            c = color or (FINGER_COLORS[_finger_of(j)] if j else (255, 255, 255))
            cv2.circle(image, p(j), r * scale, c, -1, cv2.LINE_AA, shift)
    return image


def render_mesh_overlay(image: np.ndarray, vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray,
                        dist: np.ndarray | None = None, color: tuple[int, int, int] = (170, 190, 255),
                        alpha: float = 0.6) -> np.ndarray:
    """Blend a flat-shaded mesh over ``image`` (H, W, 3) RGB uint8, in place; returns it.

    ``vertices_cam`` (N, 3) metres in this camera's frame (OpenCV axes), ``faces`` (F, 3), ``K`` (3, 3),
    ``dist`` (5,) OpenCV distortion or None (vertices are projected like the 2D joints, with distortion).
    Faces are filled with ``cv2.fillConvexPoly`` from far to near (painter's algorithm), shaded by the
    angle between their normal and the viewing ray; faces behind the camera are dropped.
    """
    v = np.asarray(vertices_cam, np.float64)
    f = np.asarray(faces, np.int64)
    if len(v) == 0 or len(f) == 0:
        return image
    z = v[:, 2]
    if dist is not None and np.any(dist):
        import torch

        from ..geometry.projection import project_points

        safe = np.where(z[:, None] > 1e-3, v, [0.0, 0.0, 1.0])
        uv = project_points(torch.from_numpy(safe), torch.as_tensor(K, dtype=torch.float64),
                            torch.as_tensor(dist, dtype=torch.float64)).numpy()
    else:
        uv = (v[:, :2] / np.clip(z, 1e-6, None)[:, None]) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    tri = v[f]  # (F, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True).clip(1e-12)
    centre = tri.mean(1)
    ray = centre / np.linalg.norm(centre, axis=-1, keepdims=True).clip(1e-12)
    shade = np.abs((normal * ray).sum(-1))
    keep = (z[f] > 1e-3).all(-1)
    order = np.argsort(-centre[:, 2])
    layer = image.copy()
    mask = np.zeros(image.shape[:2], np.uint8)
    base = np.asarray(color, np.float64)
    scale = 16
    for i in order:
        if not keep[i]:
            continue
        poly = np.round(uv[f[i]] * scale).astype(np.int32)
        c = tuple(int(x) for x in (base * (0.35 + 0.65 * shade[i])).clip(0, 255))
        cv2.fillConvexPoly(layer, poly, c, cv2.LINE_AA, 4)
        cv2.fillConvexPoly(mask, poly, 255, cv2.LINE_8, 4)
    m = (mask > 0)[..., None]
    blended = (image * (1 - alpha) + layer * alpha).astype(np.uint8)
    image[:] = np.where(m, blended, image)
    return image
