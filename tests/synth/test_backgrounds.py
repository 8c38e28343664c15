"""Realistic backgrounds: photographs from scikit-image when it is there (a stand-in module here, so the
test does not depend on it), a procedural room otherwise; muted rooms; a user folder comes first."""

import sys
import types

import cv2
import numpy as np
import pytest

from handmvnet.data.native import read_sample
from handmvnet.synth import backgrounds as B
from handmvnet.synth.generate import SynthConfig, generate_dataset


@pytest.fixture
def fresh_library():
    B.photo_library.cache_clear()
    yield
    B.photo_library.cache_clear()


def fake_skimage(monkeypatch, images):
    data = types.ModuleType("skimage.data")
    for name, img in images.items():
        setattr(data, name, lambda img=img: img)
    pkg = types.ModuleType("skimage")
    pkg.data = data
    monkeypatch.setitem(sys.modules, "skimage", pkg)
    monkeypatch.setitem(sys.modules, "skimage.data", data)


def test_photographs_load_lazily_and_only_the_licensed_ones(monkeypatch, fresh_library):
    grey = np.full((60, 80), 90, np.uint8)
    colour = np.zeros((50, 70, 3), np.uint8)
    colour[..., 0] = 200

    def broken():
        raise OSError("not bundled")

    fake_skimage(monkeypatch, {"coffee": colour, "camera": grey, "rocket": broken,
                               "motorcycle_left": colour})
    photos = B.photo_library()
    assert [p.name for p in photos] == ["coffee", "camera"]  # rocket failed; motorcycle is not in PHOTOS
    assert all(p.image.shape[2] == 3 and p.image.dtype == np.uint8 for p in photos)
    assert not any(p.surface for p in photos)
    out = B.photo_background(np.random.default_rng(0), (64, 48), photos)
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8


def green_share(img: np.ndarray) -> float:
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return float(((g > 60) & (g > 2 * np.maximum(r, b))).mean())


def test_a_surface_photo_fills_the_view_anything_else_hangs_in_a_room():
    """A photo of a thing (a cup, a face) filling the view would show it larger than the hand in front
    of it: it hangs on a room's wall, a quarter to three fifths of the view wide; a surface fills it."""
    green = np.zeros((300, 400, 3), np.uint8)
    green[..., 1] = 255
    rng = np.random.default_rng(4)
    wall = [B.Photo("brick", green, True)]
    thing = [B.Photo("coffee", green, False)]
    assert min(green_share(B.photo_background(rng, (160, 120), wall)) for _ in range(6)) > 0.95
    shares = [green_share(B.photo_background(rng, (160, 120), thing)) for _ in range(30)]
    assert max(shares) < 0.6  # never the whole view: a picture inside a room
    assert np.median(shares) > 0.05  # but seen in it, not lost off its edge


def test_without_scikit_image_rooms_are_used(monkeypatch, fresh_library):
    monkeypatch.setitem(sys.modules, "skimage", None)  # import fails
    monkeypatch.setitem(sys.modules, "skimage.data", None)
    with pytest.warns(UserWarning, match="scikit-image is not installed"):
        assert B.photo_library() == ()
    rng = np.random.default_rng(1)
    out = B.realistic_background(rng, (80, 60), [])
    assert out.shape == (60, 80, 3)


def test_rooms_are_muted_and_vary():
    rng = np.random.default_rng(2)
    rooms = [B.procedural_room(rng, (160, 120)) for _ in range(12)]
    sat = [np.median(cv2.cvtColor(r, cv2.COLOR_RGB2HSV)[..., 1]) for r in rooms]
    assert max(sat) < 0.4 * 255  # real interiors, not saturated patterns
    assert np.std([r.mean() for r in rooms]) > 5  # different rooms, not one


def test_user_folder_in_the_realistic_style(tmp_path):
    bg = tmp_path / "bg"
    bg.mkdir()
    cv2.imwrite(str(bg / "green.png"), np.full((50, 70, 3), (0, 255, 0), np.uint8))
    cfg = SynthConfig(rig="ho3d", image_size=(64, 48), seed=1, backgrounds=str(bg), image_format="png",
                      table_probability=0.0, style="realistic", occluder_probability=0.0)
    generate_dataset(cfg, tmp_path / "ds", 2, progress=False)
    pure = 0
    for i in range(2):
        for img in read_sample(tmp_path / "ds", i)["images"]:
            r, g, b = img[:4, :4].reshape(-1, 3).mean(0)
            pure += int(g > 100 and g > 2 * max(r, b))  # green, whatever the white balance did
    assert pure > 0


def test_table_tops_are_no_more_colourful_than_skin():
    """Wood and cloth finishes as a white-balanced camera sees them: a table more saturated than any skin
    tone (an orange stain) made the hand on it a skin-on-skin picture."""
    import cv2

    from handmvnet.synth import scene as S

    def chroma(display_rgb):
        lab = cv2.cvtColor(np.float32(display_rgb).reshape(1, 1, 3), cv2.COLOR_RGB2LAB)[0, 0]
        return float(np.hypot(lab[1], lab[2]))

    skin = max(chroma(a ** (1.0 / S.DISPLAY_GAMMA)) for a in S.SKIN_ALBEDO)  # skin albedo is linear
    assert 15.0 < skin < 30.0  # CIELAB chroma of skin: a sanity bound on the conversion itself
    for c1, c2, *_ in S.TABLE_KINDS:  # table colours are display RGB
        assert chroma(c1) <= skin and chroma(c2) <= skin
