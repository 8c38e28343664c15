"""Shared helpers for the dataset-adapter tests: a synthetic hand seen by synthetic cameras.

Everything here is an independent reference (plain NumPy / OpenCV), not the code under test.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

# Middle-finger direction is +y in the hand frame; wrist → middle MCP = 0.09 m.
_MCP = {  # finger: (MCP position, direction of the finger)
    "thumb": ((0.025, 0.025, 0.0), (0.7, 0.7, 0.0)),
    "index": ((0.022, 0.085, 0.0), (0.1, 1.0, 0.0)),
    "middle": ((0.0, 0.09, 0.0), (0.0, 1.0, 0.0)),
    "ring": ((-0.02, 0.085, 0.0), (-0.1, 1.0, 0.0)),
    "little": ((-0.038, 0.075, 0.0), (-0.25, 1.0, 0.0)),
}
_SEGMENTS = {"thumb": (0.035, 0.03, 0.028), "index": (0.04, 0.025, 0.022), "middle": (0.045, 0.028, 0.024),
             "ring": (0.042, 0.026, 0.022), "little": (0.032, 0.02, 0.02)}


def hand_joints_local() -> np.ndarray:
    """(21, 3) MANO21 joints of a flat right hand, metres, hand frame (wrist at the origin)."""
    out = [np.zeros(3)]
    for finger in ("thumb", "index", "middle", "ring", "little"):
        mcp, d = np.array(_MCP[finger][0]), np.array(_MCP[finger][1], float)
        d /= np.linalg.norm(d)
        p = mcp.copy()
        out.append(p.copy())
        for seg in _SEGMENTS[finger]:
            d = d + np.array([0.0, 0.0, 0.15])  # curl a little out of plane
            d /= np.linalg.norm(d)
            p = p + seg * d
            out.append(p.copy())
    return np.stack(out)


def rot(axis_angle) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis_angle, np.float64).reshape(3, 1))[0]


def posed_hand(rng: np.random.Generator, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(21, 3) joints: the local hand randomly rotated, wrist near ``centre`` (world, metres)."""
    r = rot(rng.normal(size=3))
    return hand_joints_local() @ r.T + np.asarray(centre) + rng.uniform(-0.02, 0.02, 3)


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, -1.0, 0.0)) -> np.ndarray:
    """(4, 4) cam_from_world of an OpenCV camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(x, np.float64) for x in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(np.array([1.0, 0, 0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = -r @ eye
    return t


def ring_cameras(v: int, radius: float = 0.6, target=(0.0, 0.0, 0.0), seed: int = 1) -> np.ndarray:
    """(V, 4, 4) cam_from_world of V cameras on a ring around ``target``, all looking at it."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(v):
        a = 2 * np.pi * i / v + rng.uniform(-0.2, 0.2)
        eye = np.array(target) + radius * np.array([np.sin(a), rng.uniform(-0.3, 0.3), -np.cos(a)])
        cams.append(look_at(eye, target))
    return np.stack(cams)


def intrinsics(w: int = 640, h: int = 480, f: float = 600.0, jitter: float = 0.0,
               seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.array([[f + rng.uniform(-jitter, jitter), 0, w / 2 + rng.uniform(-jitter, jitter)],
                     [0, f + rng.uniform(-jitter, jitter), h / 2 + rng.uniform(-jitter, jitter)],
                     [0, 0, 1]])


def transform(a_from_b: np.ndarray, pts: np.ndarray) -> np.ndarray:
    return pts @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def project(k: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    """Reference pinhole projection via cv2.projectPoints (no distortion)."""
    out, _ = cv2.projectPoints(pts_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, None)
    return out.reshape(-1, 2)


def project_dist(k: np.ndarray, dist: np.ndarray, pts_cam: np.ndarray) -> np.ndarray:
    out, _ = cv2.projectPoints(pts_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k, dist)
    return out.reshape(-1, 2)


def image(w: int = 640, h: int = 480, seed: int = 0, points: np.ndarray | None = None) -> np.ndarray:
    """A smooth random RGB image (uint8, (h, w, 3)), with white dots at ``points`` (N, 2) if given."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, size=(max(h // 16, 2), max(w // 16, 2), 3), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    if points is not None:
        for x, y in points:
            cv2.circle(img, (int(round(x)), int(round(y))), 2, (255, 255, 255), -1)
    return img


def write_jpeg(path: Path, img: np.ndarray, quality: int = 90) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    path.write_bytes(buf.tobytes())


def jpeg_bytes(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def inv(t: np.ndarray) -> np.ndarray:
    return np.linalg.inv(t)


def reprojection_px(sample: dict, joints_key: str = "joints_ref") -> np.ndarray:
    """(V, 21) distance between the 2D labels and joints_ref projected through cam_from_ref and K."""
    out = []
    for v in range(len(sample["intrinsics"])):
        pc = transform(np.asarray(sample["cam_from_ref"][v], np.float64),
                       np.asarray(sample[joints_key], np.float64))
        p = project_dist(np.asarray(sample["intrinsics"][v], np.float64),
                         np.asarray(sample["dist"][v], np.float64), pc)
        out.append(np.linalg.norm(p - np.asarray(sample["joints_2d"][v], np.float64), axis=-1))
    return np.stack(out)


def middle_mcp_bone(joints: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(joints)[9] - np.asarray(joints)[0]))


class EvilPickle:
    """Unpickling this runs ``os.system`` (only if a loader lets it): creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))
