"""Shadows (a moved light moves the shadow), ambient occlusion, the forearm at the wrist, skin marks."""

import numpy as np
import pytest
import trimesh

from handmvnet.synth import scene as S
from handmvnet.synth.anatomy import forearm_rest, pose_forearm, rest_on_plane, wrist_bend
from handmvnet.synth.compose import compose_scene
from handmvnet.synth.generate import SampleGenerator, SynthConfig
from handmvnet.synth.renderer import (
    ARM_ID,
    BACKDROP_ID,
    HAND_ID,
    Lighting,
    Material,
    MeshObject,
    Renderer,
)
from handmvnet.synth.rigs import TARGET, look_at

K = np.array([[400.0, 0.0, 160.0], [0.0, 400.0, 120.0], [0.0, 0.0, 1.0]])
SIZE = (320, 240)


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


def floor_and_ball():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    ball = MeshObject(np.asarray(s.vertices) + [0.0, 0.0, 0.08], np.asarray(s.faces),
                      Material(pattern="plain", realistic=True),
                      HAND_ID)
    g = np.linspace(-0.4, 0.4, 2)
    xx, yy = np.meshgrid(g, g)
    v = np.stack([xx.ravel(), yy.ravel(), np.zeros(4)], 1)
    floor = MeshObject(v, np.array([[0, 1, 3], [0, 3, 2]]),
                       Material(pattern="plain", detail=False, realistic=True), BACKDROP_ID,
                       normals=np.tile([0.0, 0.0, 1.0], (4, 1)), casts_shadow=False)
    return [ball, floor]


def shadow_mask(renderer, direction):
    cam = look_at(np.array([0.0, -0.45, 0.5]), np.array([0.0, 0.0, 0.0]))
    light = Lighting(ambient=(0.2, 0.2, 0.2), directions=np.array([direction]), colors=np.array([[0.8] * 3]),
                     softness=np.array([0.02]))
    up = renderer.upload(floor_and_ball())
    maps = renderer.shadow_maps(up, light, np.array([0.0, 0.0, 0.08]), 0.1)
    lit = renderer.render(up, K, None, cam, SIZE, light)
    shaded = renderer.render(up, K, None, cam, SIZE, light, maps)
    renderer.release(up)
    floor = shaded.ids == BACKDROP_ID
    darker = lit.color.astype(float).mean(-1) - shaded.color.astype(float).mean(-1)
    return floor & (darker > 20), cam


def project(cam, p):
    c = cam[:3, :3] @ p + cam[:3, 3]
    return (K @ (c / c[2]))[:2]


@pytest.mark.parametrize("d1,d2", [((0.3, 0.0, -1.0), (-0.3, 0.2, -1.0)), ((0.0, 0.0, -1.0), (0.0, -0.5,
                                                                                              -1.0))])
def test_a_moved_light_moves_the_shadow(renderer, d1, d2):
    masks = []
    for d in (d1, d2):
        mask, cam = shadow_mask(renderer, np.array(d))
        assert mask.sum() > 200  # the ball casts a shadow on the floor
        # ... where the ray from the light through the ball's centre meets the floor
        d = np.array(d) / np.linalg.norm(d)
        hit = np.array([0.0, 0.0, 0.08]) + d * (0.08 / -d[2])
        ys, xs = np.nonzero(mask)
        np.testing.assert_allclose([xs.mean(), ys.mean()], project(cam, hit), atol=6.0)
        masks.append(mask)
    inter = (masks[0] & masks[1]).sum()
    union = (masks[0] | masks[1]).sum()
    assert inter / union < 0.6  # moving the light changed the shadow mask


@pytest.fixture(scope="module")
def gen(renderer):
    return SampleGenerator(SynthConfig(rig="dexycb", image_size=(320, 240), occluder_probability=0.0,
                                       table_probability=1.0, style="realistic"), renderer=renderer)


def posed(gen, index):
    rng = np.random.default_rng([1, index])
    rig = gen.fixed_rig
    towards = (rig.camera_centres() - TARGET).mean(0)
    verts, joints, palm, rot = gen._pose_hand(rng, index, towards)
    verts, joints = gen._place(rng, rig, verts, joints, gen.placement.spread)
    return rng, rig, verts, joints, palm, rot


