"""The model's two modes, checkpoints, torchvision weights, the segmenter and the command lines."""
import copy
import json

import numpy as np
import pytest
import torch

from perception.checkpoint import (CheckpointError, load_init_weights, load_model,
                                   load_torchvision_resnet,
                                   save_checkpoint)
from perception.data import OcclusionDataset, model_image, read_class_names
from perception.evaluate import evaluate_model, main as evaluate_main
from perception.metrics import panoptic_quality
from perception.model import ModelConfig, OcclusionSegmentationModel
from perception.model.occlsegm import INSTANCE_LOSSES, SEMANTIC_LOSSES
from perception.model.transform import Transform, normalise_depth
from perception.decoding import RAW, SCORED, mask_nms
from perception.segmenter import ROBOT_PROPOSALS, LearnedSegmenter
from perception.shipped import ROBOT_COMPLETES
from perception.synthetic import toy_frame, write_toy_dataset
from perception.train import TrainConfig, main as train_main, train
from scenes.observation import Observation

SMALL = dict(n_fg_class=5, width=8, min_size=192, max_size=256, anchor_scales=(4.0, 8.0),
             rpn_batch=32, roi_batch=16, rpn_pre_nms_train=200, rpn_post_nms_train=50)


def _frame_and_target(seed=0):
    from perception.data import clean_instances, to_target
    f = clean_instances(toy_frame(np.random.default_rng(seed), [1, 3, 4]), drop_invisible=True)
    return f, to_target(f)


@pytest.mark.parametrize("sem_lambda", [0.25, 0.0])
def test_training_mode_returns_the_named_losses(sem_lambda):
    torch.manual_seed(0)
    model = OcclusionSegmentationModel(ModelConfig(**SMALL, sem_lambda=sem_lambda)).train()
    f, t = _frame_and_target()
    losses = model([f["img"]], [t])
    want = set(INSTANCE_LOSSES) | (set(SEMANTIC_LOSSES) if sem_lambda else set())
    assert set(losses) == want
    assert all(torch.isfinite(v) and v.ndim == 0 for v in losses.values())
    total = model.total_loss(losses)
    with torch.no_grad():
        want_total = sum(losses[k] for k in INSTANCE_LOSSES) + sem_lambda * sum(
        losses[k] for k in SEMANTIC_LOSSES if k in losses)
    assert total.item() == pytest.approx(want_total.item())
    total.backward()
    assert model.backbone.conv1.weight.grad.abs().sum() > 0
    # instance-only builds no semantic branch at all
    assert (model.semantic_head is None) == (sem_lambda == 0)
    assert any(n.startswith("semantic_head") for n, _ in model.named_parameters()) == \
        (sem_lambda > 0)


def test_a_28_pixel_mask_head_grown_from_a_14_pixel_one_starts_as_its_nearest_upsampling():
    torch.manual_seed(0)
    small = OcclusionSegmentationModel(ModelConfig(**SMALL)).eval()
    torch.manual_seed(1)
    fine = OcclusionSegmentationModel(ModelConfig(**SMALL, mask_size=28)).eval()
    blob = {"model_config": small.config.to_dict(), "model": small.state_dict()}
    new = load_init_weights(fine, blob, "small.pt")
    assert new == ["roi_heads.mask_deconv2.bias", "roi_heads.mask_deconv2.weight"]
    c5 = fine.roi_heads.cls_score.in_features
    x5 = torch.randn(3, c5, 7, 7)
    labels = torch.tensor([1, 4, 5])
    with torch.no_grad():
        coarse = small.roi_heads._masks(x5, labels)
        grown = fine.roi_heads._masks(x5, labels)
    assert coarse.shape == (3, 3, 14, 14) and grown.shape == (3, 3, 28, 28)
    want = coarse.repeat_interleave(2, dim=-1).repeat_interleave(2, dim=-2)
    assert torch.allclose(grown, want, atol=1e-5)
    # training at 28 x 28 takes its mask loss on 28 x 28 targets
    f, t = _frame_and_target()
    losses = fine.train()([f["img"]], [t])
    assert torch.isfinite(losses["loss_mask"]) and losses["loss_mask"] > 0
    # the input's size may change too (no weight depends on it); any other change of the model
    # is refused, naming the setting
    larger = OcclusionSegmentationModel(ModelConfig(**{**SMALL, "min_size": 240}, mask_size=28))
    assert load_init_weights(larger, blob, "small.pt") == new
    # so may how training samples its ROIs: the same weights, loaded exactly
    sampled = OcclusionSegmentationModel(ModelConfig(**{**SMALL, "roi_batch": 64},
                                                     mask_size=28, roi_pos_fraction=0.5))
    assert load_init_weights(sampled, blob, "small.pt") == new
    assert torch.equal(sampled.state_dict()["roi_heads.cls_score.weight"],
                       small.state_dict()["roi_heads.cls_score.weight"])
    wider = OcclusionSegmentationModel(ModelConfig(**{**SMALL, "width": 16}, mask_size=28))
    with pytest.raises(CheckpointError, match="small.pt: .* differs .* in width"):
        load_init_weights(wider, blob, "small.pt")
    with pytest.raises(ValueError, match="mask_size must be 14 or 28"):
        ModelConfig(**SMALL, mask_size=21)


