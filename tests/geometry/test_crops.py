"""The pixel-centre convention of geometry/crops.py: round trips, heatmap cells, OpenCV consistency."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from handmvnet.geometry.crops import (
    crop_from_hm,
    crop_from_img,
    crop_from_img_affine,
    crop_intrinsics,
    hm_from_crop,
    hm_to_grid,
    img_from_crop,
    rescale_hm,
    square_box_from_points,
)
from handmvnet.geometry.projection import project_points


def random_boxes(rng, n: int) -> torch.Tensor:
    x0, y0 = rng.uniform(0, 500, n), rng.uniform(0, 300, n)
    x1, y1 = x0 + rng.uniform(50, 300, n), y0 + rng.uniform(50, 300, n)
    return torch.from_numpy(np.stack([x0, y0, x1, y1], -1))


@pytest.mark.parametrize("size", [256, (192, 128)])
def test_img_crop_round_trip_and_box_edges(rng, size):
    boxes = random_boxes(rng, 6)  # (6, 4)
    pts = torch.from_numpy(rng.uniform(0, 800, (6, 10, 2)))
    crop = crop_from_img(pts, boxes, size)
    assert torch.allclose(img_from_crop(crop, boxes, size), pts, atol=1e-10)
    sw, sh = (size, size) if isinstance(size, int) else size
    corners = torch.stack([boxes[:, :2], boxes[:, 2:]], 1)  # (6, 2, 2): (x0, y0), (x1, y1)
    edges = crop_from_img(corners, boxes, size)
    assert torch.allclose(edges[:, 0], torch.tensor([-0.5, -0.5], dtype=torch.float64), atol=1e-10)
    assert torch.allclose(edges[:, 1], torch.tensor([sw - 0.5, sh - 0.5], dtype=torch.float64), atol=1e-10)


def test_heatmap_cell_centres_256_to_32():
    k = torch.arange(32, dtype=torch.float64)
    cells = torch.stack([k, k], -1)
    assert torch.allclose(crop_from_hm(cells, 256, 32), 8 * cells + 3.5)
    assert torch.allclose(hm_from_crop(8 * cells + 3.5, 256, 32), cells)
    # cell k spans crop pixels 8k - 0.5 .. 8k + 7.5: its edges map to k ± 0.5
    edges = torch.stack([8 * k - 0.5, 8 * k + 7.5], -1)
    assert torch.allclose(hm_from_crop(edges, 256, 32), torch.stack([k - 0.5, k + 0.5], -1))


def test_rescale_hm_keeps_the_crop_point(rng):
    pts = torch.from_numpy(rng.uniform(0, 63, (5, 2)))
    crop = crop_from_hm(pts, 256, 64)
    assert torch.allclose(crop_from_hm(rescale_hm(pts, 64, 16), 256, 16), crop, atol=1e-12)


@pytest.mark.parametrize("box, size", [((40.0, 30.0, 104.0, 94.0), 256),
                                       ((10.0, 20.0, 90.0, 60.0), (240, 200))])
def test_affine_matches_cv2_warp_affine_on_a_bright_pixel(box, size):
    img = np.zeros((120, 160), np.float32)
    i, j = 71, 52  # column (x), row (y)
    img[j, i] = 1.0
    boxes = torch.tensor(box, dtype=torch.float64)
    a = crop_from_img_affine(boxes, size).numpy()
    sw, sh = (size, size) if isinstance(size, int) else size
    crop = cv2.warpAffine(img, a[:2], (sw, sh), flags=cv2.INTER_LINEAR)
    ys, xs = np.nonzero(crop > 0)
    wts = crop[ys, xs]
    centroid = np.array([(xs * wts).sum(), (ys * wts).sum()]) / wts.sum()
    expected = crop_from_img(torch.tensor([[float(i), float(j)]], dtype=torch.float64), boxes, size)[0]
    assert np.abs(centroid - expected.numpy()).max() < 1e-3
    # nearest neighbour: the crop pixel holding the bright pixel is the rounded mapped point
    near = cv2.warpAffine(img, a[:2], (sw, sh), flags=cv2.INTER_NEAREST)
    assert near[int(round(expected[1].item())), int(round(expected[0].item()))] == 1.0


def test_crop_intrinsics_equal_projecting_then_cropping(rng):
    K = torch.tensor([[900.0, 0, 640], [0, 905, 360], [0, 0, 1]], dtype=torch.float64)
    pts_cam = torch.from_numpy(rng.uniform(-0.1, 0.1, (21, 3)) + [0, 0, 0.6])
    boxes = random_boxes(rng, 3)
    k_crop = crop_intrinsics(K.expand(3, 3, 3), boxes, 224)  # (3, 3, 3)
    direct = project_points(pts_cam.expand(3, 21, 3), k_crop)
    via_image = crop_from_img(project_points(pts_cam, K).expand(3, 21, 2), boxes, 224)
    assert torch.allclose(direct, via_image, atol=1e-9)


def test_hm_to_grid_samples_the_right_cell():
    h = 16
    hm = torch.zeros(1, 1, h, h, dtype=torch.float64)
    hm[0, 0, 5, 11] = 1.0  # row 5, column 11: cell (x=11, y=5)
    grid = hm_to_grid(torch.tensor([[[[11.0, 5.0]]]], dtype=torch.float64), h)
    out = F.grid_sample(hm, grid, align_corners=True)
    assert out.item() == pytest.approx(1.0)
    half = hm_to_grid(torch.tensor([[[[11.5, 5.0]]]], dtype=torch.float64), h)
    assert F.grid_sample(hm, half, align_corners=True).item() == pytest.approx(0.5)


def test_square_box_from_points():
    pts = torch.tensor([[[10.0, 20.0], [30.0, 60.0], [1000.0, 1000.0]]])
    box = square_box_from_points(pts[:, :2], scale=2.0)
    assert torch.allclose(box, torch.tensor([[-20.0, 0.0, 60.0, 80.0]]))
    valid = torch.tensor([[True, True, False]])
    assert torch.allclose(square_box_from_points(pts, 2.0, valid), box)
