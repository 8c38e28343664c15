"""Random rigs and hand-sized point clouds for the geometry tests (numpy; no code under test used)."""

from __future__ import annotations

import numpy as np

from handmvnet.geometry import Camera, CameraRig


def look_at(centre: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """cam_from_world (4, 4) of a camera at ``centre`` looking at ``target`` with a random roll."""
    z = target - centre
    z = z / np.linalg.norm(z)
    up = rng.normal(size=3)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ centre
    return m


def random_dist(rng: np.random.Generator) -> tuple[float, ...]:
    """Distortion of realistic magnitude (k1, k2, p1, p2, k3)."""
    return (rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1), rng.uniform(-2e-3, 2e-3),
            rng.uniform(-2e-3, 2e-3), rng.uniform(-0.05, 0.05))


def random_rig(rng: np.random.Generator, views: int, distortion: bool = True) -> CameraRig:
    """Cameras 0.4–0.8 m from the origin, looking at a point near it, random intrinsics."""
    cams = []
    for v in range(views):
        d = rng.normal(size=3)
        centre = d / np.linalg.norm(d) * rng.uniform(0.4, 0.8)
        m = look_at(centre, rng.normal(0, 0.02, 3), rng)
        w, h = (640, 480) if v % 2 else (1280, 720)
        f = rng.uniform(500, 1000)
        cams.append(Camera(f"cam{v}", w, h, f, f * rng.uniform(0.98, 1.02), w / 2 + rng.uniform(-20, 20),
                           h / 2 + rng.uniform(-20, 20), random_dist(rng) if distortion else (0.0,) * 5, m))
    return CameraRig(cams)


def hand_points(rng: np.random.Generator, n: int = 21, *batch: int) -> np.ndarray:
    """Points (*batch, n, 3) within ~0.1 m of the origin (a hand-sized cloud)."""
    return rng.uniform(-0.08, 0.08, (*batch, n, 3))


def cv_project(points: np.ndarray, camera: Camera) -> np.ndarray:
    """cv2.projectPoints of world points (N, 3) into ``camera``: (N, 2)."""
    import cv2

    rvec, _ = cv2.Rodrigues(camera.cam_from_world[:3, :3])
    out, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, camera.cam_from_world[:3, 3], camera.K,
                               np.array(camera.dist))
    return out[:, 0]


#: An aniposelib calibration (translations in mm; [cam_10] tests numeric section order).
ANIPOSE = """\
[cam_0]
name = "left"
size = [ 1280, 1024,]
matrix = [ [ 1200.5, 0.0, 640.25,], [ 0.0, 1201.0, 512.5,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.21, 0.05, 0.001, -0.0005,]
rotation = [ 0.1, -0.2, 0.3,]
translation = [ 100.0, -50.0, 900.0,]

[cam_10]
name = "ten"
size = [ 640, 480,]
matrix = [ [ 500.0, 0.0, 320.0,], [ 0.0, 500.0, 240.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ 0.0, 0.0, 0.0, 0.0, 0.0,]
rotation = [ 0.0, 1.5, 0.0,]
translation = [ 0.0, 0.0, 0.0,]

[cam_2]
name = "right"
size = [ 1280, 1024,]
matrix = [ [ 1190.0, 0.0, 630.0,], [ 0.0, 1189.0, 500.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.2, 0.04, 0.0, 0.0, 0.01,]
rotation = [ -0.5, 0.4, 0.05,]
translation = [ -300.0, 20.0, 950.0,]

[metadata]
adjusted = false
error = 0.31
"""