def test_inference_runs_channels_last_with_the_numbers_of_the_default_layout():
    torch.manual_seed(0)
    # the shipped width: at width 8 the CPU's convolution falls back to a path that returns
    # the default layout
    model = OcclusionSegmentationModel(ModelConfig(**{**SMALL, "width": 24}, mask_size=28,
                                                   mask_fine_stride=4))
    model.set_inference(score_thresh=0.0)
    # the same model in the default layout throughout: weights, and the backbone in training
    # mode (group norm computes the same in either mode)
    ref = copy.deepcopy(model).to(memory_format=torch.contiguous_format)
    ref.eval().backbone.train()
    assert model.backbone.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    f, _ = _frame_and_target()
    img = torch.from_numpy(f["img"]).permute(2, 0, 1)[None].float().contiguous()
    with torch.no_grad():
        want = ref.backbone.levels(img)
        seen = model.eval().backbone.levels(img)
        for s in (4, 8, 16):
            assert want[s].is_contiguous()
            assert seen[s].is_contiguous(memory_format=torch.channels_last)
            torch.testing.assert_close(seen[s], want[s], rtol=1e-4, atol=1e-4)  # float32 sums
        out, expected = model([f["img"]])[0], ref([f["img"]])[0]
    assert len(out["boxes"]) > 0
    torch.testing.assert_close(out["boxes"], expected["boxes"], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(out["scores"], expected["scores"], rtol=1e-4, atol=1e-5)
    assert (out["masks"] != expected["masks"]).float().mean() < 1e-3


@pytest.mark.parametrize("stride", [4, 8])
def test_a_fine_backbone_level_added_to_the_mask_head_starts_at_zero_and_then_learns(stride):
    torch.manual_seed(0)
    coarse = OcclusionSegmentationModel(ModelConfig(**SMALL, mask_size=28)).eval()
    torch.manual_seed(1)
    fine = OcclusionSegmentationModel(
        ModelConfig(**SMALL, mask_size=28, mask_fine_stride=stride)).eval()
    blob = {"model_config": coarse.config.to_dict(), "model": coarse.state_dict()}
    assert load_init_weights(fine, blob, "coarse.pt") == [
        "roi_heads.mask_fine.fuse.bias", "roi_heads.mask_fine.fuse.weight",
        "roi_heads.mask_fine.out.bias", "roi_heads.mask_fine.out.weight"]
    f, t = _frame_and_target()
    img = torch.from_numpy(f["img"]).permute(2, 0, 1)
    levels = fine.backbone.levels(img[None].float())
    H, W = img.shape[-2:]
    assert {s: tuple(v.shape[-2:]) for s, v in levels.items()} == {
        s: (-(-H // s), -(-W // s)) for s in (4, 8, 16)}
    # grown from the checkpoint, it detects and segments exactly as the checkpoint did
    with torch.no_grad():
        a, b = coarse([f["img"]])[0], fine([f["img"]])[0]
    assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["masks"], b["masks"])
    # training reaches the zero-initialised output layer, and once it is not zero the fine
    # features change the mask logits
    losses = fine.train()([f["img"]], [t])
    fine.total_loss(losses).backward()
    out = fine.roi_heads.mask_fine.out
    assert out.weight.grad.abs().sum() > 0
    with torch.no_grad():
        out.weight.normal_()
        x5 = torch.randn(2, fine.roi_heads.cls_score.in_features, 7, 7)
        c_fine = levels[stride].shape[1]
        labels = torch.tensor([1, 2])
        m0 = fine.roi_heads._masks(x5, labels, torch.zeros(2, c_fine, 28, 28))
        m1 = fine.roi_heads._masks(x5, labels, torch.ones(2, c_fine, 28, 28))
    assert not torch.allclose(m0, m1)
    with pytest.raises(ValueError, match="mask_fine_stride must be 0, 4 or 8"):
        ModelConfig(**SMALL, mask_fine_stride=16)


def test_eval_mode_returns_detections_at_the_input_size():
    torch.manual_seed(0)
    model = OcclusionSegmentationModel(ModelConfig(**{**SMALL, "min_size": 96, "max_size": 128}))
    model.eval().set_inference(score_thresh=0.0, max_detections=7)
    f, _ = _frame_and_target()
    out = model([f["img"], f["img"][:160, :200]])
    for o, shape in zip(out, [(192, 256), (160, 200)]):
        n = len(o["boxes"])
        assert 0 < n <= 7
        assert o["masks"].shape == (n, *shape) and o["masks"].dtype == torch.uint8
        assert set(torch.unique(o["masks"]).tolist()) <= {0, 1, 2}
        assert o["labels"].min() >= 1 and o["labels"].max() <= 5
        assert torch.all(o["scores"][:-1] >= o["scores"][1:])
        assert o["sem_visible"].shape == shape and o["sem_occluded"].shape == (5, *shape)
        for box, mask in zip(o["boxes"], o["masks"]):  # a mask never leaves its box
            ys, xs = torch.nonzero(mask, as_tuple=True)
            if len(ys):
                assert ys.min() >= box[0].floor() and ys.max() < box[2].ceil()
                assert xs.min() >= box[1].floor() and xs.max() < box[3].ceil()


@pytest.mark.parametrize("fine_stride", [0, 4])
def test_mirrored_masks_on_a_mirror_symmetric_image_mirror_with_their_boxes(fine_stride):
    # On an image that is its own mirror (over the whole padded width), the averaged mask of a
    # box, mirrored, must be the averaged mask of the mirrored box: it holds for any weights
    # only when boxes and features are mirrored consistently. A box centred on the axis gets
    # a mirror-symmetric mask.
    torch.manual_seed(0)
    model = OcclusionSegmentationModel(ModelConfig(**SMALL, mask_size=28,
                                                   mask_fine_stride=fine_stride)).eval()
    with torch.no_grad():  # weights that do use the fine level, when there is one
        if fine_stride:
            model.roi_heads.mask_fine.out.weight.normal_()
    half = torch.rand(3, 192, 128)
    batch = torch.cat([half, half.flip(-1)], dim=-1)[None]  # 192 x 256: a multiple of 16
    boxes = torch.tensor([[20.0, 30.0, 120.0, 100.0], [20.0, 156.0, 120.0, 226.0],
                          [50.0, 88.0, 150.0, 168.0]])  # a box, its mirror, one on the axis
    labels = torch.tensor([2, 2, 4])
    levels = model.backbone.levels(batch)
    plain = model.roi_heads.mask_probs(levels, boxes, labels)
    assert not torch.allclose(plain[0], plain[1].flip(-1), atol=1e-3)  # not symmetric alone
    dets = [{"boxes": boxes, "labels": labels, "mask_probs": plain.clone()},
            {"boxes": boxes[:0], "labels": labels[:0], "mask_probs": plain[:0]}]
    model._add_mirrored_masks(torch.cat([batch, batch]), dets, ("h",))
    averaged = dets[0]["mask_probs"]
    assert torch.allclose(averaged[0], averaged[1].flip(-1), atol=1e-5)
    assert torch.allclose(averaged[2], averaged[2].flip(-1), atol=1e-5)
    assert torch.allclose(averaged[0], 0.5 * (plain[0] + plain[1].flip(-1)), atol=1e-5)
    assert torch.allclose(averaged.sum(1), torch.ones(3, 28, 28), atol=1e-5)  # still a softmax
    assert len(dets[1]["mask_probs"]) == 0


def test_masks_averaged_over_all_three_mirrors_mirror_with_their_boxes():
    # The same on an image that is its own mirror left-right and top-bottom: a box and its
    # three mirror images get each other's averaged masks, mirrored, and each average is the
    # mean of the four plain masks mirrored back. A box centred on both axes gets a mask
    # symmetric in both.
    torch.manual_seed(1)
    model = OcclusionSegmentationModel(ModelConfig(**SMALL, mask_size=28, mask_fine_stride=4)).eval()
    with torch.no_grad():
        model.roi_heads.mask_fine.out.weight.normal_()
    q = torch.rand(3, 96, 128)
    top = torch.cat([q, q.flip(-1)], dim=-1)
    batch = torch.cat([top, top.flip(-2)], dim=-2)[None]  # 192 x 256
    hp, wp = batch.shape[-2:]
    y1, x1, y2, x2 = 20.0, 30.0, 80.0, 100.0
    boxes = torch.tensor([[y1, x1, y2, x2], [y1, wp - x2, y2, wp - x1],
                          [hp - y2, x1, hp - y1, x2], [hp - y2, wp - x2, hp - y1, wp - x1],
                          [56.0, 88.0, 136.0, 168.0]])  # a box, its h, v and hv mirrors, one centred
    labels = torch.tensor([3, 3, 3, 3, 1])
    plain = model.roi_heads.mask_probs(model.backbone.levels(batch), boxes, labels)
    dets = [{"boxes": boxes, "labels": labels, "mask_probs": plain.clone()}]
    model._add_mirrored_masks(batch, dets, ("h", "v", "hv"))
    avg = dets[0]["mask_probs"]
    assert torch.allclose(avg[1], avg[0].flip(-1), atol=1e-5)
    assert torch.allclose(avg[2], avg[0].flip(-2), atol=1e-5)
    assert torch.allclose(avg[3], avg[0].flip(-2, -1), atol=1e-5)
    mean = (plain[0] + plain[1].flip(-1) + plain[2].flip(-2) + plain[3].flip(-2, -1)) / 4
    assert torch.allclose(avg[0], mean, atol=1e-5)
    assert torch.allclose(avg[4], avg[4].flip(-1), atol=1e-5)
    assert torch.allclose(avg[4], avg[4].flip(-2), atol=1e-5)
    assert not torch.allclose(plain[4], plain[4].flip(-2), atol=1e-3)


def test_mirrors_are_named_and_checked():
    model = OcclusionSegmentationModel(ModelConfig(**SMALL))
    assert model.mask_mirrors == ()
    model.set_inference(mask_mirrors=("h", "v", "hv"))
    assert model.mask_mirrors == ("h", "v", "hv")
    with pytest.raises(ValueError, match="unknown mirrors.*valid"):
        model.set_inference(mask_mirrors=("d",))


def test_checkpoint_round_trip(tmp_path):
    torch.manual_seed(1)
    model = OcclusionSegmentationModel(ModelConfig(**SMALL)).eval()
    model.set_inference(score_thresh=0.0)
    names = ["__background__"] + [f"c{i}" for i in range(1, 6)]
    save_checkpoint(tmp_path / "m.pt", model, names, iter=7)
    loaded, loaded_names, blob = load_model(tmp_path / "m.pt")
    assert loaded_names == names and blob["iter"] == 7 and loaded.config == model.config
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    loaded.set_inference(score_thresh=0.0)
    f, _ = _frame_and_target()
    with torch.no_grad():
        a, b = model([f["img"]])[0], loaded([f["img"]])[0]
    assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["masks"], b["masks"])
    assert not list(tmp_path.glob(".*tmp"))  # the atomic write left nothing behind


def test_bad_checkpoints_give_one_line_errors_naming_the_file(tmp_path):
    model = OcclusionSegmentationModel(ModelConfig(**SMALL))
    save_checkpoint(tmp_path / "good.pt", model, ["__background__"] + list("abcde"))
    data = (tmp_path / "good.pt").read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    (tmp_path / "text.pt").write_text("hello")
    (tmp_path / "empty.pt").write_bytes(b"")
    for name, what in [("missing.pt", "no such checkpoint"),
                       ("truncated.pt", "not a readable checkpoint (truncated or corrupt)"),
                       ("foreign.pt", "not an occlusion segmentation checkpoint"),
                       ("text.pt", "(not a torch checkpoint: it does not begin as one)"),
                       ("empty.pt", "(the file is empty)")]:
        with pytest.raises(CheckpointError) as e:
            load_model(tmp_path / name)
        msg = str(e.value)
        assert name in msg and what in msg and "\n" not in msg
        with pytest.raises(CheckpointError, match=name):
            LearnedSegmenter(tmp_path / name)


def _torchvision_resnet18_state_dict(seed=0):
    """The parameter names and shapes of torchvision's resnet18, written out from its layout."""
    g = torch.Generator().manual_seed(seed)
    sd = {}

    def bn(prefix, n):
        sd[prefix + ".weight"] = torch.rand(n, generator=g) + 0.5
        sd[prefix + ".bias"] = torch.randn(n, generator=g)
        sd[prefix + ".running_mean"] = torch.randn(n, generator=g)
        sd[prefix + ".running_var"] = torch.rand(n, generator=g) + 0.5
        sd[prefix + ".num_batches_tracked"] = torch.tensor(100)

    sd["conv1.weight"] = torch.randn(64, 3, 7, 7, generator=g)
    bn("bn1", 64)
    inplanes = 64
    for layer, planes in zip(range(1, 5), (64, 128, 256, 512)):
        for block in range(2):
            p = f"layer{layer}.{block}"
            cin = inplanes if block == 0 else planes
            sd[p + ".conv1.weight"] = torch.randn(planes, cin, 3, 3, generator=g)
            bn(p + ".bn1", planes)
            sd[p + ".conv2.weight"] = torch.randn(planes, planes, 3, 3, generator=g)
            bn(p + ".bn2", planes)
            if block == 0 and layer > 1:
                sd[p + ".downsample.0.weight"] = torch.randn(planes, cin, 1, 1, generator=g)
                bn(p + ".downsample.1", planes)
        inplanes = planes
    sd["fc.weight"] = torch.randn(1000, 512, generator=g)
    sd["fc.bias"] = torch.randn(1000, generator=g)
    return sd


def test_torchvision_resnet_weights_load(tmp_path):
    sd = _torchvision_resnet18_state_dict()
    torch.save(sd, tmp_path / "resnet18.pth")
    model = OcclusionSegmentationModel(ModelConfig(n_fg_class=3, width=64, norm="frozen_bn"))
    load_torchvision_resnet(model, tmp_path / "resnet18.pth")
    assert torch.equal(model.backbone.conv1.weight, sd["conv1.weight"])
    assert torch.equal(model.backbone.layer3[1].bn2.running_var, sd["layer3.1.bn2.running_var"])
    for res5 in (model.roi_heads.res5, model.semantic_head.res5):
        assert torch.equal(res5[0].downsample[0].weight, sd["layer4.0.downsample.0.weight"])
        assert torch.equal(res5[1].conv2.weight, sd["layer4.1.conv2.weight"])
    narrow = OcclusionSegmentationModel(ModelConfig(n_fg_class=3, width=32, norm="frozen_bn"))
    with pytest.raises(ValueError, match="shape mismatch"):
        load_torchvision_resnet(narrow, tmp_path / "resnet18.pth")
    with pytest.raises(ValueError, match="frozen_bn"):
        load_torchvision_resnet(OcclusionSegmentationModel(ModelConfig(n_fg_class=3, width=64)),
                                tmp_path / "resnet18.pth")


def test_mask_nms_by_hand():
    a = np.zeros((1, 10), bool)
    a[0, :6] = True
    b = np.zeros((1, 10), bool)
    b[0, 2:8] = True  # IoU with a: 4 / 8 = 0.5 > 0.3: the lower score goes
    c = np.zeros((1, 10), bool)
    c[0, 5:10] = True  # IoU with a: 1 / 10
    # b (0.9) is kept; a overlaps b by 0.5 -> dropped; c overlaps b by 3 / 8 -> dropped
    assert mask_nms(np.stack([a, b, c]), [0.6, 0.9, 0.7], 0.3) == [1]
    assert mask_nms(np.stack([a, c]), [0.6, 0.7], 0.3) == [1, 0]
    assert mask_nms(np.zeros((0, 1, 10), bool), [], 0.3) == []


class _NoTruth(Observation):
    """An observation whose ground truth must not be touched."""

    @property
    def truth(self):
        raise AssertionError("the segmenter read the ground truth")

    @truth.setter
    def truth(self, value):
        pass


def test_learned_segmenter_filters_like_the_robot(tmp_path):
    names = ["__background__"] + [f"c{i}" for i in range(1, 6)]
    save_checkpoint(tmp_path / "m.pt", OcclusionSegmentationModel(ModelConfig(**SMALL)), names)
    seg = LearnedSegmenter(tmp_path / "m.pt")
    assert seg.model.roi_heads.score_thresh == 0.5 and seg.model.roi_heads.nms_thresh == 0.3
    assert seg.model.mask_mirrors == ("h",)  # the robot averages masks with the mirror image's
    # more proposals than the checkpoint keeps (64), for the heavily hidden objects
    assert seg.model.rpn.post_nms_test == ROBOT_PROPOSALS > ModelConfig().rpn_post_nms_test
    # the robot completes its masks (perception.completion, tested in
    # test_perception_completion); the filters are tested here on the network's masks alone
    assert seg.complete is ROBOT_COMPLETES is True
    seg = LearnedSegmenter(tmp_path / "m.pt", complete=False)
    assert LearnedSegmenter(tmp_path / "m.pt", mask_mirrors=()).model.mask_mirrors == ()
    assert LearnedSegmenter(tmp_path / "m.pt", proposals=32).model.rpn.post_nms_test == 32
    H, W = 20, 30
    masks = torch.zeros((4, H, W), dtype=torch.uint8)
    masks[0, 2:10, 2:10] = 1  # fully visible
    masks[0, 10:12, 2:10] = 2
    masks[1, 3:10, 3:10] = 1  # the same object again, lower score: mask NMS drops it
    masks[2, 12:20, 12:30] = 2  # 1 visible pixel of 145: visible ratio <= 0.1, dropped
    masks[2, 12, 12] = 1
    masks[3, 0:4, 20:30] = 1  # elsewhere
    masks[3, 4:8, 20:30] = 2
    boxes = torch.tensor([[2.0, 2, 12, 10], [3, 3, 10, 10], [12, 12, 20, 30], [0, 20, 8, 30]])
    fake = {"boxes": boxes, "labels": torch.tensor([1, 1, 2, 3]),
            "scores": torch.tensor([0.95, 0.9, 0.8, 0.6]), "masks": masks}
    seg.model = lambda images: [fake]
    obs = _NoTruth(rgb=np.zeros((H, W, 3), np.uint8), depth=np.zeros((H, W), np.float32),
                   K=np.eye(3), cam_pose=np.eye(4))
    out = seg.segment(obs)
    assert [i.label for i in out] == [1, 3] and [i.name for i in out] == ["c1", "c3"]
    assert out[0].bbox == (2.0, 2.0, 12.0, 10.0) and out[1].bbox == (0.0, 20.0, 8.0, 30.0)
    assert out[0].visible.dtype == bool and out[0].occluded.sum() == 16
    assert out[1].occluded_ratio == pytest.approx(0.5)


def test_learned_segmenter_runs_the_model_on_a_full_frame(tmp_path):
    names = ["__background__"] + [f"c{i}" for i in range(1, 6)]
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "m.pt", OcclusionSegmentationModel(ModelConfig(**SMALL)), names)
    seg = LearnedSegmenter(tmp_path / "m.pt", score_thresh=0.0, complete=False)
    rgb = toy_frame(np.random.default_rng(0), [1, 2], size=(480, 640), side=(100, 200))["img"]
    obs = _NoTruth(rgb=rgb, depth=np.zeros((480, 640), np.float32), K=np.eye(3),
                   cam_pose=np.eye(4))
    for inst in seg.segment(obs):
        assert inst.visible.shape == (480, 640) and 1 <= inst.label <= 5
        assert inst.visible.sum() / (inst.visible.sum() + inst.occluded.sum()) > 0.1


@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    write_toy_dataset(root, n_piles=2, frames_per_pile=2, n_fg=5, seed=2)
    return root


def _tiny_train_config(data, out, iters, **kw):
    return TrainConfig(data=str(data), out=str(out), iters=iters, lr=0.01, warmup_iters=2,
                       eval_every=1000, checkpoint_every=3, log_every=1, seed=4,
                       val_fraction=0.5, model={k: v for k, v in SMALL.items()
                                                if k != "n_fg_class"}, **kw)


def test_resumed_training_continues_the_same_run(toy_data, tmp_path, monkeypatch):
    import perception.train as train_module
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: bitwise reproducible sums
    try:
        train(_tiny_train_config(toy_data, tmp_path / "whole", 6), progress=False)
        frame_order = train_module._frame_order

        def interrupted(n_frames, seed, it):  # the run dies during its 5th iteration
            if it == 4:
                raise KeyboardInterrupt
            return frame_order(n_frames, seed, it)

        monkeypatch.setattr(train_module, "_frame_order", interrupted)
        with pytest.raises(KeyboardInterrupt):
            train(_tiny_train_config(toy_data, tmp_path / "cut", 6), progress=False)
        monkeypatch.setattr(train_module, "_frame_order", frame_order)
        train(_tiny_train_config(toy_data, tmp_path / "cut", 6), resume=True, progress=False)
    finally:
        torch.set_num_threads(n)
    a, _, blob_a = load_model(tmp_path / "whole" / "last.pt")
    b, _, blob_b = load_model(tmp_path / "cut" / "last.pt")
    assert blob_a["iter"] == blob_b["iter"] == 6
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-6, msg=k)
    logs = [json.loads(line) for line in (tmp_path / "cut" / "log.jsonl").read_text().splitlines()]
    assert [r["iter"] for r in logs if "loss" in r] == [1, 2, 3, 4, 5, 6]
    assert [r["iter"] for r in logs if "val" in r] == [6]
    config = json.loads((tmp_path / "cut" / "config.json").read_text())
    assert config["train_config"]["seed"] == 4 and len(config["val_piles"]) == 1
    assert [r["iter"] for r in config["resumed"]] == [3]  # the resume is on the record