def test_forearm_joins_the_wrist_and_follows_its_rotation(gen):
    for index in range(4):
        rng, rig, verts, joints, palm, rot = posed(gen, index)
        objects, _ = compose_scene(gen, rng, rig, verts, joints, rot, palm)
        hand, arm = objects[0], objects[1]
        assert hand.object_id == HAND_ID and arm.object_id == ARM_ID
        # the tube emerges from the wrist stub: its first sections lie within 4 mm of the hand's skin
        first = arm.vertices[:40]
        gap = np.linalg.norm(first[:, None] - hand.vertices[None], axis=-1).min(1)
        assert np.median(gap) < 0.004
        # it starts at the wrist joint and leaves it along the hand's proximal direction (± the bend)
        sections = arm.vertices[:-1].reshape(-1, 20, 3).mean(1)
        assert np.linalg.norm(sections[0] - joints[0]) < 0.02
        axis = sections[-1] - sections[0]
        axis /= np.linalg.norm(axis)
        proximal = joints[0] - joints[9]
        proximal /= np.linalg.norm(proximal)
        assert np.degrees(np.arccos(np.clip(axis @ proximal, -1, 1))) < 45  # wrist bend ≤ 0.6 rad + bone tilt
        assert np.linalg.norm(sections[-1] - sections[0]) > 0.2  # a forearm, not a stub


def test_forearm_is_as_wide_as_the_hand_at_the_wrist():
    """No mannequin's neck: where the tube starts, its width and depth are the template's own wrist
    section (within 10 %), and it widens towards the elbow like an adult forearm (70-90 mm)."""
    from handmvnet.handmodel.open_template import open_template

    rest, _ = forearm_rest()
    ring = rest[:-1].reshape(-1, 20, 3)
    hand = open_template("right").vertices.astype(np.float64)
    x = ring[0, 0, 0]
    cut = hand[np.abs(hand[:, 0] - x) < 0.003]
    for axis in (1, 2):  # thickness (y), width (z)
        arm_extent = np.ptp(ring[0, :, axis])
        hand_extent = np.ptp(cut[:, axis])
        assert abs(arm_extent - hand_extent) < 0.1 * hand_extent
    elbow = ring[np.argmin(np.abs(ring[:, 0, 0] + 0.27))]
    assert 0.07 < np.ptp(elbow[:, 2]) < 0.09


def test_forearm_starts_under_the_skin():
    """The tube's open first ring lies inside the hand all round, so the skin hides it: no lip or gap
    where the arm leaves the hand. Around the tube's axis, each ring vertex is nearer the axis than the
    outermost template vertex of its angular sector in a 3 mm slab at the ring."""
    from handmvnet.handmodel.open_template import open_template
    from handmvnet.synth.anatomy import FOREARM_RING

    rest, _ = forearm_rest()
    ring = rest[:FOREARM_RING]
    axis_yz = ring[:, 1:].mean(0)  # the tube's axis in the (y, z) plane of the template frame
    hand = open_template("right").vertices.astype(np.float64)
    slab = hand[np.abs(hand[:, 0] - ring[0, 0]) < 0.0015][:, 1:] - axis_yz
    assert len(slab) > 20
    hand_angle, hand_radius = np.arctan2(slab[:, 0], slab[:, 1]), np.linalg.norm(slab, axis=1)
    for p in ring[:, 1:] - axis_yz:
        sector = np.abs(np.angle(np.exp(1j * (hand_angle - np.arctan2(p[0], p[1]))))) < np.pi / 16
        assert sector.any()
        assert np.linalg.norm(p) < hand_radius[sector].max() - 0.0003  # 0.3 mm under the skin at least


def test_zero_bend_forearm_is_straight_behind_the_wrist():
    rest, _ = forearm_rest()
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    wrist = np.array([0.1, 0.2, 0.3])
    v = pose_forearm(rest, wrist_bend(0.0, 0.0), rot, wrist)
    np.testing.assert_allclose(v, rest @ rot.T + wrist, atol=1e-12)
    # a bend turns the far end but leaves the part inside the wrist where it was
    bent = pose_forearm(rest, wrist_bend(0.5, 0.0), rot, wrist)
    np.testing.assert_allclose(bent[:20], v[:20], atol=1e-12)
    assert np.linalg.norm(bent[-1] - v[-1]) > 0.1


