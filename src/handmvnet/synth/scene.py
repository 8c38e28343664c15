r"""Random scene content: lights, skin and object materials, occluders, a table, backgrounds, sensor effects.

Every function takes a ``numpy.random.Generator`` and draws everything it needs from it, so a sample's
scene is a pure function of its generator. Colours are linear RGB in [0, 1] (the shader applies the
display gamma); images are uint8 (H, W, 3) RGB.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import trimesh

from .renderer import BACKDROP_ID, OCCLUDER_ID, Lighting, Material, MeshObject

#: Linear diffuse skin albedos (RGB) from very light to very dark, the order of measured skin
#: reflectance (≈ 0.6 / 0.45 / 0.37 at red / green / blue for light skin, ≈ 0.13 / 0.07 / 0.045 for very
#: dark skin); a hand's tone is interpolated between neighbours and jittered.
SKIN_ALBEDO = np.array([
    [0.62, 0.46, 0.38], [0.55, 0.38, 0.29], [0.45, 0.29, 0.20], [0.33, 0.20, 0.13], [0.22, 0.12, 0.075],
    [0.13, 0.07, 0.045],
])  # fmt: skip
#: Palm albedo the palmar side tends towards (palms carry little melanin), and how far, per tone.
PALM_ALBEDO = np.array([0.58, 0.39, 0.32])
PALM_MIX = np.array([0.15, 0.2, 0.3, 0.4, 0.45, 0.5])
#: Approximate linear RGB of light sources by colour temperature (K), green = 1.
LIGHT_TEMPERATURES = np.array([2700.0, 3500.0, 4500.0, 5500.0, 6500.0, 7500.0])
LIGHT_RGB = np.array([[2.04, 1.0, 0.27], [1.70, 1.0, 0.49], [1.36, 1.0, 0.72], [1.17, 1.0, 0.90],
                      [1.05, 1.0, 1.03], [0.97, 1.0, 1.15]])


def linear(display_rgb: np.ndarray) -> np.ndarray:
    """Display (gamma ≈ 2, as the shader writes) RGB → linear RGB."""
    return np.asarray(display_rgb, np.float64) ** 2


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------------------------ lights / materials
def light_color(kelvin: float) -> np.ndarray:
    """Linear RGB (3,) of a light of colour temperature ``kelvin`` at unit luminance-ish (green = 1)."""
    rgb = np.array([np.interp(kelvin, LIGHT_TEMPERATURES, LIGHT_RGB[:, c]) for c in range(3)])
    return rgb / (0.3 * rgb[0] + 0.59 * rgb[1] + 0.11 * rgb[2])


def sample_lighting(rng: np.random.Generator, up: np.ndarray | None = None) -> Lighting:
    """A key light and 0–2 fill lights, mostly from above, each with a colour temperature (one scene:
    either warm indoor 2700–4000 K or neutral / daylight 4500–7000 K, ±300 K per lamp) and an angular
    size for its soft shadows (0.01–0.12 rad), plus an ambient term (0.1–0.35, the sky and bounce light,
    tinted like the lamps). The total is at most 1.1, so lit surfaces keep their colour."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, np.float64)
    base_k = rng.uniform(2700, 4000) if rng.random() < 0.4 else rng.uniform(4500, 7000)
    n = int(rng.integers(1, 4))
    dirs, cols, soft = [], [], []
    for i in range(n):
        d = _unit(rng.normal(size=3))
        d = _unit(d - up * (abs(d @ up) + rng.uniform(0.2, 1.0)))  # travelling downwards
        strength = rng.uniform(0.5, 0.9) if i == 0 else rng.uniform(0.1, 0.4)
        dirs.append(d)
        cols.append(strength * light_color(base_k + rng.uniform(-300, 300)))
        soft.append(rng.uniform(0.01, 0.12))
    cols = np.array(cols)
    ambient = rng.uniform(0.1, 0.35) * light_color(base_k + rng.uniform(0, 1500)) * rng.uniform(0.95, 1.05, 3)
    total = ambient.mean() + cols.mean(1).sum()
    limit = rng.uniform(0.8, 1.1)
    if total > limit:
        ambient, cols = ambient * (limit / total), cols * (limit / total)
    return Lighting(ambient=tuple(ambient), directions=np.array(dirs), colors=cols, softness=np.array(soft))


#: The display gamma of the rendered images (the shader writes sqrt of the linear colour): a linear
#: colour ratio r is r ** (1 / DISPLAY_GAMMA) between display values.
DISPLAY_GAMMA = 2.0


def tint(image: np.ndarray, lighting: Lighting) -> np.ndarray:
    """A background photo or pattern (H, W, 3) uint8 (display values) as the scene's lights colour it
    (their summed colour, brightest channel = 1, in display space): the camera's white balance then
    treats it like the rendered surfaces."""
    illum = np.asarray(lighting.colors).sum(0) + np.asarray(lighting.ambient)
    g = (illum / max(float(illum.max()), 1e-6)) ** (1.0 / DISPLAY_GAMMA)
    return cv2.multiply(image, (float(g[0]), float(g[1]), float(g[2]), 0.0))


