r"""One scene around a posed hand: skin, forearm, objects, support surface, lights, ambient occlusion.

:func:`compose_scene` is the step between posing the hand (:mod:`handmvnet.synth.poses`, placed by the
generator) and rendering it (:meth:`handmvnet.synth.generate.SampleGenerator.render_sample`); it draws
everything from the generator passed to it, and a motion sequence passes the parts that stay fixed
(lights, skin, wrist bend, table, held object) so only the moving geometry is rebuilt per frame.
Objects make physical sense: one held in the hand (:mod:`handmvnet.synth.grasp`) and, on a table, one
standing on it near the hand.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any

import numpy as np

from . import scene as S
from .anatomy import rest_on_plane
from .renderer import NBANDS, MeshObject


def _static(gen: Any) -> dict[str, Any]:
    """Per-generator constants: skin marks (right template frame) and the forearm tube, built once."""
    cache = gen.__dict__.get("_compose_static")
    if cache is None:
        from ..handmodel.open_template import open_template
        from .anatomy import forearm_rest

        rest = open_template("right").joints.astype(np.float64)
        cache = {"marks": _baked_marks(), "forearm": forearm_rest(),
                 "rest_length": float(np.linalg.norm(rest[9] - rest[0]))}
        gen.__dict__["_compose_static"] = cache
    return cache


@lru_cache(maxsize=1)
def _baked_marks() -> np.ndarray:
    """The right template's skin marks baked into a volume (a few seconds, once per process)."""
    from ..handmodel.open_template import open_template
    from . import poses as P
    from .anatomy import bake_marks, skin_marks

    t = open_template("right")
    rest = t.joints.astype(np.float64)
    axes = P.anatomical_axes(rest, "right")
    thumb_palm = np.cos(P.THUMB_PAD_ANGLE) * axes["palm_normal"] - np.sin(P.THUMB_PAD_ANGLE) * axes["radial"]
    bands, nails = skin_marks(rest, axes["palm_normal"], thumb_palm, NBANDS)
    return bake_marks(bands, nails, t.vertices.astype(np.float64))


def hand_scale(gen: Any, joints: np.ndarray) -> float:
    """The hand's size relative to the template (wrist → middle MCP length ratio)."""
    return float(np.linalg.norm(joints[9] - joints[0]) / _static(gen)["rest_length"])


def sample_skin(gen: Any, rng: np.random.Generator) -> S.Material:
    """A skin material with the template's creases and nails, for the generator's hand side."""
    return S.sample_skin(rng, _static(gen)["marks"], -1.0 if gen.config.side == "left" else 1.0)


def compose_scene(gen: Any, rng: np.random.Generator, rig: Any, verts: np.ndarray, joints: np.ndarray,
                  rotation: np.ndarray, palm: np.ndarray, lighting: S.Lighting | None = None,
                  skin: S.Material | None = None, bend: np.ndarray | None = None,
                  table: MeshObject | None | bool = True, occluders: bool = True, held: Any = None,
                  sleeve: S.Sleeve | None | bool = True, arm_heading: np.ndarray | None = None
                  ) -> tuple[list[MeshObject], S.Lighting]:
    """Objects (the hand first, then its forearm) and lights of one sample.

    ``verts`` (N, 3), ``joints`` (21, 3) world metres; ``rotation`` (3, 3) the hand's global rotation;
    ``palm`` (3,) its palm normal. ``lighting``, ``skin``, ``bend`` (3, 3), ``table`` and ``sleeve`` are
    drawn when None / True (``table`` False: no support surface; a MeshObject: that one; ``sleeve``
    None or False: a bare forearm). ``arm_heading`` (3,): the direction the arm runs in on the table
    (:func:`~handmvnet.synth.anatomy.rest_on_plane`); None: its own.
    """
    cfg = gen.config
    lighting = S.sample_lighting(rng) if lighting is None else lighting
    skin = sample_skin(gen, rng) if skin is None else skin
    if bend is None:
        bend = S.choose_forearm_bend(rng, rotation, joints[0], rig.camera_centres(), cfg.side)
    if sleeve is True:
        sleeve = S.sample_sleeve(rng, cfg.sleeve_probability)
    scale = hand_scale(gen, joints)
    objects = S.dress_hand(verts, gen.faces, gen.rest_vertices, joints, rotation, skin, cfg.side, bend,
                           _static(gen)["forearm"], scale)
    if held is not None:  # the grasped object, moved with the hand (rest frame → world)
        objects.append(held_mesh(rng, held, rotation, joints[0]))
    if table is True:
        table = None
        if rng.random() < cfg.table_probability:
            near_arm = objects[1].vertices[: 4 * 20]  # the forearm's first 8 cm
            lowest = min(float(verts[:, 2].min()), float(near_arm[:, 2].min()),
                         *(float(o.vertices[:, 2].min()) for o in objects[2:]))
            height = lowest - rng.uniform(0.003, 0.08)
            if (rig.camera_centres()[:, 2] > height + 0.05).all():
                table = S.table_plane(rng, height, centre=joints.mean(0))
    elif table is False:
        table = None
    if table is not None:
        objects.append(table)
        objects[1].vertices = rest_on_plane(objects[1].vertices, float(table.vertices[0, 2]),
                                            heading=arm_heading)
        if occluders and rng.random() < 0.5 * cfg.occluder_probability:
            objects.append(S.standing_object(rng, table, joints))
    from .shading import hand_spheres

    spheres = [hand_spheres(joints, scale), S.forearm_spheres(objects[1])]
    spheres += [S.object_spheres(o) for o in objects[2:] if o.object_id != S.BACKDROP_ID]
    if sleeve:  # over the arm as it lies; shaded by the arm's spheres, not a sphere of its own
        objects.append(S.sleeve_mesh(objects[1], sleeve, scale,
                                     None if table is None else float(table.vertices[0, 2])))
    S.add_ambient_occlusion(objects, np.concatenate(spheres), None if table is None else
                            float(table.vertices[0, 2]))
    for obj in objects:  # shadows, ambient occlusion and Fresnel highlights on everything
        obj.material.realistic = True
        obj.cull_back = obj.object_id != S.BACKDROP_ID  # closed (the forearm's open end is in the hand)
    return objects, lighting


def held_mesh(rng: np.random.Generator, held: Any, rotation: np.ndarray, wrist: np.ndarray) -> MeshObject:
    """The MeshObject of a :class:`~handmvnet.synth.grasp.HeldObject` for a hand with global ``rotation``
    (3, 3) and ``wrist`` joint (3,) world metres (the rest frame's origin is the wrist joint)."""
    mesh = held.mesh()
    local = np.asarray(mesh.vertices, np.float64)
    verts = (local @ held.rotation.T + held.centre) @ np.asarray(rotation).T + np.asarray(wrist)
    return MeshObject(verts, np.asarray(mesh.faces), S.sample_object_material(rng), S.OCCLUDER_ID,
                      object_coords=local)


def shadow_sphere(objects: list[MeshObject]) -> tuple[np.ndarray, float]:
    """Centre (3,) and radius of a sphere holding the hand, the objects and the forearm's first 10 cm:
    the casters whose shadows the shadow maps must hold."""
    pts = [objects[0].vertices] + [o.vertices[: 5 * 20] if o.object_id == 4 else o.vertices
                                   for o in objects[1:] if o.casts_shadow]
    pts = np.concatenate(pts)
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    return centre, float(np.clip(np.linalg.norm(pts - centre, axis=1).max() + 0.02, 0.1, 0.4))
