"""Detection primitives against brute-force references and hand-computed cases."""
import math

import numpy as np
import pytest
import torch

from perception import ops
from perception.model.rpn import anchor_base, grid_anchors


def _bilinear_torchvision(f: np.ndarray, y: float, x: float) -> float:
    """One sample of one channel with torchvision's roi_align border rules, written out."""
    H, W = f.shape
    if y < -1.0 or y > H or x < -1.0 or x > W:
        return 0.0
    y, x = max(y, 0.0), max(x, 0.0)
    y0, x0 = int(y), int(x)
    if y0 >= H - 1:
        y0 = y1 = H - 1
        y = float(y0)
    else:
        y1 = y0 + 1
    if x0 >= W - 1:
        x0 = x1 = W - 1
        x = float(x0)
    else:
        x1 = x0 + 1
    ly, lx = y - y0, x - x0
    return ((1 - ly) * (1 - lx) * f[y0, x0] + (1 - ly) * lx * f[y0, x1]
            + ly * (1 - lx) * f[y1, x0] + ly * lx * f[y1, x1])


def _roi_align_reference(feat, boxes, bidx, out, scale, sr):
    K, C = len(boxes), feat.shape[1]
    res = np.zeros((K, C, out, out))
    for k in range(K):
        y1, x1, y2, x2 = boxes[k] * scale - 0.5
        bh, bw = (y2 - y1) / out, (x2 - x1) / out
        for c in range(C):
            for i in range(out):
                for j in range(out):
                    acc = 0.0
                    for a in range(sr):
                        for b in range(sr):
                            y = y1 + i * bh + (a + 0.5) * bh / sr
                            x = x1 + j * bw + (b + 0.5) * bw / sr
                            acc += _bilinear_torchvision(feat[bidx[k], c], y, x)
                    res[k, c, i, j] = acc / sr ** 2
    return res


def test_roi_align_matches_brute_force_on_random_boxes():
    rng = np.random.default_rng(0)
    feat = rng.normal(size=(2, 3, 9, 11))
    # boxes inside, straddling the border, far outside, tiny and large (image px, scale 1/4)
    boxes = np.concatenate([rng.uniform(-12, 50, size=(12, 2)), rng.uniform(-12, 50, size=(12, 2))],
                           axis=1)
    boxes = np.stack([np.minimum(boxes[:, 0], boxes[:, 2]), np.minimum(boxes[:, 1], boxes[:, 3]),
                      np.maximum(boxes[:, 0], boxes[:, 2]) + 0.3,
                      np.maximum(boxes[:, 1], boxes[:, 3]) + 0.3], 1)
    boxes[0] = [-30, -30, -20, -20]  # entirely off the map: zeros
    bidx = rng.integers(0, 2, size=len(boxes))
    got = ops.roi_align(torch.tensor(feat, dtype=torch.float64), torch.tensor(boxes),
                        torch.tensor(bidx), (4, 4), 0.25, 2).numpy()
    want = _roi_align_reference(feat, boxes, bidx, 4, 0.25, 2)
    np.testing.assert_allclose(got, want, atol=1e-10)
    assert np.all(got[0] == 0)


def test_roi_align_returns_the_features_layout_with_the_same_values():
    rng = np.random.default_rng(1)
    feat = torch.tensor(rng.normal(size=(2, 5, 9, 11)))
    boxes = torch.tensor([[0.0, 0.0, 20.0, 30.0], [4.0, 8.0, 33.0, 41.0], [10.0, 2.0, 12.0, 9.0]],
                         dtype=torch.float64)
    for bidx in (torch.tensor([0, 0, 0]), torch.tensor([1, 0, 1])):  # one image, and two
        want = ops.roi_align(feat, boxes, bidx, (4, 4), 0.25, 2)
        got = ops.roi_align(feat.contiguous(memory_format=torch.channels_last), boxes, bidx,
                            (4, 4), 0.25, 2)
        assert want.is_contiguous()
        assert got.is_contiguous(memory_format=torch.channels_last) and not got.is_contiguous()
        np.testing.assert_allclose(got.numpy(), want.numpy(), atol=1e-12)


def test_roi_align_of_a_box_on_one_cell_returns_its_value():
    # aligned convention: the box covering feature cell (2, 3) exactly, at stride 1, averages
    # samples at 0.25 / 0.75 of the cell around its centre, where the bilinear weights cancel out
    feat = torch.zeros(1, 1, 6, 6, dtype=torch.float64)
    feat[0, 0, 2, 3] = 1.0
    out = ops.roi_align(feat, torch.tensor([[2.0, 3.0, 3.0, 4.0]], dtype=torch.float64),
                        torch.tensor([0]), (1, 1), 1.0, 2)
    # samples at (2.25, 3.25)-0.5 etc.: each sample is 0.75 * 0.75 or similar of the peak
    assert out.item() == pytest.approx(0.75 * 0.75)