def test_bf16_autocast_trains_with_nearly_the_same_losses(toy_data, tmp_path, one_thread):
    # bfloat16 keeps 8 bits of mantissa: the first iteration's losses, from the same weights and
    # frame, agree with float32 to about a percent; the weights stay float32.
    runs = {}
    for bf16 in (False, True):
        out = tmp_path / str(bf16)
        train(_tiny_train_config(toy_data, out, 1, bf16=bf16), progress=False)
        runs[bf16] = json.loads((out / "log.jsonl").read_text().splitlines()[0])
        _, _, blob = load_model(out / "last.pt")
        assert all(v.dtype == torch.float32 for v in blob["model"].values()
                   if v.is_floating_point())
    for key in ("loss_cls", "loss_mask", "loss_rpn_cls", "loss"):
        assert runs[True][key] == pytest.approx(runs[False][key], rel=0.03), key
    assert runs[True]["loss"] != runs[False]["loss"]  # the autocast did take effect


def test_train_command_line_errors(toy_data, tmp_path, capsys):
    assert train_main(["--data", str(toy_data), "--out", str(tmp_path / "r"),
                       "--set", "no_such_field=3"]) == 2
    assert "no_such_field" in capsys.readouterr().err
    assert train_main(["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")]) == 2
    assert "nowhere" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        train_main(["--data", str(toy_data), "--out", str(tmp_path / "r"), "--iters", "0"])
    assert e.value.code == 2
    train(_tiny_train_config(toy_data, tmp_path / "r2", 1), progress=False)
    assert train_main(["--data", str(toy_data), "--out", str(tmp_path / "r2"), "--iters", "1"]) \
        == 2
    assert "--resume" in capsys.readouterr().err