def white_balance(rng: np.random.Generator, lighting: Lighting) -> np.ndarray:
    """A camera's white-balance gains (3,) on display values for a scene: auto white balance estimates
    the illuminant (the lights' sum, linear) with a few per cent error and corrects 70–100 % of it,
    leaving warm scenes a bit warm as cameras do. The correction of a linear cast c is c ** −k in linear
    terms, so (c ** −k) ** (1 / :data:`DISPLAY_GAMMA`) on the display values it multiplies."""
    illum = np.asarray(lighting.colors).sum(0) + np.asarray(lighting.ambient)
    illum = illum / illum[1]
    est = illum * rng.normal(1.0, 0.03, 3)
    gains = est ** (-rng.uniform(0.7, 1.0) / DISPLAY_GAMMA)
    return gains / gains[1]


def sample_skin(rng: np.random.Generator, marks: np.ndarray | None = None, mirror: float = 1.0) -> Material:
    """A skin material: a measured-range albedo between very light and very dark, a lighter palm, mottled
    blotches, red-shifted wrap lighting (subsurface-like softness), varied specular (dry to oily skin),
    and the creases / nails of ``marks`` (:func:`handmvnet.synth.anatomy.bake_marks`) at a per-hand
    strength."""
    t = rng.uniform(0, len(SKIN_ALBEDO) - 1)
    i = min(int(t), len(SKIN_ALBEDO) - 2)
    f = t - i
    base = SKIN_ALBEDO[i] * (1 - f) + SKIN_ALBEDO[i + 1] * f
    base = np.clip(base * rng.uniform(0.92, 1.08) * rng.uniform(0.95, 1.05, 3), 0, 1)
    redder = np.clip(base * np.array([1.06, 0.88, 0.86]), 0, 1)  # blotches
    mix = (PALM_MIX[i] * (1 - f) + PALM_MIX[i + 1] * f) * rng.uniform(0.7, 1.2)
    palm = np.clip(base + mix * (PALM_ALBEDO - base), 0, 1)
    return Material(color=tuple(base), color2=tuple(redder), pattern="mottled",
                    tex_scale=float(rng.uniform(40, 140)), tex_strength=float(rng.uniform(0.08, 0.25)),
                    specular=float(rng.uniform(0.03, 0.25)), shininess=float(rng.uniform(8, 40)),
                    specular_variation=float(rng.uniform(0.2, 0.6)), wrap=float(rng.uniform(0.25, 0.6)),
                    seed=tuple(rng.uniform(0, 100, 3)), skin=marks is not None, color3=tuple(palm),
                    mirror=float(mirror), marks=marks, crease=float(rng.uniform(0.6, 1.3)),
                    realistic=True)


def sample_object_material(rng: np.random.Generator) -> Material:
    """A material for an occluder or table: random colours and a random procedural pattern."""
    grey = rng.uniform(0.15, 0.85)
    c1 = grey + rng.uniform(0.1, 0.9) * (rng.uniform(0.05, 0.95, 3) - grey)  # random saturation
    c2 = np.clip(c1 * rng.uniform(0.5, 1.2, 3), 0, 1) if rng.random() < 0.6 else rng.uniform(0.1, 0.9, 3)
    c1, c2 = linear(np.clip(c1, 0, 1)), linear(c2)
    pattern = str(rng.choice(["plain", "mottled", "checker", "stripes", "wood"],
                             p=[0.25, 0.25, 0.15, 0.2, 0.15]))
    return Material(color=tuple(c1), color2=tuple(c2), pattern=pattern, tex_scale=float(rng.uniform(8, 60)),
                    tex_strength=float(rng.uniform(0.0, 0.3)), specular=float(rng.uniform(0.0, 0.7)),
                    shininess=float(rng.uniform(5, 80)), specular_variation=float(rng.uniform(0, 0.4)),
                    wrap=0.0, seed=tuple(rng.uniform(0, 100, 3)))


# ------------------------------------------------------------------------------------------ geometry
def _transform(vertices: np.ndarray, rot: np.ndarray, centre: np.ndarray) -> np.ndarray:
    return vertices @ rot.T + centre


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    from .poses import random_rotation

    return random_rotation(rng)


def sample_occluders(rng: np.random.Generator, joints_world: np.ndarray, palm_normal_world: np.ndarray,
                     max_count: int = 3, probability: float = 0.6) -> list[MeshObject]:
    """0–``max_count`` spheres, boxes and cylinders near the hand.

    ``joints_world`` (21, 3) metres; ``palm_normal_world`` (3,). Half the objects sit in the grasp (in
    front of the palm, between fingertips and palm), the others beside a random joint.
    """
    if rng.random() > probability:
        return []
    out = []
    for _ in range(int(rng.integers(1, max_count + 1))):
        kind = str(rng.choice(["sphere", "box", "cylinder"]))
        if kind == "sphere":
            r = rng.uniform(0.015, 0.045)
            mesh = trimesh.creation.icosphere(subdivisions=2, radius=r)
            size = r
        elif kind == "box":
            ext = rng.uniform(0.02, 0.09, 3)
            mesh = trimesh.creation.box(extents=ext)
            size = ext.min() / 2
        else:
            r, h = rng.uniform(0.012, 0.04), rng.uniform(0.05, 0.2)
            mesh = trimesh.creation.cylinder(radius=r, height=h, sections=20)
            size = r
        if rng.random() < 0.5:  # in the grasp: in front of the palm, towards the fingertips
            palm_centre = joints_world[[0, 5, 9, 13, 17]].mean(0)
            tips = joints_world[[4, 8, 12, 16, 20]].mean(0)
            centre = 0.5 * palm_centre + 0.5 * tips + palm_normal_world * (size + rng.uniform(0.005, 0.03))
        else:
            j = joints_world[int(rng.integers(0, 21))]
            centre = j + _unit(rng.normal(size=3)) * (size + rng.uniform(0.01, 0.05))
        vertices = _transform(np.asarray(mesh.vertices), _random_rotation(rng), centre)
        out.append(MeshObject(vertices, np.asarray(mesh.faces), sample_object_material(rng), OCCLUDER_ID,
                              object_coords=np.asarray(mesh.vertices)))
    return out