def test_roi_align_gradient_reaches_the_features():
    feat = torch.randn(1, 2, 5, 5, dtype=torch.float64, requires_grad=True)
    boxes = torch.tensor([[0.0, 0.0, 8.0, 8.0], [4.0, 2.0, 9.0, 7.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(
        lambda f: ops.roi_align(f, boxes, torch.tensor([0, 0]), (3, 3), 0.5, 2), (feat,))


def _nms_reference(boxes, scores, thresh):
    order = sorted(range(len(boxes)), key=lambda i: -scores[i])
    keep = []
    for i in order:
        if all(_iou(boxes[i], boxes[j]) <= thresh for j in keep):
            keep.append(i)
    return keep


def _iou(a, b):
    ih = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iw = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ih * iw
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union


def test_box_iou_matches_the_definition():
    rng = np.random.default_rng(1)
    a = np.sort(rng.uniform(0, 20, size=(7, 2, 2)), axis=1).transpose(0, 2, 1).reshape(7, 4)
    a = a[:, [0, 2, 1, 3]]  # y1 x1 y2 x2 from sorted (y, x) pairs
    b = a[::-1].copy() + 1.5
    got = ops.box_iou(torch.tensor(a), torch.tensor(b)).numpy()
    want = np.array([[_iou(p, q) for q in b] for p in a])
    np.testing.assert_allclose(got, want, atol=1e-12)
    # a hand case: two 2 x 2 boxes sharing a 1 x 2 strip: 2 / (4 + 4 - 2)
    assert ops.box_iou(torch.tensor([[0.0, 0, 2, 2]]), torch.tensor([[1.0, 0, 3, 2]])).item() == \
        pytest.approx(1 / 3)


@pytest.mark.parametrize("seed", range(5))
def test_nms_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 60
    yx = rng.uniform(0, 50, size=(n, 2))
    hw = rng.uniform(5, 25, size=(n, 2))
    boxes = np.concatenate([yx, yx + hw], 1)
    scores = rng.permutation(n).astype(float)  # distinct scores: a unique answer
    got = ops.nms(torch.tensor(boxes), torch.tensor(scores), 0.3).tolist()
    assert got == _nms_reference(boxes, scores, 0.3)
    assert ops.nms(torch.tensor(boxes), torch.tensor(scores), 0.3, max_keep=3).tolist() == got[:3]


def test_batched_nms_never_suppresses_across_classes():
    boxes = torch.tensor([[0.0, 0, 10, 10], [0.0, 0, 10, 10], [1.0, 1, 10, 10], [30, 30, 40, 40]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    groups = torch.tensor([1, 2, 1, 1])
    # box 2 overlaps box 0 (same class) and is dropped; box 1 is another class and stays
    assert ops.batched_nms(boxes, scores, groups, 0.3).tolist() == [0, 1, 3]


def test_box_coding_round_trip_and_hand_case():
    rng = np.random.default_rng(2)
    src = torch.tensor(np.concatenate([p := rng.uniform(0, 100, (20, 2)),
                                       p + rng.uniform(1, 50, (20, 2))], 1))
    dst = torch.tensor(np.concatenate([q := rng.uniform(0, 100, (20, 2)),
                                       q + rng.uniform(1, 50, (20, 2))], 1))
    std = (0.1, 0.1, 0.2, 0.2)
    d = ops.encode_boxes(src, dst, std)
    torch.testing.assert_close(ops.decode_boxes(src, d, std), dst)
    # a 10 x 20 box moved down by 5 and doubled in width: dy = 0.5, dx = 0, dh = 0, dw = log 2
    d = ops.encode_boxes(torch.tensor([[0.0, 0, 10, 20]]), torch.tensor([[5.0, -10, 15, 30]]))
    torch.testing.assert_close(d, torch.tensor([[0.5, 0.0, 0.0, math.log(2)]]))


def test_anchors_by_hand():
    base = anchor_base(16, (2.0,), (0.5, 1.0, 2.0))
    # centred on (8, 8); ratio = height / width; area (16 * 2)^2
    s = 32.0
    want = []
    for r in (0.5, 1.0, 2.0):
        h, w = s * math.sqrt(r), s / math.sqrt(r)
        want.append([8 - h / 2, 8 - w / 2, 8 + h / 2, 8 + w / 2])
    torch.testing.assert_close(base, torch.tensor(want))
    grid = grid_anchors(base, (2, 3), 16)
    assert grid.shape == (2 * 3 * 3, 4)
    # row-major over cells, anchors within a cell: cell (1, 2) is shifted by (16, 32)
    shift = torch.tensor([16.0, 32, 16, 32])
    torch.testing.assert_close(grid[(1 * 3 + 2) * 3 + 1], base[1] + shift)
    centres = (grid[:, :2] + grid[:, 2:]) / 2
    assert set(map(tuple, centres.tolist())) == {(8 + 16 * i, 8 + 16 * j) for i in range(2)
                                                 for j in range(3)}