@pytest.mark.parametrize("native", [False, True])
def test_bf16_on_a_cpu_without_it_warns(toy_data, tmp_path, capsys, monkeypatch, native):
    import perception.train as train_module
    assert isinstance(train_module.native_bf16(), bool)  # this machine's answer, whichever
    monkeypatch.setattr(train_module, "native_bf16", lambda: native)
    argv = ["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r"), "--bf16"]
    assert train_main(argv) == 2  # the run itself fails on the missing data, after the check
    err = capsys.readouterr().err
    assert ("no native bfloat16" in err) is not native and "nowhere" in err


def test_evaluate_command_line(toy_data, tmp_path, capsys):
    names = read_class_names(toy_data)
    torch.manual_seed(0)
    model = OcclusionSegmentationModel(ModelConfig(**SMALL))
    save_checkpoint(tmp_path / "m.pt", model, names)
    pred_dir = tmp_path / "pred"
    assert evaluate_main(["--checkpoint", str(tmp_path / "m.pt"), "--data", str(toy_data),
                          "--json", "--score-thresh", "0", "--save-predictions",
                          str(pred_dir)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert set(result["piles"]) == {"pile_000000", "pile_000001"} and result["n_frames"] == 4
    assert result["decoding"] == SCORED.to_dict()
    for k in ("mpq", "msq", "mdq", "map", "miou_vis", "miou_occ"):
        assert k in result["mean"]
    ds = OcclusionDataset(toy_data)
    for ref in ds.refs:
        with np.load(pred_dir / ref.pile / ref.path.name) as z:
            assert {"img", "labels", "bboxes", "masks", "scores"} <= set(z.files)
            assert z["masks"].shape[1:] == (192, 256) and len(z["scores"]) == len(z["labels"])
    assert read_class_names(pred_dir) == names
    # the saved predictions, scored with the metric directly, give the reported figures
    for pile, reported in result["piles"].items():
        frames = []
        for ref in [r for r in ds.refs if r.pile == pile]:
            with np.load(pred_dir / ref.pile / ref.path.name) as p, np.load(ref.path) as g:
                frames.append(({"labels": p["labels"], "scores": p["scores"],
                                "masks": p["masks"]}, {"labels": g["labels"], "masks": g["masks"]}))
        assert panoptic_quality(frames)["mpq"] == pytest.approx(reported["mpq"], nan_ok=True)
    # --raw: every detection over the score threshold is scored, as it came
    assert evaluate_main(["--checkpoint", str(tmp_path / "m.pt"), "--data", str(toy_data),
                          "--json", "--score-thresh", "0", "--raw", "--save-predictions",
                          str(tmp_path / "raw")]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert raw["decoding"] == RAW.to_dict()
    n_raw = n_scored = 0
    for ref in ds.refs:
        with np.load(tmp_path / "raw" / ref.pile / ref.path.name) as r, \
                np.load(pred_dir / ref.pile / ref.path.name) as s:
            n_raw, n_scored = n_raw + len(r["labels"]), n_scored + len(s["labels"])
    assert n_raw > n_scored  # an untrained model's many overlapping boxes: the filters drop some
    assert result["mask_mirrors"] == []
    assert raw["inference"]["score_thresh"] == 0.0  # the settings that ran are recorded
    # --complete needs each frame's camera, which toy frames lack, and the robot's instances
    assert evaluate_main(["--checkpoint", str(tmp_path / "m.pt"), "--data", str(toy_data),
                          "--json", "--score-thresh", "0", "--complete"]) == 2
    assert "needs the frame's depth, K and cam_pose" in capsys.readouterr().err
    with pytest.raises(SystemExit) as usage:
        evaluate_main(["--data", str(toy_data), "--complete", "--raw"])
    assert usage.value.code == 2
    capsys.readouterr()
    # --mirrors: the masks change, the detections do not (the same boxes, scored raw)
    assert evaluate_main(["--checkpoint", str(tmp_path / "m.pt"), "--data", str(toy_data),
                          "--json", "--score-thresh", "0", "--raw", "--mirrors", "hv,h",
                          "--save-predictions", str(tmp_path / "mirrored")]) == 0
    assert json.loads(capsys.readouterr().out)["mask_mirrors"] == ["hv", "h"]
    masks_differ = False
    for ref in ds.refs:
        with np.load(tmp_path / "raw" / ref.pile / ref.path.name) as r, \
                np.load(tmp_path / "mirrored" / ref.pile / ref.path.name) as m:
            assert np.array_equal(r["labels"], m["labels"]) and np.allclose(r["scores"], m["scores"])
            masks_differ |= not np.array_equal(r["masks"], m["masks"])
    assert masks_differ
    # the inference settings that ran are recorded, the asked-for and the checkpoint's alike
    assert evaluate_main(["--checkpoint", str(tmp_path / "m.pt"), "--data", str(toy_data),
                          "--json", "--raw", "--proposals", "7"]) == 0
    inference = json.loads(capsys.readouterr().out)["inference"]
    assert inference["proposals"] == 7 and inference["score_thresh"] == 0.05
    assert evaluate_main(["--checkpoint", str(tmp_path / "missing.pt"), "--data",
                          str(toy_data)]) == 2
    err = capsys.readouterr().err
    assert "missing.pt" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as exc:
        evaluate_main(["--data", str(toy_data), "--mirrors", "h,d"])
    assert exc.value.code == 2 and "unknown mirror d; valid: h, v, hv" in capsys.readouterr().err


@pytest.mark.parametrize("depth", [34, 50])
def test_deeper_backbones_train_and_detect(depth):
    torch.manual_seed(0)
    model = OcclusionSegmentationModel(ModelConfig(**{**SMALL, "depth": depth}))
    c5 = 8 * 8 * (4 if depth == 50 else 1)  # res5 channels: width * 8 * expansion
    assert model.roi_heads.cls_score.in_features == c5
    assert len(model.backbone.layer3) == 6 and len(model.roi_heads.res5) == 3
    f, t = _frame_and_target()
    model.total_loss(model([f["img"]], [t])).backward()
    model.eval().set_inference(score_thresh=0.0, max_detections=3)
    assert len(model([f["img"]])[0]["boxes"]) == 3


def test_an_rgbd_model_grown_from_an_rgb_checkpoint_starts_as_it_and_then_reads_depth(tmp_path):
    torch.manual_seed(0)
    rgb_model = OcclusionSegmentationModel(ModelConfig(**SMALL)).eval()
    torch.manual_seed(1)
    rgbd_model = OcclusionSegmentationModel(ModelConfig(**SMALL, rgbd=True)).eval()
    assert rgbd_model.backbone.conv1.weight.shape[1] == 4
    blob = {"model_config": rgb_model.config.to_dict(), "model": rgb_model.state_dict()}
    assert load_init_weights(rgbd_model, blob, "rgb.pt") == []  # no new layer, a wider conv1
    stem = rgbd_model.backbone.conv1.weight
    assert torch.equal(stem[:, :3], rgb_model.backbone.conv1.weight)
    assert not stem[:, 3].any()
    f, t = _frame_and_target()
    image = model_image(f["img"], f["depth"], rgbd=True)
    assert image.shape == f["img"].shape[:2] + (4,) and image.dtype == np.float32
    with torch.no_grad():
        a, b = rgb_model([f["img"]])[0], rgbd_model([image])[0]
    assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["masks"], b["masks"])
    # training reaches the depth weights, and once they are not zero the depth moves the output
    rgbd_model.train()
    rgbd_model.total_loss(rgbd_model([image], [t])).backward()
    assert stem.grad[:, 3].abs().sum() > 0
    with torch.no_grad():
        stem[:, 3].normal_()
        flat = model_image(f["img"], np.full_like(f["depth"], 0.8), rgbd=True)
        x = [torch.from_numpy(im).permute(2, 0, 1) for im in (image, flat)]
        levels = [rgbd_model.backbone(rgbd_model.transform([xi])[0]) for xi in x]
    assert not torch.allclose(*levels)
    # an RGB-D model refuses an RGB image, and an RGB-D checkpoint cannot start an RGB model
    with pytest.raises(ValueError, match="H x W x 4 image"):
        rgbd_model.eval()([f["img"]])
    with pytest.raises(ValueError, match="has no depth image"):
        model_image(f["img"], None, rgbd=True)
    back = {"model_config": rgbd_model.config.to_dict(), "model": rgbd_model.state_dict()}
    with pytest.raises(CheckpointError, match="rgbd.pt: an RGB-D checkpoint"):
        load_init_weights(OcclusionSegmentationModel(ModelConfig(**SMALL)), back, "rgbd.pt")
    # the robot's segmenter feeds it the observation's depth image
    names = ["__background__"] + [f"c{i}" for i in range(1, 6)]
    save_checkpoint(tmp_path / "rgbd.pt", rgbd_model, names)
    seg = LearnedSegmenter(tmp_path / "rgbd.pt", score_thresh=0.0, mask_mirrors=(), complete=False)
    obs = _NoTruth(rgb=f["img"], depth=f["depth"], K=np.eye(3), cam_pose=np.eye(4))
    with torch.no_grad():
        want = rgbd_model.eval()([image])[0]
    got = seg.segment(obs)
    assert len(got) <= len(want["boxes"])
    assert {i.label for i in got} <= set(want["labels"].tolist())


def test_the_depth_channel_is_metres_from_the_median_in_units_of_five_centimetres():
    depth = torch.tensor([[0.8, 0.8, 0.8], [0.8, 0.7, 0.7], [0.8, 0.8, 0.0]])
    # valid: six 0.8 and two 0.7, median 0.8; the hole (0) reads as the median
    want = torch.tensor([[0.0, 0.0, 0.0], [0.0, -2.0, -2.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(normalise_depth(depth), want)
    assert not normalise_depth(torch.full((2, 2), float("nan"))).any()
    # in the batch it follows the three normalised colours
    image = torch.cat([torch.full((3, 3, 3), 255.0), depth[None]])
    batch, sizes, _, _ = Transform(3, 3, size_divisible=1)([image])
    assert batch.shape == (1, 4, 3, 3) and sizes == [(3, 3)]
    torch.testing.assert_close(batch[0, 3], want)


def test_an_rgbd_model_trains_and_evaluates_on_the_depth_of_the_frames(toy_data, tmp_path):
    ds = OcclusionDataset(toy_data, rgbd=True)
    image, target, ref = ds[0]
    with np.load(ref.path) as z:
        assert np.array_equal(image[..., 3], z["depth"])
        assert np.array_equal(image[..., :3], z["img"])
    cfg = _tiny_train_config(toy_data, tmp_path / "rgbd", 2)
    cfg.model["rgbd"] = True
    train(cfg, progress=False)
    model, _, _ = load_model(tmp_path / "rgbd" / "last.pt")
    assert model.config.rgbd
    with pytest.raises(ValueError, match="reads RGB-D images: build the dataset with rgbd=True"):
        evaluate_model(model, OcclusionDataset(toy_data))
    assert evaluate_main(["--checkpoint", str(tmp_path / "rgbd" / "last.pt"),
                          "--data", str(toy_data), "--json"]) == 0


def test_the_occluded_loss_balances_the_rare_occluded_pixels_by_hand():
    import math

    import torch

    from perception.model.semantic_head import occluded_loss
    from perception.model.transform import IGNORE
    logits = torch.zeros((1, 3, 4, 4), requires_grad=True)
    target = torch.zeros((1, 3, 4, 4), dtype=torch.long)
    target[0, 0, 0, :2] = 1  # class 1: 2 occluded pixels of 16
    target[0, 2] = IGNORE  # class 3: all padding
    loss = occluded_loss(logits, target)
    # every pixel's cross-entropy is ln 2 at logit 0: ln 2 for the channel with occlusion
    # (half its positives' mean, half its negatives'), ln 2 for the one without
    assert loss.item() == pytest.approx(2 * math.log(2))
    loss.backward()
    g = logits.grad[0]
    # d/dz of the cross-entropy is sigmoid(z) - t = -1/2 or +1/2; weighted 1/2 · 1/2 for each
    # of the 2 positives, 1/2 · 1/14 for each of the 14 negatives, 1/16 in the other channel
    assert g[0, 0, 0].item() == pytest.approx(-0.125)
    assert g[0, 3, 3].item() == pytest.approx(0.5 / 14 * 0.5)
    assert g[1, 2, 2].item() == pytest.approx(0.5 / 16)
    assert g[2].abs().max().item() == 0.0