def standing_object(rng: np.random.Generator, table: MeshObject, joints_world: np.ndarray) -> MeshObject:
    """A box, cylinder or mug-sized can standing upright on the table 6–20 cm from the hand (its base on
    the table plane), so it may hide the hand from some cameras the way real clutter does."""
    height = float(table.vertices[0, 2])
    kind = str(rng.choice(["box", "cylinder"]))
    if kind == "box":
        ext = np.array([rng.uniform(0.04, 0.12), rng.uniform(0.04, 0.12), rng.uniform(0.05, 0.25)])
        mesh = trimesh.creation.box(extents=ext)
        top = ext[2]
    else:
        r, top = rng.uniform(0.025, 0.05), rng.uniform(0.06, 0.22)
        mesh = trimesh.creation.cylinder(radius=r, height=top, sections=32)
    ang = rng.uniform(0, 2 * np.pi)
    where = joints_world.mean(0)[:2] + rng.uniform(0.06, 0.2) * np.array([np.cos(ang), np.sin(ang)])
    spin = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(spin), -np.sin(spin), 0], [np.sin(spin), np.cos(spin), 0], [0, 0, 1.0]])
    verts = np.asarray(mesh.vertices) @ rot.T + np.array([where[0], where[1], height + top / 2])
    return MeshObject(verts, np.asarray(mesh.faces), sample_object_material(rng), OCCLUDER_ID,
                      object_coords=np.asarray(mesh.vertices))


def object_spheres(obj: MeshObject, count: int = 4) -> np.ndarray:
    """A few occluder spheres (count, 4) summarising an object mesh (along its longest extent)."""
    v = np.asarray(obj.vertices, np.float64)
    c = v.mean(0)
    u, sv, vt = np.linalg.svd(v - c, full_matrices=False)
    axis = vt[0]
    t = (v - c) @ axis
    half = float(np.ptp(t)) / 2
    radius = float(np.sqrt(max(sv[1] ** 2 / len(v) * 2, 1e-8)))  # ~ the extent across the long axis
    centres = c + np.linspace(-0.6, 0.6, count)[:, None] * half * axis
    return np.concatenate([centres, np.full((count, 1), radius)], 1)


def table_plane(rng: np.random.Generator, height: float, half_size: float = 1.5,
                centre: np.ndarray | None = None) -> MeshObject:
    """A textured horizontal square (the table) at world z = ``height`` around ``centre`` (x, y), on a
    grid that is fine (≈ 5 mm) under the hand and coarse far away, so that per-vertex ambient occlusion
    can draw the contact shadow (29 × 29 vertices: half of the 28 intervals lie within 10 cm of the
    centre; small triangles are what a CPU rasteriser pays for)."""
    cx, cy = (0.0, 0.0) if centre is None else (float(centre[0]), float(centre[1]))
    u = np.linspace(-1.0, 1.0, 29)
    g = half_size * np.sinh(5.5 * u) / np.sinh(5.5)
    xx, yy = np.meshgrid(g + cx, g + cy)
    n = len(g) - 1
    v = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, height)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    normals = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    return MeshObject(v, faces, table_material(rng), BACKDROP_ID, normals=normals, casts_shadow=False)


#: Table tops (display RGB of the two pattern colours, pattern, pattern cycles per metre, specular):
#: wood, light wood, white / grey laminate, a dark desk mat, a grey lab bench, a cloth. The woods and the
#: cloth are natural, greyish finishes (oiled oak or walnut, birch, unbleached linen): an orange stain
#: of the chroma of skin under the hand made a fifth of the views a skin-on-skin picture (measured with
#: the realism meter: MediaPipe found 50 % of those views, 80 % of the others). Grain lines are 1–2.5 cm
#: apart, as on a plank (5–12 cm looked like sand dunes), and faint: 40 % (in linear light) of the
#: contrast they first had, which read as corrugated board from a camera's distance.
TABLE_KINDS = (
    ((0.46, 0.37, 0.30), (0.419, 0.334, 0.268), "grain", (40.0, 100.0), (0.05, 0.25)),
    ((0.72, 0.65, 0.56), (0.668, 0.598, 0.512), "grain", (40.0, 100.0), (0.05, 0.2)),
    ((0.86, 0.86, 0.84), (0.80, 0.80, 0.78), "mottled", (8.0, 30.0), (0.05, 0.3)),
    ((0.20, 0.21, 0.22), (0.16, 0.17, 0.18), "mottled", (10.0, 40.0), (0.0, 0.1)),
    ((0.55, 0.57, 0.58), (0.50, 0.52, 0.53), "plain", (5.0, 10.0), (0.1, 0.35)),
    ((0.57, 0.55, 0.51), (0.48, 0.46, 0.43), "mottled", (40.0, 120.0), (0.0, 0.05)),
)