def test_rendered_forearm_touches_the_hand(gen):
    sample = gen.make(3)
    masks = sample.masks
    assert any(m.any() for m in masks)
    # the arm's pixels are next to the hand's (no gap at the wrist) in the views that show both
    rng, rig, verts, joints, palm, rot = posed(gen, 0)
    objects, light = compose_scene(gen, rng, rig, verts, joints, rot, palm)
    up = gen.renderer.upload(objects)
    checked = 0
    for v in range(rig.num_views):
        out = gen.renderer.render(up, rig.intrinsics[v], rig.dist[v], rig.cam_from_world[v],
                                  tuple(rig.image_size[v]), light)
        hand, arm = out.ids == HAND_ID, out.ids == ARM_ID
        if hand.sum() > 50 and arm.sum() > 50:
            import cv2

            grown = cv2.dilate(arm.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert (grown & hand).sum() > 3
            checked += 1
    gen.renderer.release(up)
    assert checked >= 2


def test_the_arm_leaves_the_frame(gen):
    """A real arm goes on past the image border; a forearm ending in mid-air is a cue no photo has: the
    arm's pixels reach the border in most views that show it."""
    seen = cut = 0
    for index in range(3):
        rng, rig, verts, joints, palm, rot = posed(gen, index)
        objects, light = compose_scene(gen, rng, rig, verts, joints, rot, palm, table=False)
        up = gen.renderer.upload(objects)
        for v in range(rig.num_views):
            out = gen.renderer.render(up, rig.intrinsics[v], rig.dist[v], rig.cam_from_world[v],
                                      tuple(rig.image_size[v]), light)
            arm = out.ids == ARM_ID
            if arm.sum() > 50:
                seen += 1
                cut += int(arm[0].any() or arm[-1].any() or arm[:, 0].any() or arm[:, -1].any())
        gen.renderer.release(up)
    # 17 of 24 here; an arm ending at the elbow reaches the border in 9 (the rest point away from the
    # camera, whose view then shows the arm's end behind the hand)
    assert seen >= 12 and cut >= 0.65 * seen


def test_ambient_occlusion_darkens_the_table_under_the_hand(gen):
    rng, rig, verts, joints, palm, rot = posed(gen, 2)
    under = S.table_plane(rng, verts[:, 2].min() - 0.005, centre=joints.mean(0))
    objects, _ = compose_scene(gen, rng, rig, verts, joints, rot, palm, table=under)
    table = [o for o in objects if o.object_id == BACKDROP_ID][0]
    d = np.linalg.norm(table.vertices[:, :2] - joints.mean(0)[:2], axis=1)
    assert table.ao[d < 0.02].mean() < 0.85  # right under the hand
    arm = objects[1].vertices[:, :2]
    d_arm = np.linalg.norm(table.vertices[:, None, :2] - arm[None], axis=-1).min(1)
    # far away: open sky (an arm 0.3 m off still covers about a thousandth of it)
    np.testing.assert_allclose(table.ao[(d > 0.8) & (d_arm > 0.3)], 1.0, atol=3e-3)
    hand = objects[0]
    assert 0.3 <= hand.ao.min() < 0.8 and hand.ao.max() > 0.95


def test_skin_marks_shade_the_skin(renderer, gen):
    rng, rig, verts, joints, palm, rot = posed(gen, 1)
    objects, light = compose_scene(gen, rng, rig, verts, joints, rot, palm, table=False)
    plain = [MeshObject(o.vertices, o.faces, Material(**{**o.material.__dict__, "crease": 0.0,
                                                          "marks": None}), o.object_id, o.normals,
                        o.object_coords, o.ao) for o in objects]
    diff = 0.0
    for objs in (objects, plain):
        up = renderer.upload(objs)
        out = [renderer.render(up, rig.intrinsics[v], None, rig.cam_from_world[v],
                               tuple(rig.image_size[v]), light)
               for v in range(4)]
        renderer.release(up)
        if objs is objects:
            marked = out
    for a, b in zip(marked, out):
        hand = a.ids == HAND_ID
        diff = max(diff, float(np.abs(a.color.astype(float) - b.color.astype(float))[hand].max()))
    assert diff > 15  # creases and nails change the skin's colour somewhere


def test_an_arm_that_would_go_through_the_table_rests_on_it():
    rest, _ = forearm_rest()
    rings = len(rest[:-1]) // 20
    down = wrist_bend(0.0, 0.0)
    # a hand 6 cm above the table, its forearm sloping down at 30° (template +x → world direction)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    rot = np.array([[-c, 0.0, 0.0], [0.0, 1.0, 0.0], [s, 0.0, 1.0]])
    rot[:, 2] = np.cross(rot[:, 0], rot[:, 1])
    rot[:, 0] /= np.linalg.norm(rot[:, 0])
    rot[:, 2] /= np.linalg.norm(rot[:, 2])
    arm = pose_forearm(rest, down, rot, np.array([0.0, 0.0, 0.06]))
    assert arm[:, 2].min() < 0.0  # as posed it goes through the plane z = 0
    laid = rest_on_plane(arm, 0.0, gap=0.002)
    assert laid[:, 2].min() >= 0.002 - 1e-9
    before, after = arm[:-1].reshape(rings, 20, 3), laid[:-1].reshape(rings, 20, 3)
    kept = (before[..., 2].min(1) >= 0.002)
    assert kept[:3].all() and not kept.all()
    np.testing.assert_allclose(after[kept], before[kept], atol=1e-12)  # the part above is untouched
    # each section keeps its shape (turned, not squashed) and the arm its length
    np.testing.assert_allclose(np.linalg.norm(after - after.mean(1, keepdims=True), axis=-1),
                               np.linalg.norm(before - before.mean(1, keepdims=True), axis=-1), atol=1e-9)
    length = lambda r: np.linalg.norm(np.diff(r.mean(1), axis=0), axis=1).sum()  # noqa: E731
    assert length(after) == pytest.approx(length(before), rel=0.02)
    # the far part runs flat, on the table: every section past the elbow touches it (its lowest point at
    # the gap above the plane, whatever its thickness)
    np.testing.assert_allclose(after[~kept][1:, :, 2].min(1), 0.002, atol=1e-3)
    # an arm above the plane is left as it is
    np.testing.assert_allclose(rest_on_plane(arm, -1.0), arm, atol=0)


def test_an_arm_swinging_through_vertical_lies_still_with_a_heading():
    """An arm pointing down into the table, swung through vertical: its own horizontal direction turns
    half round, so laid along it the arm jumps across; laid with a heading it moves on continuously,
    stays on the table, and runs along its own direction where that is the heading's."""
    rest, _ = forearm_rest()
    straight = wrist_bend(0.0, 0.0)
    wrist = np.array([0.0, 0.0, 0.12])

    def arm(deg):  # the forearm's direction tilted ``deg`` from straight down, in the x–z plane
        t = np.radians(deg)
        down = np.array([np.sin(t), 0.02, -np.cos(t)])
        down /= np.linalg.norm(down)
        rot = np.empty((3, 3))
        rot[:, 0] = -down  # pose_forearm lays the arm along the template's −x
        rot[:, 1] = np.cross(down, [0.0, 1.0, 0.0])
        rot[:, 1] /= np.linalg.norm(rot[:, 1])
        rot[:, 2] = np.cross(rot[:, 0], rot[:, 1])
        return pose_forearm(rest, straight, rot, wrist)

    tilts = np.arange(-12.0, 12.01, 0.5)
    heading = np.array([1.0, 0.0, 0.0])
    ends = {}
    for key, h in (("own", None), ("heading", heading)):
        laid = [rest_on_plane(arm(d), 0.0, heading=h) for d in tilts]
        ends[key] = np.linalg.norm(np.diff([a[-1] for a in laid], axis=0), axis=1)
        if h is not None:
            assert min(a[:, 2].min() for a in laid) >= 0.002 - 1e-9
    free = np.linalg.norm(np.diff([arm(d)[-1] for d in tilts], axis=0), axis=1)  # ≈ 0.9 cm a step
    assert ends["own"].max() > 0.2  # the sweep does cross the jump: its far end leaps 20 cm or more
    assert ends["heading"].max() <= free.max() + 1e-3
    # an arm sloping along the heading runs on as it would on its own
    along = np.array([np.sin(np.radians(30.0)), 0.02, 0.0])
    np.testing.assert_allclose(rest_on_plane(arm(30.0), 0.0, heading=along), rest_on_plane(arm(30.0), 0.0),
                               atol=1e-9)


def test_the_arm_never_goes_through_the_table(gen):
    for index in range(4):
        rng, rig, verts, joints, palm, rot = posed(gen, index)
        # just under the hand's skin (as compose_scene puts a table), where the arm would dip through it
        under = S.table_plane(rng, verts[:, 2].min() - 0.004, centre=joints.mean(0))
        objects, _ = compose_scene(gen, rng, rig, verts, joints, rot, palm, table=under)
        assert objects[1].vertices[:, 2].min() >= under.vertices[0, 2] - 1e-9


def test_sleeve_covers_the_arm_from_its_cuff(gen):
    """A sleeve lies a few millimetres outside the skin from its cuff to the arm's far end, wound
    outwards, closed down to the skin at the cuff; the hand and the arm before the cuff stay bare."""
    from dataclasses import replace

    from handmvnet.synth.anatomy import FOREARM_RING, FOREARM_SECTIONS

    rng, rig, verts, joints, palm, rot = posed(gen, 0)
    bare, _ = compose_scene(gen, rng, rig, verts, joints, rot, palm, table=False)
    assert not any(o.object_id == ARM_ID for o in bare[2:])  # no sleeves unless asked for
    sleeved = SampleGenerator(replace(gen.config, sleeve_probability=1.0), renderer=gen.renderer)
    cuffs = set()
    for index in range(6):
        rng, rig, verts, joints, palm, rot = posed(sleeved, index)
        objects, _ = compose_scene(sleeved, rng, rig, verts, joints, rot, palm, table=False)
        arm = objects[1]
        sleeves = [o for o in objects[2:] if o.object_id == ARM_ID]
        assert len(sleeves) == 1
        sleeve = sleeves[0]
        assert sleeve.material is not arm.material and not sleeve.material.skin
        rings = arm.vertices[:-1].reshape(-1, FOREARM_RING, 3)
        centres = rings.mean(1)
        n = (len(sleeve.vertices) - 1 - FOREARM_RING) // FOREARM_RING  # sleeve sections
        cuff = len(rings) - n
        cuffs.add(cuff)
        assert 1 <= cuff and -FOREARM_SECTIONS[cuff, 0] >= 0.02  # behind the wrist, never over the hand
        outer = sleeve.vertices[: n * FOREARM_RING].reshape(n, FOREARM_RING, 3)
        gap = np.linalg.norm(outer - centres[cuff:, None], axis=-1) - np.linalg.norm(
            rings[cuff:] - centres[cuff:, None], axis=-1)
        assert (gap > 0.002).all() and (gap < 0.012).all()
        np.testing.assert_allclose(sleeve.vertices[-FOREARM_RING:], rings[cuff], atol=1e-12)  # the cuff edge
        mesh = trimesh.Trimesh(sleeve.vertices, sleeve.faces, process=False)
        # the first faces run along the sleeve, section by section, at the first ring position
        along = mesh.face_normals[: 2 * (n - 1)]
        mid = (centres[cuff:-1] + centres[cuff + 1:]) / 2  # (n - 1, 3) between sections
        axis = np.repeat(centres[cuff + 1:] - centres[cuff:-1], 2, axis=0)
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        radial = sleeve.vertices[sleeve.faces[: 2 * (n - 1)]].mean(1) - np.repeat(mid, 2, axis=0)
        radial -= (radial * axis).sum(1, keepdims=True) * axis  # away from the arm's axis
        assert ((along * radial).sum(1) > 0).all()
    assert len(cuffs) >= 2  # cuffs at different heights


def test_sleeve_is_part_of_a_sequence_scene():
    from handmvnet.synth.sequence import _sequence

    def sleeve_of(p):
        return _sequence(SampleGenerator(SynthConfig(rig="mvhand", image_size=(96, 72), sequence_frames=3,
                                                     style="realistic", sleeve_probability=p)), 0)["sleeve"]

    assert isinstance(sleeve_of(1.0), S.Sleeve)  # drawn once: the same sleeve in every frame
    assert sleeve_of(0.0) is None
