"""The network, the losses and a tiny overfit (issue 5)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("numba")

from direg3d.geometry import default_rig  # noqa: E402
from direg3d.handmodel import HandModel  # noqa: E402
from direg3d.model import Direg3dNet, NetworkConfig  # noqa: E402
from direg3d.synth.cli import SynthCommand, run  # noqa: E402
from direg3d.synth.dataset import SynthDataset  # noqa: E402
from direg3d.train import losses as L  # noqa: E402
from direg3d.train.data import Batcher, Normalizers  # noqa: E402
from direg3d.train.projection import project_fisheye  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("modeldata")
    run(SynthCommand(out=out, frames=40, seed=3, workers=1, frames_per_shard=40))
    return SynthDataset(out)


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return Direg3dNet(
        HandModel.default(), NetworkConfig(backbone="resnet6_w8", fused=64, latent=16)
    )


def test_torch_projection_matches_numpy(rng):
    cam = default_rig()["left"].camera
    pts = rng.normal([0, 0.1, 0.4], 0.15, (500, 3))
    pts[:, 2] = np.abs(pts[:, 2]) + 0.05
    ref, valid = cam.project(pts)
    k = torch.as_tensor(cam.K, dtype=torch.float64)[None]
    d = torch.as_tensor(cam.distortion, dtype=torch.float64)[None]
    ours = project_fisheye(torch.as_tensor(pts)[None], k, d)[0].numpy()
    assert np.abs(ours[valid] - ref[valid]).max() < 1e-6


def test_outputs_shapes_and_one_backbone_call(tiny, data):
    b = Batcher(data, Normalizers.fit(data), 0).sample(12, 3)
    calls = []
    hook = tiny.backbone.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    mono, pair = tiny(b["crops"], b["meta"], b["pairs"], b["stereo"], with_decoder=True)
    hook.remove()
    assert calls == [12], "one backbone pass over all crops; the stereo heads reuse its features"
    n, p = 12, b["pairs"].shape[0]
    assert mono["keypoints"].shape == (n, 21, 3) and mono["vertices"].shape == (n, 818, 3)
    assert mono["logvar"].shape == (n, 21) and mono["vertices_decoder"].shape == (n, 818, 3)
    assert pair["keypoints"].shape == (p, 21, 3) and p == 3
    # virtual camera frame: an untrained net puts the wrist on the optical axis at the prior depth
    assert torch.allclose(mono["wrist"][:, 2].mean(), torch.tensor(0.45), atol=0.2)


def test_losses_zero_at_truth_and_grow(data, tiny):
    b = Batcher(data, Normalizers.fit(data), 1).sample(8, 2)
    gt = {k: b[k] for k in ("keypoints", "vertices", "keypoints_2d", "visibility", "meta_raw")}
    kp, v = gt["keypoints"], gt["vertices"]
    z = tiny.pose_mean
    assert float(L.keypoint_l1(kp, kp)) == 0
    assert float(L.bone_length_loss(kp, kp)) == 0
    # root-relative: zero at the truth and wherever the whole hand is moved
    assert float(L.root_relative_l1(kp, kp)) == 0
    assert float(L.root_relative_l1(kp + torch.tensor([0.01, -0.02, 0.05]), kp)) < 1e-7
    assert float(L.bone_angle_loss(kp, kp)) < 1e-5  # float32 rounding
    assert float(L.projection_loss(kp, gt["meta_raw"], gt["keypoints_2d"], gt["visibility"])) < 2e-4
    err = torch.linalg.vector_norm(torch.full_like(kp, 0.01), dim=-1)
    assert abs(float(L.variance_nll(kp + 0.01, kp, 2 * torch.log(err + 1e-4)))) < 1e-5
    assert float(L.regularisation(z.expand(4, 45), torch.zeros(4, 10), z)) == 0
    a, bb = b["pairs"][:, 0], b["pairs"][:, 1]
    xv0 = L.cross_view_loss(
        kp[a],
        b["stereo_raw"],
        gt["meta_raw"][a],
        gt["meta_raw"][bb],
        gt["keypoints_2d"][a],
        gt["keypoints_2d"][bb],
        gt["visibility"][a],
        gt["visibility"][bb],
    )
    assert float(xv0) < 2e-4
    for scale in (0.005, 0.02):
        off = kp + scale * torch.randn_like(kp)
        assert float(L.keypoint_l1(off, kp)) > 0
        assert float(L.bone_length_loss(off, kp)) > 0
        assert float(L.root_relative_l1(off, kp)) > 0
        assert float(L.bone_angle_loss(off, kp)) > 0
        assert (
            float(L.projection_loss(off, gt["meta_raw"], gt["keypoints_2d"], gt["visibility"]))
            > 1e-3
        )
        xv = L.cross_view_loss(
            off[a],
            b["stereo_raw"],
            gt["meta_raw"][a],
            gt["meta_raw"][bb],
            gt["keypoints_2d"][a],
            gt["keypoints_2d"][bb],
            gt["visibility"][a],
            gt["visibility"][bb],
        )
        assert float(xv) > float(xv0)
        assert float(L.keypoint_l1(v + scale, v)) > 0
    grow = [float(L.keypoint_l1(kp + s, kp)) for s in (0.001, 0.01, 0.1)]
    assert grow == sorted(grow)


def test_tiny_set_overfits(data):
    torch.manual_seed(0)
    net = Direg3dNet(
        HandModel.default(),
        NetworkConfig(backbone="resnet6_w8", fused=128, latent=16, decoder=False),
    )
    norm = Normalizers.fit(data)
    idx = np.arange(min(64, data.num_crops))
    batcher = Batcher(data, norm, 0)
    b = batcher.make(idx, np.zeros((0, 2), int), np.zeros(0, int))
    steps = 900
    opt = torch.optim.Adam(net.parameters(), lr=5e-3)
    # one-cycle to zero: at the end the weights settle and BatchNorm's running statistics match
    # the batch's, so eval mode sees what training fitted
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 5e-3, total_steps=steps, pct_start=0.15)
    w = L.LossWeights(mesh_param=0.2, variance=0.0)
    for _step in range(steps):
        mono, _ = net(b["crops"], b["meta"], b["pairs"], b["stereo"])
        t = {k: b[k] for k in ("keypoints", "vertices", "keypoints_2d", "visibility", "meta_raw")}
        loss = L.direg3d_losses(mono, t, w, net.pose_mean)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    with torch.no_grad():
        mono, _ = net(b["crops"], b["meta"], b["pairs"], b["stereo"])
    mkpe = 1000 * torch.linalg.vector_norm(mono["keypoints"] - b["keypoints"], dim=-1).mean()
    print(f"tiny overfit: {len(idx)} crops, MKPE {float(mkpe):.2f} mm")
    assert float(mkpe) < 5.0


def test_smoke_onnx_export(tiny, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    tiny.eval()

    class Wrapper(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, crops, meta):
            out = self.net.forward_head(self.net.forward_features(crops, meta))
            return out["keypoints"], out["vertices"]

    x = torch.rand(2, 1, 128, 128)
    m = torch.randn(2, 28) * 0.3
    wrapper = Wrapper(tiny).eval()  # export restores the wrapper's mode on return
    torch.onnx.export(
        wrapper,
        (x, m),
        str(tmp_path / "t.onnx"),
        input_names=["crops", "meta"],
        opset_version=17,
        dynamo=False,
    )
    sess = ort.InferenceSession(str(tmp_path / "t.onnx"), providers=["CPUExecutionProvider"])
    k, _ = sess.run(None, {"crops": x.numpy(), "meta": m.numpy()})
    with torch.no_grad():
        ref = wrapper(x, m)[0].numpy()
    assert np.abs(k - ref).max() < 1e-4


def test_mac_and_parameter_counts():
    from torch import nn

    from direg3d.model.complexity import count_macs, count_parameters

    net = nn.Sequential(nn.Conv2d(2, 4, 3, stride=2, padding=1), nn.Flatten(), nn.Linear(64, 5))
    x = torch.zeros(3, 2, 8, 8)
    # conv: 3 x 4 x 4 x 4 outputs x (2 x 3 x 3); linear: 3 rows x 64 x 5
    assert count_macs(net, x) == 3 * 64 * 18 + 3 * 64 * 5
    assert count_parameters(net) == (4 * 2 * 9 + 4) + (64 * 5 + 5)
    bb = Direg3dNet(HandModel.default(), NetworkConfig()).backbone
    macs = count_macs(bb, torch.zeros(1, 1, 128, 128))
    assert 0.015e9 < macs < 0.03e9  # resnet10_w16: about 0.02 GMAC per crop (issue 5)


def test_grown_network_computes_what_the_trained_one_did():
    import dataclasses

    from direg3d.model.transfer import grow_network

    torch.manual_seed(3)
    cfg = NetworkConfig(backbone="resnet6_w8", fused=64, latent=16)
    src = Direg3dNet(HandModel.default(), cfg).eval()
    with torch.no_grad():  # a trained-looking network: no parameter at its initial value
        for p in src.parameters():
            p.add_(0.05 * torch.randn_like(p))
    dst = Direg3dNet(HandModel.default(), dataclasses.replace(cfg, backbone="resnet6_w8_s4"))
    assert dst.backbone.out_dim == 16 * src.backbone.out_dim
    grow_network(src, dst).eval()
    x = torch.rand(4, 1, 128, 128)
    meta, stereo = torch.randn(4, 28), torch.randn(2, 12)
    pairs = torch.tensor([[0, 1], [2, 3]])
    with torch.no_grad():
        a, b = src(x, meta, pairs, stereo), dst(x, meta, pairs, stereo)
        fa, fb = src.backbone(x), dst.backbone(x)
    # the flattened feature averages back to the pooled one (channel-major cells)
    torch.testing.assert_close(fb.reshape(4, -1, 16).mean(-1), fa)
    for key in ("keypoints", "keypoints_param", "vertices"):
        torch.testing.assert_close(a[0][key], b[0][key], atol=1e-5, rtol=0)
        torch.testing.assert_close(a[1][key], b[1][key], atol=1e-5, rtol=0)
    # the grown network is a different function once its new weights train
    with torch.no_grad():
        dst.fusion[0].weight[:, :16].add_(0.5)
        assert (dst(x, meta, pairs, stereo)[0]["keypoints"] - a[0]["keypoints"]).abs().max() > 1e-4


def test_wider_grown_network_computes_what_the_trained_one_did_and_trains():
    import dataclasses

    from direg3d.model.transfer import grow_network

    torch.manual_seed(4)
    cfg = NetworkConfig(backbone="resnet6_w8", fused=64, latent=16)
    src = Direg3dNet(HandModel.default(), cfg).eval()
    with torch.no_grad():
        for p in src.parameters():
            p.add_(0.05 * torch.randn_like(p))
        for m in src.modules():  # trained-looking batch-norm statistics too
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
    # 8-16-16-32 -> 16-32-64-128 channels, and the averaged map -> flattened 4x4 cells
    dst = Direg3dNet(HandModel.default(), dataclasses.replace(cfg, backbone="resnet10_w16_s4"))
    grow_network(src, dst)
    x = torch.rand(4, 1, 128, 128)
    meta, stereo = torch.randn(4, 28), torch.randn(2, 12)
    pairs = torch.tensor([[0, 1], [2, 3]])
    for train_mode in (False, True):  # per-channel batch statistics: equal in training too
        src.train(train_mode), dst.train(train_mode)
        with torch.no_grad():
            a, b = src(x, meta, pairs, stereo), dst(x, meta, pairs, stereo)
        for key in ("keypoints", "keypoints_param", "vertices", "logvar"):
            torch.testing.assert_close(a[0][key], b[0][key], atol=2e-5, rtol=0)
            torch.testing.assert_close(a[1][key], b[1][key], atol=2e-5, rtol=0)
    # the new channels are live (not all zero) and silent only through zero weights, which the
    # first backward pass already moves
    conv = dst.backbone.stages[3][0].conv2.weight
    assert conv[32:].abs().sum() > 0 and conv[:32, 32:].abs().sum() == 0
    dst.train()
    dst(x, meta, pairs, stereo)[0]["keypoints"].square().sum().backward()
    assert conv.grad[:32, 32:].abs().sum() > 0
    assert dst.fusion[0].weight.grad[:, 32 * 16 : 128 * 16].abs().sum() > 0


def test_grow_refuses_networks_that_do_not_fit():
    from direg3d.model.transfer import grow_network

    small = Direg3dNet(HandModel.default(), NetworkConfig(backbone="resnet6_w8", fused=64))
    wide = Direg3dNet(HandModel.default(), NetworkConfig(backbone="resnet10_w16", fused=64))
    with pytest.raises(ValueError, match="at least the trained one's channels"):
        grow_network(wide, small)  # narrowing is not a growth
    other = Direg3dNet(HandModel.default(), NetworkConfig(backbone="resnet6_w8", fused=32))
    with pytest.raises(ValueError, match="source shape"):
        grow_network(small, other)  # the heads differ
    grown = Direg3dNet(HandModel.default(), NetworkConfig(backbone="resnet6_w8_s4", fused=64))
    with pytest.raises(ValueError, match="src: expected a backbone with grid 1 or 1"):
        grow_network(grown, small)
    with pytest.raises(ValueError, match="grid: expected 1 or 4, got 2"):
        from direg3d.model.backbone import ResNet

        ResNet((8, 16, 16, 32), (1, 1, 1, 1), stem=4, grid=2)


def test_prefetching_stream_yields_the_sampled_batches(data):
    norm = Normalizers.fit(data)
    direct = Batcher(data, norm, 4)
    stream = Batcher(data, norm, 4).stream(10, 3)
    for _ in range(3):
        want, got = direct.sample(10, 3), next(stream)
        assert want.keys() == got.keys()
        for k in want:
            assert torch.equal(want[k], got[k]), k
    stream.close()
    # the batch's crops and meshes are the data set's (read lazily, by row)
    idx = got["index"].numpy()
    np.testing.assert_array_equal(
        np.round(got["crops"][:, 0].numpy() * 255).astype(np.uint8), data["crop_image"][idx]
    )


def test_keypoints_2d_head_shares_the_backbone_pass(data):
    torch.manual_seed(0)
    cfg = NetworkConfig(backbone="resnet6_w8", fused=64, latent=16, keypoints_2d=True)
    net = Direg3dNet(HandModel.default(), cfg).eval()
    b = Batcher(data, Normalizers.fit(data), 0).sample(6, 2)
    calls = []
    hook = net.backbone.register_forward_hook(lambda m, i, o: calls.append(i[0].shape[0]))
    with torch.no_grad():
        mono, pair = net(b["crops"], b["meta"], b["pairs"], b["stereo"])
    hook.remove()
    assert calls == [6], "the 2D head reads the maps of the one backbone pass"
    k2, spread = mono["keypoints_2d"], mono["keypoints_2d_spread"]
    assert k2.shape == (6, 21, 2) and spread.shape == (6, 21)
    # soft-argmax over 4-pixel cells: means inside [2, 126], spreads positive
    assert float(k2.min()) >= 2.0 and float(k2.max()) <= 126.0 and float(spread.min()) > 0
    assert "keypoints_2d" not in pair  # the stereo heads use the crops' 2D keypoints
    # adding a head to a trained network leaves its other outputs as they were
    import dataclasses

    from direg3d.model.transfer import add_keypoints_2d_head

    plain = Direg3dNet(HandModel.default(), dataclasses.replace(cfg, keypoints_2d=False)).eval()
    grown = add_keypoints_2d_head(plain).eval()
    with torch.no_grad():
        a, _ = plain(b["crops"], b["meta"], b["pairs"], b["stereo"])
        g, _ = grown(b["crops"], b["meta"], b["pairs"], b["stereo"])
    assert torch.equal(a["keypoints"], g["keypoints"]) and "keypoints_2d" in g


def test_keypoints_2d_head_loss_zero_at_truth_and_masks_outside(data):
    b = Batcher(data, Normalizers.fit(data), 1).sample(8, 0)
    gt = b["keypoints_2d"]
    assert float(L.keypoints_2d_head_loss(gt, gt)) == 0
    losses = [float(L.keypoints_2d_head_loss(gt + s, gt)) for s in (0.5, 2.0, 8.0)]
    assert losses == sorted(losses) and losses[0] > 0
    # a label outside the crop is not learnt (the soft-argmax cannot reach it)
    outside = gt.clone()
    outside[:, 0] = torch.tensor([-30.0, 64.0])
    pred = outside.clone()
    pred[:, 0] = 64.0
    assert float(L.keypoints_2d_head_loss(pred, outside)) == 0


def test_reported_keypoints_blend_the_head_and_the_hand_layer(data, tmp_path):
    from direg3d.train.checkpoint import (
        TorchPredictor,
        load_checkpoint,
        save_checkpoint,
        slim_checkpoint,
    )

    norm = Normalizers.fit(data)
    b = Batcher(data, norm, 0).sample(6, 2)
    torch.manual_seed(0)
    cfg = NetworkConfig(backbone="resnet6_w8", fused=64, latent=16, keypoints_param_weight=0.25)
    net = Direg3dNet(HandModel.default(), cfg).eval()
    with torch.no_grad():
        mono, pair = net(b["crops"], b["meta"], b["pairs"], b["stereo"])
    for out in (mono, pair):
        want = 0.75 * out["keypoints"] + 0.25 * out["keypoints_param"]
        assert torch.allclose(out["keypoints_reported"], want, atol=1e-7)
        assert not torch.allclose(out["keypoints"], out["keypoints_param"], atol=1e-3)
    with pytest.raises(ValueError, match=r"keypoints_param_weight: expected a value in \[0, 1\]"):
        Direg3dNet(
            HandModel.default(), NetworkConfig(backbone="resnet6_w8", keypoints_param_weight=1.5)
        )

    # weight 0 (the default, and every checkpoint saved before the setting) reports the head
    save_checkpoint(
        tmp_path / "a.pt",
        Direg3dNet(HandModel.default(), NetworkConfig(backbone="resnet6_w8", fused=64, latent=16)),
        norm,
        {"step": 0},
    )
    plain, _, _ = load_checkpoint(tmp_path / "a.pt")
    with torch.no_grad():
        m0, _ = plain(b["crops"], b["meta"], b["pairs"], b["stereo"])
    assert torch.equal(m0["keypoints_reported"], m0["keypoints"])
    # shipping sets the weight without retraining; the predictor reports the blend
    slim_checkpoint(tmp_path / "a.pt", tmp_path / "b.pt", network={"keypoints_param_weight": 0.5})
    blended, _, _ = load_checkpoint(tmp_path / "b.pt")
    assert blended.config.keypoints_param_weight == 0.5
    crops = (b["crops"].numpy() * 255).round().astype(np.uint8)
    meta_raw = b["meta_raw"].numpy()
    kv, pk, extras = TorchPredictor(blended, norm)(
        crops, meta_raw, b["pairs"].numpy(), b["stereo_raw"].numpy()
    )
    np.testing.assert_allclose(
        kv, 0.5 * (extras["keypoints_head"] + extras["keypoints_param"]), atol=1e-6
    )
    np.testing.assert_allclose(
        pk, 0.5 * (extras["pair_keypoints_head"] + extras["pair_keypoints_param"]), atol=1e-6
    )
    with pytest.raises(ValueError, match="unknown.*'fusedd'"):
        slim_checkpoint(tmp_path / "a.pt", tmp_path / "c.pt", network={"fusedd": 3})
    with pytest.raises(ValueError, match="keypoints_param_weight"):
        slim_checkpoint(
            tmp_path / "a.pt", tmp_path / "c.pt", network={"keypoints_param_weight": -1}
        )