def table_material(rng: np.random.Generator) -> Material:
    """A table top of a kind in :data:`TABLE_KINDS`, its colours jittered (brightness ±25 %, hue a little):
    the muted surfaces hands are captured on, not a random pattern."""
    c1, c2, pattern, scale, spec = TABLE_KINDS[int(rng.integers(0, len(TABLE_KINDS)))]
    jitter = rng.uniform(0.75, 1.25) * rng.uniform(0.94, 1.06, 3)
    c1 = linear(np.clip(np.array(c1) * jitter, 0, 1))
    c2 = linear(np.clip(np.array(c2) * jitter, 0, 1))
    return Material(color=tuple(c1), color2=tuple(c2), pattern=pattern,
                    tex_scale=float(rng.uniform(*scale)), tex_strength=0.0,
                    specular=float(rng.uniform(*spec)), shininess=float(rng.uniform(10, 60)),
                    specular_variation=0.0, wrap=0.0, seed=tuple(rng.uniform(0, 100, 3)),
                    detail=False)  # it fills much of the image: keep its shading cheap


# ------------------------------------------------------------------------------------ hand and forearm
def sample_wrist_bend(rng: np.random.Generator) -> tuple[float, float]:
    """Wrist flexion (−0.6 … 0.6 rad, negative = extension) and deviation (−0.25 … 0.35 rad)."""
    return float(rng.uniform(-0.6, 0.6)), float(rng.uniform(-0.25, 0.35))


def choose_forearm_bend(rng: np.random.Generator, rotation: np.ndarray, wrist: np.ndarray,
                        camera_centres: np.ndarray, side: str, tries: int = 6) -> np.ndarray:
    """The wrist bend (3, 3) of the best of ``tries`` random bends: the forearm should not point at a
    camera (it would hide the hand from it) and should point up as little as the hand allows (arms come
    from below or the side, and from above only to a hand reaching down).

    ``rotation`` (3, 3) the hand's global rotation, ``wrist`` (3,) and ``camera_centres`` (V, 3) world.
    """
    from .anatomy import wrist_bend

    best, best_score = None, np.inf
    to_cams = camera_centres - wrist
    to_cams = to_cams / np.linalg.norm(to_cams, axis=1, keepdims=True)
    for _ in range(tries):
        bend = wrist_bend(*sample_wrist_bend(rng))
        axis = forearm_axis(rotation, bend, side)  # elbow-wards
        score = float(np.max(to_cams @ axis)) + 0.5 * max(float(axis[2]), 0.0)
        if score < best_score:
            best, best_score = bend, score
    return best


def _arm_mirror(side: str) -> np.ndarray:
    """(3, 3): the mirror that makes the right template's forearm a left one (x → −x, as
    :func:`~handmvnet.synth.anatomy.pose_forearm` does), or the identity."""
    return np.diag([-1.0, 1.0, 1.0]) if side == "left" else np.eye(3)


def forearm_axis(rotation: np.ndarray, bend: np.ndarray, side: str) -> np.ndarray:
    """World direction(s) (..., 3) from the wrist towards the elbow of a hand with global ``rotation``
    (..., 3, 3) and wrist ``bend`` (3, 3) or (..., 3, 3) (:func:`~handmvnet.synth.anatomy.pose_forearm`)."""
    local = np.einsum("ij,...jk,k->...i", _arm_mirror(side), np.asarray(bend, np.float64),
                      np.array([-1.0, 0.0, 0.0]))
    return np.einsum("...ij,...j->...i", np.asarray(rotation, np.float64), local)


#: A moving hand's forearm takes this share of the hand's swing away from the direction it had at the
#: sequence's start; the wrist bends to take the rest (:func:`following_bend`).
ARM_SHARE = 0.5
#: The most the wrist turns the forearm back towards that direction (radians): with the drawn bend's
#: own ≤ 0.6 rad flexion and ≤ 0.35 deviation the arm stays well within 90° of the hand's axis.
WRIST_TAKES = 0.8
#: The wrist's range while it moves: flexion (negative = extension) and deviation, radians (about
#: 70 % of the active range, 80° flexion, 70° extension, 20° radial and 30° ulnar deviation).
WRIST_RANGE = ((-0.9, 1.0), (-0.3, 0.45))


def following_bend(rotation: np.ndarray, rotation0: np.ndarray, bend0: np.ndarray, side: str,
                   share: float = ARM_SHARE) -> np.ndarray:
    """The wrist bend (3, 3) of a moving hand at global ``rotation`` (3, 3) whose forearm had the bend
    ``bend0`` (3, 3) at ``rotation0``. A hand that turns drags its forearm only part of the way: a
    real arm turns about its own axis (pronation) at no cost to its direction, and the wrist flexes and
    deviates before the elbow and shoulder move. Of the angle the hand's turn would swing a rigidly
    carried forearm by, the wrist takes back (1 − ``share``), at most :data:`WRIST_TAKES` and within
    :data:`WRIST_RANGE`; the forearm swings the rest. Continuous in ``rotation`` but where the hand has
    turned its rigidly carried forearm right round (180°)."""
    from ..geometry.rotations import rotvec_to_matrix
    from .anatomy import wrist_bend

    a0, a = forearm_axis(rotation0, bend0, side), forearm_axis(rotation, bend0, side)
    axis = np.cross(a, a0)
    sin = float(np.linalg.norm(axis))
    if sin < 1e-9:
        return np.asarray(bend0, np.float64)
    back = min((1.0 - share) * float(np.arctan2(sin, a @ a0)), WRIST_TAKES)
    target = rotvec_to_matrix(axis / sin * back) @ a
    u = _arm_mirror(side) @ np.asarray(rotation, np.float64).T @ target  # = bend @ (−1, 0, 0), template
    flexion = float(np.arcsin(np.clip(u[1], -1.0, 1.0)))
    deviation = float(np.arctan2(u[2], -u[0]))
    return wrist_bend(float(np.clip(flexion, *WRIST_RANGE[0])), float(np.clip(deviation, *WRIST_RANGE[1])))


def arm_heading(axes: np.ndarray, away: np.ndarray) -> np.ndarray:
    """The horizontal direction (3,) the arm of a moving hand runs in where it lies on a table
    (:func:`~handmvnet.synth.anatomy.rest_on_plane`'s ``heading``): the mean horizontal part of the
    forearm's directions ``axes`` (T, 3) (:func:`forearm_axis`) over the sequence; ``away`` (3,), the
    horizontal direction from the cameras to the hand (where the body is), for an arm that points
    straight down throughout."""
    mean = np.asarray(axes, np.float64)[:, :2].mean(0)
    if np.linalg.norm(mean) < 0.05:
        mean = np.asarray(away, np.float64)[:2]
        if np.linalg.norm(mean) < 1e-6:
            mean = np.array([1.0, 0.0])
    return np.array([*(mean / np.linalg.norm(mean)), 0.0])


def dress_hand(verts: np.ndarray, faces: np.ndarray, rest_vertices: np.ndarray, joints: np.ndarray,
               rotation: np.ndarray, skin: Material, side: str, bend: np.ndarray,
               forearm: tuple[np.ndarray, np.ndarray], scale: float = 1.0) -> list[MeshObject]:
    """The hand mesh and its forearm as MeshObjects (same skin; the forearm has id ARM_ID).

    ``verts`` (N, 3) / ``joints`` (21, 3) world metres; ``rest_vertices`` (N, 3) the template's (texture
    coordinates); ``rotation`` (3, 3) the hand's global rotation; ``forearm`` = :func:`anatomy.forearm_rest`
    (right template frame); ``scale`` the hand's size relative to the template.
    """
    from .anatomy import forearm_faces, pose_forearm
    from .renderer import ARM_ID, HAND_ID

    rest, arm_faces = forearm
    arm = pose_forearm(rest, bend, rotation, joints[0], scale, side)
    coords = rest * (np.array([-1.0, 1.0, 1.0]) if side == "left" else 1.0)
    # the arm's skin without the marks volume: it lies beyond the volume but for the first centimetres,
    # and skipping the lookup saves a texture fetch on every arm pixel
    arm_skin = replace(skin, marks=None)
    return [MeshObject(verts, faces, skin, HAND_ID, object_coords=rest_vertices),
            MeshObject(arm, forearm_faces(arm_faces, side), arm_skin, ARM_ID, object_coords=coords)]


#: Where a sleeve's cuff ends (``handmvnet synth --sleeves P``): the first forearm section it covers
#: (:data:`~handmvnet.synth.anatomy.FOREARM_SECTIONS`: 3, 5, 8 or 12 cm behind the wrist joint), the
#: ones nearest the wrist most often.
SLEEVE_CUFFS = (1, 2, 3, 4)
SLEEVE_CUFF_WEIGHTS = (0.35, 0.3, 0.2, 0.15)
#: Fabric colours (display RGB): black, navy, charcoal, mid grey, light grey, white, denim, olive,
#: maroon, camel, red, forest green, sky blue.
FABRIC_COLORS = np.array([
    [0.08, 0.08, 0.09], [0.10, 0.13, 0.25], [0.22, 0.22, 0.24], [0.45, 0.45, 0.46], [0.70, 0.70, 0.70],
    [0.90, 0.90, 0.88], [0.27, 0.36, 0.52], [0.33, 0.35, 0.20], [0.40, 0.10, 0.13], [0.69, 0.56, 0.40],
    [0.70, 0.13, 0.13], [0.13, 0.30, 0.18], [0.52, 0.66, 0.80],
])  # fmt: skip


@dataclass
class Sleeve:
    """A sleeve over the forearm from section ``cuff`` on, ``offset`` metres outside the skin (cloth
    thickness and looseness, at template scale), in fabric ``material``."""

    cuff: int
    offset: float
    material: Material


def sample_sleeve(rng: np.random.Generator, probability: float) -> Sleeve | None:
    """A sleeve with ``probability``, else None (a bare forearm); nothing is drawn from ``rng`` when the
    probability is 0, so renders without sleeves are those of a version without them."""
    if probability <= 0 or rng.random() >= probability:
        return None
    cuff = int(rng.choice(SLEEVE_CUFFS, p=SLEEVE_CUFF_WEIGHTS))
    base = np.clip(FABRIC_COLORS[rng.integers(len(FABRIC_COLORS))] * rng.uniform(0.85, 1.15, 3), 0, 1)
    weave = np.clip(base * rng.uniform(0.75, 1.0), 0, 1)
    pattern = str(rng.choice(["mottled", "plain", "stripes"], p=[0.6, 0.25, 0.15]))
    material = Material(color=tuple(linear(base)), color2=tuple(linear(weave)), pattern=pattern,
                        tex_scale=float(rng.uniform(60, 300)), tex_strength=float(rng.uniform(0.05, 0.25)),
                        specular=float(rng.uniform(0.0, 0.06)), shininess=float(rng.uniform(3, 10)),
                        specular_variation=0.2, wrap=float(rng.uniform(0.1, 0.3)),
                        seed=tuple(rng.uniform(0, 100, 3)))
    return Sleeve(cuff, float(rng.uniform(0.003, 0.008)), material)


def sleeve_mesh(arm: MeshObject, sleeve: Sleeve, scale: float = 1.0, floor: float | None = None
                ) -> MeshObject:
    """The sleeve over a forearm mesh from :func:`dress_hand` (posed, perhaps laid on a table): the arm's
    sections from ``sleeve.cuff`` on, pushed ``sleeve.offset · scale`` outwards, closed at the cuff by a
    ring down to the skin and at the far end; no lower than ``floor`` (a table's height) where given."""
    from .anatomy import FOREARM_RING, tube_faces, wound_outwards
    from .renderer import ARM_ID

    ring = FOREARM_RING
    rings = arm.vertices[:-1].reshape(-1, ring, 3)
    coords = np.asarray(arm.object_coords, np.float64)[:-1].reshape(-1, ring, 3)
    c = rings.mean(1, keepdims=True)
    d = rings - c
    radius = np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    grown = c + d * (1.0 + sleeve.offset * scale / radius)
    outer = grown[sleeve.cuff:]
    n = len(outer)
    verts = np.concatenate([outer.reshape(-1, 3), arm.vertices[-1:], rings[sleeve.cuff]])  # tube, cap, cuff
    uv = np.concatenate([coords[sleeve.cuff:].reshape(-1, 3), arm.object_coords[-1:], coords[sleeve.cuff]])
    if floor is not None:
        verts[:, 2] = np.maximum(verts[:, 2], floor + 0.0005)
    k = np.arange(ring)
    inner, k1 = n * ring + 1 + k, (k + 1) % ring  # the skin-side ring of the cuff, after the cap vertex
    cuff = np.stack([inner, inner[k1], k1, inner, k1, k], 1).reshape(-1, 3)  # the cuff's edge to the skin
    faces = np.concatenate([tube_faces(n, ring), cuff])
    return MeshObject(verts, wound_outwards(verts, faces, c[sleeve.cuff, 0]), sleeve.material, ARM_ID,
                      object_coords=uv)


def forearm_spheres(arm: MeshObject) -> np.ndarray:
    """Four occluder spheres (4, 4) along a forearm mesh from :func:`dress_hand`, from its second section
    to the last one within :data:`~handmvnet.synth.anatomy.ARM_AO_REACH` of the wrist."""
    from .anatomy import ARM_AO_REACH, FOREARM_RING, FOREARM_SECTIONS

    v = arm.vertices[:-1].reshape(-1, FOREARM_RING, 3)
    centres = v.mean(1)  # section centres, wrist → elbow
    last = int(np.flatnonzero(-FOREARM_SECTIONS[:, 0] <= ARM_AO_REACH + 1e-9)[-1])
    idx = np.linspace(1, last, 4).astype(int)
    radii = np.linalg.norm(v - centres[:, None], axis=-1).mean(1)
    return np.concatenate([centres[idx], radii[idx, None] * 0.9], 1)


def add_ambient_occlusion(objects: list[MeshObject], spheres: np.ndarray, plane_height: float | None) -> None:
    """Fill ``normals`` and ``ao`` of every object (in place) from occluder ``spheres`` (S, 4) and the
    support plane (:func:`handmvnet.synth.shading.sphere_ao`)."""
    from .renderer import vertex_normals
    from .shading import sphere_ao

    for obj in objects:
        if obj.normals is None:
            obj.normals = vertex_normals(obj.vertices, obj.faces)
        plane = plane_height if obj.object_id != BACKDROP_ID else None
        obj.ao = sphere_ao(obj.vertices, obj.normals, spheres, plane).astype(np.float32)


# ---------------------------------------------------------------------------------------- backgrounds
def _value_noise(rng: np.random.Generator, size: tuple[int, int], cells: int, channels: int) -> np.ndarray:
    w, h = size
    gw, gh = max(2, int(cells * w / max(w, h)) + 2), max(2, int(cells * h / max(w, h)) + 2)
    grid = rng.random((gh, gw, channels), dtype=np.float32)
    img = cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
    return img.reshape(h, w, channels)


def procedural_background(rng: np.random.Generator, size: tuple[int, int], detail: int = 4) -> np.ndarray:
    """A random (H, W, 3) uint8 background: a colour gradient plus multi-octave noise and blurry
    shapes (like out-of-focus clutter), sometimes stripes or a checkerboard.

    Drawn at 1/``detail`` of the resolution and upsampled (it is smooth anyway; the sensor noise adds
    the fine grain), which keeps it cheap next to the rendering.
    """
    w, h = size
    sw, sh = max(8, -(-w // detail)), max(8, -(-h // detail))
    small = (sw, sh)
    c0, c1 = rng.uniform(0.0, 0.8, 3).astype(np.float32), rng.uniform(0.0, 0.8, 3).astype(np.float32)
    ang = rng.uniform(0, 2 * np.pi)
    yy, xx = np.mgrid[0:sh, 0:sw].astype(np.float32)
    t = np.cos(ang) * xx / sw + np.sin(ang) * yy / sh
    t = (t - t.min()) / max(float(t.max() - t.min()), 1e-6)
    img = c0 + (c1 - c0) * t[..., None]
    amp = 0.5
    for cells in (4, 12, 40):
        img += (rng.uniform(0.05, 0.25) * amp) * (_value_noise(rng, small, cells, 3) - 0.5)
        amp *= 0.7
    style = rng.random()
    if style < 0.15:
        period = rng.uniform(8, 60) / detail
        ang = rng.uniform(0, np.pi)
        s = np.sin((np.cos(ang) * xx + np.sin(ang) * yy) * 2 * np.pi / period) > 0
        img = img * np.where(s, 1.0, rng.uniform(0.5, 0.9))[..., None].astype(np.float32)
    elif style < 0.25:
        period = rng.uniform(10, 80) / detail
        s = ((xx // period + yy // period) % 2) > 0
        img = img * np.where(s, 1.0, rng.uniform(0.4, 0.9))[..., None].astype(np.float32)
    shapes = np.zeros((sh, sw, 3), np.float32)
    alpha = np.zeros((sh, sw), np.float32)
    for _ in range(int(rng.integers(2, 9))):
        col = rng.uniform(0.0, 1.0, 3).astype(np.float32)
        centre = (int(rng.uniform(0, sw)), int(rng.uniform(0, sh)))
        layer = np.zeros((sh, sw), np.float32)
        half = (int(rng.uniform(0.03, 0.3) * sw) + 1, int(rng.uniform(0.03, 0.3) * sh) + 1)
        if rng.random() < 0.5:
            cv2.ellipse(layer, centre, half, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
        else:
            cv2.rectangle(layer, (centre[0] - half[0], centre[1] - half[1]),
                          (centre[0] + half[0], centre[1] + half[1]), 1.0, -1)
        shapes = shapes * (1 - layer[..., None]) + layer[..., None] * col
        alpha = np.maximum(alpha, layer)
    k = int(rng.uniform(0.005, 0.03) * max(sw, sh)) * 2 + 1
    shapes = cv2.GaussianBlur(shapes, (k, k), 0)
    alpha = cv2.GaussianBlur(alpha, (k, k), 0)[..., None] * np.float32(rng.uniform(0.4, 1.0))
    img = img * (1 - alpha) + shapes * alpha
    small_u8 = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return cv2.resize(small_u8, (w, h), interpolation=cv2.INTER_LINEAR)


def list_background_images(folder: str | Path | None) -> list[Path]:
    """Sorted JPEG/PNG files under ``folder`` (recursively); empty without a folder."""
    if folder is None:
        return []
    from ..errors import InputError

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError("background folder not found", folder)
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not files:
        raise InputError("no .jpg/.png images in the background folder", folder)
    return files


def image_background(rng: np.random.Generator, size: tuple[int, int], files: list[Path]) -> np.ndarray:
    """A random crop of a random user image, resized to ``size`` (W, H), uint8 RGB; unreadable files
    fall back to a procedural background."""
    w, h = size
    img = cv2.imread(str(files[int(rng.integers(0, len(files)))]), cv2.IMREAD_COLOR)
    if img is None:
        return procedural_background(rng, size)
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    ih, iw = img.shape[:2]
    scale = rng.uniform(0.5, 1.0)
    cw = max(8, int(min(iw, ih * w / h) * scale))
    ch = max(8, int(cw * h / w))
    x0 = int(rng.integers(0, max(iw - cw, 0) + 1))
    y0 = int(rng.integers(0, max(ih - ch, 0) + 1))
    crop = img[y0:y0 + ch, x0:x0 + cw]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return cv2.resize(np.ascontiguousarray(crop), (w, h), interpolation=cv2.INTER_AREA)


def sample_background(rng: np.random.Generator, size: tuple[int, int], files: list[Path]) -> np.ndarray:
    """A user image (when given, 70 % of the time) or a procedural background, (H, W, 3) uint8."""
    if files and rng.random() < 0.7:
        return image_background(rng, size, files)
    return procedural_background(rng, size)


# ---------------------------------------------------------------------------------------- sensor
NOISE_STD = 16.0
_NOISE_TILE: dict[str, np.ndarray] = {}


def _noise_field(shape: tuple[int, ...], offset: np.ndarray) -> np.ndarray:
    """Gaussian noise (int16, std :data:`NOISE_STD`) of ``shape`` (H, W, 3): a window of a fixed
    1024×1024 tile at a random ``offset`` (3 ints: x, y, flips) — 20x cheaper than fresh noise per view
    and still a pure function of the offset. Larger images get fresh (seeded) noise."""
    h, w = shape[:2]
    if h > 768 or w > 768:
        out = np.empty(shape, np.int16)
        cv2.setRNGSeed(int(offset[0]))
        cv2.randn(out, 0.0, NOISE_STD)
        return out
    if "tile" not in _NOISE_TILE:
        rng = np.random.default_rng(12345)
        _NOISE_TILE["tile"] = np.round(rng.normal(0, NOISE_STD, (1024, 1024, 3))).astype(np.int16)
    tile = _NOISE_TILE["tile"]
    x0, y0 = int(offset[0] % (1024 - w + 1)), int(offset[1] % (1024 - h + 1))
    win = tile[y0:y0 + h, x0:x0 + w]
    flip = int(offset[2] % 4)
    if flip & 1:
        win = win[::-1]
    if flip & 2:
        win = win[:, ::-1]
    return np.ascontiguousarray(win)


def metering_target(rng: np.random.Generator) -> float:
    """The display level a camera's auto exposure brings the image mean to: mid-grey (105–125) off by
    its metering error (σ = 0.2 EV)."""
    return float(rng.uniform(105, 125) * 2.0 ** rng.normal(0.0, 0.2))


def auto_exposure(image: np.ndarray, target: float) -> float:
    """The exposure gain that brings the mean of ``image`` (H, W, 3) uint8 to ``target``, within the
    camera's range (×0.5 … ×2)."""
    mean = float(np.mean(cv2.mean(image)[:3]))
    return float(np.clip(target / max(mean, 1.0), 0.5, 2.0))


def apply_sensor(rng: np.random.Generator, image: np.ndarray, gain: np.ndarray | None = None) -> np.ndarray:
    """Classic style: camera effects on an (H, W, 3) uint8 image: exposure and white balance (``gain``
    (3,); ×0.75–1.25 with ±8 % per channel when None), optical blur (sometimes motion blur), sensor noise
    (stronger in bright pixels, like shot noise). Returns uint8.

    Works in uint8 / int16 with OpenCV (saturating) arithmetic: it runs on every view.
    """
    if gain is None:
        gain = rng.uniform(0.75, 1.25) * rng.uniform(0.92, 1.08, 3)
    img = cv2.multiply(image, (float(gain[0]), float(gain[1]), float(gain[2]), 0.0))
    r = rng.random()
    if r < 0.35:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 1.4))
    elif r < 0.5:
        img = _motion_blur(rng, img)
    return _add_noise(rng, img, float(rng.uniform(0.0, 8.0)))


#: Realistic style: σ range (px) of the blur every camera image has: lens, optical low-pass filter and
#: demosaicing (a rasterised view is sharper than any camera's).
CAMERA_PSF = (0.5, 0.9)
#: Realistic style: σ range (px) of an image out of focus (in place of :data:`CAMERA_PSF`).
DEFOCUS = (0.9, 1.6)
#: Realistic style: range of the sensor noise's σ (grey levels at level 200), drawn log-uniformly:
#: from a lit studio (0.5) to a dim room at high gain (8); the median, 2, is a lit indoor capture.
NOISE_SIGMA = (0.5, 8.0)


def apply_camera(rng: np.random.Generator, image: np.ndarray, gain: np.ndarray,
                 optics: tuple[float, float] | None = None) -> np.ndarray:
    """Realistic style: what a camera does to an (H, W, 3) uint8 rendering. Exposure and white balance
    (``gain`` (3,), from :func:`white_balance` × :func:`auto_exposure`); the camera's point spread
    (:data:`CAMERA_PSF`, always; :data:`DEFOCUS` in 35 % of the views instead; a motion blur on top in
    15 %); sensor noise with σ log-uniform in :data:`NOISE_SIGMA`, stronger in bright pixels. Returns
    uint8. ``optics`` (point spread σ px, noise σ) of a camera that keeps its focus and gain (the frames
    of a sequence, :func:`sample_optics`); None: drawn for this view.

    A real image is never as sharp as the rasteriser's: skin texture, creases and silhouettes come out
    with pixel-level contrast no lens delivers, and MediaPipe found fewer hands in the unblurred views.
    """
    img = cv2.multiply(image, (float(gain[0]), float(gain[1]), float(gain[2]), 0.0))
    r = rng.random()
    img = cv2.GaussianBlur(img, (0, 0), _focus(rng, r) if optics is None else float(optics[0]))
    if 0.35 <= r < 0.5:
        img = _motion_blur(rng, img)
    return _add_noise(rng, img, _noise_level(rng) if optics is None else float(optics[1]))


def sample_optics(rng: np.random.Generator) -> tuple[float, float]:
    """One camera's (point spread σ px, noise σ) as :func:`apply_camera` draws them per view."""
    return _focus(rng, rng.random()), _noise_level(rng)


def _focus(rng: np.random.Generator, r: float) -> float:
    """A point spread σ (px): out of focus when ``r`` (uniform in [0, 1)) < 0.35, else in focus."""
    return float(rng.uniform(*(DEFOCUS if r < 0.35 else CAMERA_PSF)))


def _noise_level(rng: np.random.Generator) -> float:
    """A sensor noise σ, log-uniform in :data:`NOISE_SIGMA`."""
    lo, hi = NOISE_SIGMA
    return float(lo * (hi / lo) ** float(rng.random()))


def _motion_blur(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """A linear motion blur of 3–7 px in a random direction."""
    length = int(rng.integers(3, 8))
    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0 / length
    rot = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), float(rng.uniform(0, 180)), 1.0)
    kernel = cv2.warpAffine(kernel, rot, (length, length))
    return cv2.filter2D(img, -1, kernel / max(float(kernel.sum()), 1e-6))


def _add_noise(rng: np.random.Generator, img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian noise of std ``sigma`` grey levels at level 200, scaling with the level (shot noise)."""
    offset = rng.integers(0, 2**31 - 1, 3)
    if sigma <= 0.5:
        return img
    noise = _noise_field(img.shape, offset)  # int16, std NOISE_STD
    level = cv2.add(img, (64.0, 64.0, 64.0, 0.0), dtype=cv2.CV_16S)
    # std sigma at level 200 (brighter pixels are noisier, like shot noise)
    noise = cv2.multiply(noise, level, scale=sigma / (NOISE_STD * 200.0), dtype=cv2.CV_16S)
    return cv2.add(img, noise, dtype=cv2.CV_8U)  # saturating


def jpeg_quality(rng: np.random.Generator) -> int:
    """A JPEG quality for the compression artefacts (60–95)."""
    return int(rng.integers(60, 96))
