"""The built-in hand, NumPy vs torch skinning, the pose sampler and the MANO loader."""

import pickle
import sys
import types
from collections import Counter

import numpy as np
import pytest

from direg3d.handmodel import BONES, HandModel, Keypoint, PoseSampler
from direg3d.handmodel.builtin import SHAPE_NAMES, build_builtin_hand
from direg3d.handmodel.kinematics import (
    anatomical_to_matrix,
    matrix_to_anatomical,
    matrix_to_rotvec,
    pose_to_angles,
    rodrigues,
)
from direg3d.handmodel.skeleton import limits_array


@pytest.fixture(scope="module")
def model():
    return HandModel.default()


def bone_lengths(kp):
    return {
        (b.parent, b.child): np.linalg.norm(kp[..., b.child, :] - kp[..., b.parent, :], axis=-1)
        for b in BONES
    }


def test_asset_matches_its_generator(model):
    fresh = build_builtin_hand()
    np.testing.assert_allclose(model.v_template, fresh["v_template"], atol=1e-7)
    np.testing.assert_array_equal(model.faces, fresh["faces"])
    assert len(SHAPE_NAMES) == model.num_shape == 10


def test_mesh_is_closed_and_sized(model):
    assert 700 <= model.num_vertices <= 1000
    edges = Counter()
    for f in model.faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            edges[(min(a, b), max(a, b))] += 1
    assert set(edges.values()) == {2}, "every edge borders exactly two faces"
    directed = Counter(
        (int(a), int(b)) for f in model.faces for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    )
    assert max(directed.values()) == 1, "consistent orientation"
    assert set(np.unique(model.faces)) == set(range(model.num_vertices)), "no stray vertices"
    # outward normals: the signed volume of each closed part is positive
    tri = model.v_template[model.faces]
    vol = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6
    assert vol > 0


def test_weights_are_smooth_and_normalised(model):
    np.testing.assert_allclose(model.weights.sum(1), 1.0, atol=1e-6)
    assert model.weights.min() >= -1e-7
    # smooth across joints: along each finger edge the weights change by < 0.7 per edge
    e = model.faces[:, [0, 1]]
    jump = np.abs(model.weights[e[:, 0]] - model.weights[e[:, 1]]).max(1)
    assert jump.max() < 0.7
    assert np.median(jump) < 0.05


def test_zero_pose_mean_shape_gives_template(model):
    verts, kps = model.forward(np.zeros(3), np.zeros(45), np.zeros(10), np.zeros(3))
    np.testing.assert_allclose(verts, model.v_template, atol=1e-7)
    joints = model.j_regressor @ model.v_template
    np.testing.assert_allclose(kps[Keypoint.WRIST], joints[0], atol=1e-9)
    np.testing.assert_allclose(kps[Keypoint.INDEX_TIP], model.v_template[model.tip_vertices[1]])


def test_bone_lengths_at_mean_in_published_ranges(model):
    _, kp = model.forward(np.zeros(3), np.zeros(45), np.zeros(10), np.zeros(3))
    mm = {k: 1000 * v for k, v in bone_lengths(kp).items()}
    assert 90 <= mm[(Keypoint.WRIST, Keypoint.MIDDLE_MCP)] <= 105
    assert 40 <= mm[(Keypoint.MIDDLE_MCP, Keypoint.MIDDLE_PIP)] <= 47
    length = 1000 * np.linalg.norm(kp[Keypoint.MIDDLE_TIP] - kp[Keypoint.WRIST])
    assert 175 <= length <= 195


def test_bone_lengths_over_shape_samples(model):
    shapes = PoseSampler(model, 3).sample_shapes(2000)
    _, kp = model.forward(np.zeros(3), np.zeros(45), shapes, np.zeros(3))
    length = 1000 * np.linalg.norm(kp[:, Keypoint.MIDDLE_TIP] - kp[:, Keypoint.WRIST], axis=1)
    # adult variation: about 6 % SD, nearly all hands 160-210 mm
    assert 0.05 <= length.std() / length.mean() <= 0.07
    assert np.mean((length > 160) & (length < 210)) > 0.97
    mm = bone_lengths(kp)
    for (a, b), lengths in mm.items():
        rel = lengths / lengths.mean()
        assert rel.min() > 0.6 and rel.max() < 1.4, (a, b)
    wm = 1000 * mm[(Keypoint.WRIST, Keypoint.MIDDLE_MCP)]
    assert np.mean((wm > 80) & (wm < 115)) > 0.97


def test_anatomical_round_trip(rng):
    lim = limits_array()
    angles = rng.uniform(lim[..., 0], lim[..., 1], (500, 15, 3))
    np.testing.assert_allclose(
        matrix_to_anatomical(anatomical_to_matrix(angles)), angles, atol=1e-9
    )
    rot = rodrigues(rng.normal(0, 1.0, (500, 3)))
    np.testing.assert_allclose(rodrigues(matrix_to_rotvec(rot)), rot, atol=1e-9)


def test_sampled_poses_stay_within_limits(model):
    sampler = PoseSampler(model, 7)
    poses = sampler.sample_poses(5000)
    angles = pose_to_angles(poses, model.frames)
    lim = limits_array()
    assert (angles >= lim[..., 0] - 1e-7).all() and (angles <= lim[..., 1] + 1e-7).all()
    # and they are varied, not all at one archetype
    assert poses.std(0).mean() > 0.1


def test_sampler_reproducible(model):
    a = PoseSampler(model, 11).sample_hands(50)
    b = PoseSampler(model, 11).sample_hands(50)
    c = PoseSampler(model, 12).sample_hands(50)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.allclose(a["pose"], c["pose"])


def test_placements_egocentric(model):
    hands = PoseSampler(model, 5).sample_hands(3000)
    _, kp = model.forward(hands["global_orient"], hands["pose"], hands["shape"], hands["transl"])
    wrist = kp[:, Keypoint.WRIST]
    assert (wrist[:, 2] >= 0.2 - 1e-9).all() and (wrist[:, 2] <= 1.0 + 1e-9).all()
    assert 0.08 < np.mean(wrist[:, 2] > 0.7) < 0.22  # hands to 1.0 m
    assert np.mean(wrist[:, 1] > 0) > 0.85  # mostly below eye level (+y is down)
    axes = rodrigues(hands["global_orient"]) @ model.rest_axes  # finger, little side, palm
    palm_down = np.mean(axes[:, 1, 2] > 0.7)  # palm normal toward +y
    assert 0.15 < palm_down < 0.5
    toward_face = -wrist / np.linalg.norm(wrist, axis=1, keepdims=True)
    assert np.mean(np.einsum("ni,ni->n", axes[:, :, 2], toward_face) > 0.7) > 0.1
    assert np.mean(axes[:, 1, 0] < -0.7) > 0.08  # fingers pointing up
    assert np.mean(np.einsum("ni,ni->n", axes[:, :, 0], toward_face) > 0.7) > 0.08


def test_bad_input_shapes(model):
    with pytest.raises(ValueError, match=r"pose: expected shape \(\.\.\., 45\)"):
        model.forward(np.zeros(3), np.zeros(44), np.zeros(10), np.zeros(3))
    with pytest.raises(ValueError, match="shape"):
        model.forward(np.zeros(3), np.zeros(45), np.zeros(9), np.zeros(3))


def test_torch_layer_matches_numpy(model, rng):
    torch = pytest.importorskip("torch")
    from direg3d.handmodel import HandLayer

    layer = HandLayer(model, dtype=torch.float64)
    hands = PoseSampler(model, 2).sample_hands(16)
    verts_np, kp_np = model.forward(
        hands["global_orient"], hands["pose"], hands["shape"], hands["transl"]
    )
    args = [torch.as_tensor(hands[k]) for k in ("global_orient", "pose", "shape", "transl")]
    verts, kp = layer(*args)
    assert np.abs(verts.numpy() - verts_np).max() < 1e-6
    assert np.abs(kp.numpy() - kp_np).max() < 1e-6
    # PCA pose with all 45 components equals the axis-angle pose it encodes
    pca = HandLayer(model, use_pca=True, num_pca=45, dtype=torch.float64)
    coeffs = (hands["pose"] - model.hands_mean) @ model.hands_components.T
    verts_pca, _ = pca(args[0], torch.as_tensor(coeffs), args[2], args[3])
    assert np.abs(verts_pca.numpy() - verts_np).max() < 1e-6
    # differentiable
    go = args[0].clone().requires_grad_(True)
    layer(go, *args[1:])[1].sum().backward()
    assert torch.isfinite(go.grad).all() and go.grad.abs().sum() > 0


def test_torch_layer_forward_rotated_matches_numpy(model):
    """The network's entry (a rotation matrix about the wrist joint and the wrist's position)
    equals the NumPy model with that rotation as global_orient and the matching transl."""
    torch = pytest.importorskip("torch")
    import cv2

    from direg3d.handmodel import HandLayer

    layer = HandLayer(model, dtype=torch.float64)
    hands = PoseSampler(model, 3).sample_hands(8)
    rot = np.stack([cv2.Rodrigues(g)[0] for g in hands["global_orient"]])
    wrist = np.random.default_rng(1).normal([0.0, 0.0, 0.5], 0.1, (8, 3))
    # the shaped hand's wrist joint: where the wrist lands with no rotation and no transl
    _, kp0 = model.forward(np.zeros((8, 3)), hands["pose"], hands["shape"], np.zeros((8, 3)))
    verts_np, kp_np = model.forward(
        hands["global_orient"], hands["pose"], hands["shape"], wrist - kp0[:, 0]
    )
    t = torch.as_tensor
    verts, kp = layer.forward_rotated(t(rot), t(hands["pose"]), t(hands["shape"]), t(wrist))
    assert np.abs(verts.numpy() - verts_np).max() < 1e-6
    assert np.abs(kp.numpy() - kp_np).max() < 1e-6
    assert np.abs(kp.numpy()[:, 0] - wrist).max() < 1e-9
    with pytest.raises(ValueError, match=r"rotation: expected \(N, 3, 3\)"):
        layer.forward_rotated(t(rot[:, :2]), t(hands["pose"]), t(hands["shape"]), t(wrist))
    with pytest.raises(ValueError, match="pose, shape: expected 8 rows"):
        layer.forward_rotated(t(rot), t(hands["pose"][:7]), t(hands["shape"][:7]), t(wrist))


def test_torch_layer_loads_checkpoints_that_stored_its_constants(model):
    """Older checkpoints hold the skinning constants; the layer takes them from its hand model."""
    torch = pytest.importorskip("torch")
    from direg3d.handmodel import HandLayer

    layer = HandLayer(model)
    old = dict(layer.state_dict())
    old.update(v_template=torch.zeros(3), shapedirs=torch.zeros(3), lbs_weights=torch.zeros(3))
    assert "v_template" not in layer.state_dict()
    layer.load_state_dict(old)  # strict: no unexpected keys
    hands = PoseSampler(model, 5).sample_hands(2)
    names = ("global_orient", "pose", "shape", "transl")
    verts, _ = layer(*(torch.as_tensor(hands[k], dtype=torch.float32) for k in names))
    verts_np, _ = model.forward(*(hands[k] for k in names))
    assert np.abs(verts.numpy() - verts_np).max() < 1e-5


def test_torch_layer_onnx_export(model, tmp_path):
    torch = pytest.importorskip("torch")
    ort = pytest.importorskip("onnxruntime")
    from direg3d.handmodel import HandLayer

    layer = HandLayer(model).eval()
    hands = PoseSampler(model, 4).sample_hands(3)
    args = tuple(
        torch.as_tensor(hands[k], dtype=torch.float32)
        for k in ("global_orient", "pose", "shape", "transl")
    )
    path = tmp_path / "layer.onnx"
    torch.onnx.export(
        layer,
        args,
        str(path),
        input_names=["global_orient", "pose", "shape", "transl"],
        output_names=["vertices", "keypoints"],
        dynamic_axes={
            n: {0: "n"}
            for n in ["global_orient", "pose", "shape", "transl", "vertices", "keypoints"]
        },
        opset_version=17,
        dynamo=False,
    )
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    out = sess.run(
        None,
        {
            n: a.numpy()
            for n, a in zip(["global_orient", "pose", "shape", "transl"], args, strict=True)
        },
    )
    ref = layer(*args)
    err = max(np.abs(out[0] - ref[0].numpy()).max(), np.abs(out[1] - ref[1].numpy()).max())
    print(f"ONNX vs torch hand layer: max {err:.3g} m")
    assert err < 1e-5


# ----------------------------------------------------------------- MANO loader
class _FakeCh:
    """Pickles like chumpy.ch.Ch: an object whose state holds the array in 'x'."""

    def __init__(self, x):
        self.x = x


class _FakeCsc:
    """Pickles like scipy.sparse.csc_matrix: state with data, indices, indptr, _shape."""

    def __init__(self, dense):
        self._shape = dense.shape
        data, indices, indptr = [], [], [0]
        for col in range(dense.shape[1]):
            nz = np.nonzero(dense[:, col])[0]
            data.extend(dense[nz, col])
            indices.extend(nz)
            indptr.append(len(data))
        self.data, self.indices, self.indptr = np.array(data), np.array(indices), np.array(indptr)
        self.maxprint = 50


@pytest.fixture
def fake_mano_modules(monkeypatch):
    ch = types.ModuleType("chumpy.ch")
    _FakeCh.__module__, _FakeCh.__qualname__, _FakeCh.__name__ = "chumpy.ch", "Ch", "Ch"
    ch.Ch = _FakeCh
    sp = types.ModuleType("scipy.sparse.csc")
    _FakeCsc.__module__, _FakeCsc.__qualname__, _FakeCsc.__name__ = (
        "scipy.sparse.csc",
        "csc_matrix",
        "csc_matrix",
    )
    sp.csc_matrix = _FakeCsc
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", ch)
    monkeypatch.setitem(sys.modules, "scipy", types.ModuleType("scipy"))
    monkeypatch.setitem(sys.modules, "scipy.sparse", types.ModuleType("scipy.sparse"))
    monkeypatch.setitem(sys.modules, "scipy.sparse.csc", sp)


def _write_fake_mano(path, model, left=False):
    """A MANO-layout pickle (778 vertices, protocol 2) built from the built-in hand's arrays."""
    rng = np.random.default_rng(0)
    n_v = 778
    idx = np.arange(n_v) % model.num_vertices
    v = model.v_template[idx] + rng.normal(0, 1e-4, (n_v, 3))
    if left:
        v[:, 0] *= -1
    shapedirs = np.zeros((n_v, 3, 10))
    shapedirs[:, :, 0] = 0.05 * (v - v.mean(0))  # component 0 scales the hand
    shapedirs[:, :, 1:] = rng.normal(0, 1e-3, (n_v, 3, 9))
    if left:
        shapedirs[:, 0, :] *= -1  # MANO_LEFT's known sign error in the x components
    reg = np.zeros((16, n_v))
    for j in range(16):
        reg[j, rng.choice(n_v, 6, replace=False)] = 1 / 6
    weights = rng.random((n_v, 16))
    weights /= weights.sum(1, keepdims=True)
    data = {
        "v_template": v,
        "shapedirs": _FakeCh(shapedirs),
        "posedirs": rng.normal(0, 1e-4, (n_v, 3, 135)),
        "J_regressor": _FakeCsc(reg),
        "weights": weights,
        "kintree_table": np.array(
            [[4294967295, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14], list(range(16))]
        ),
        "f": model.faces[model.faces.max(1) < n_v].astype(np.uint32),
        "hands_components": _FakeCh(np.linalg.qr(rng.normal(size=(45, 45)))[0]),
        "hands_mean": rng.normal(0, 0.1, 45),
        "bs_style": "lbs",
    }
    with open(path, "wb") as fh:
        pickle.dump(data, fh, protocol=2)
    return data, reg, shapedirs


def test_mano_loader_reads_the_pickle(tmp_path, model, fake_mano_modules, monkeypatch):
    path = tmp_path / "MANO_RIGHT.pkl"
    data, reg, shapedirs = _write_fake_mano(path, model)
    mano = HandModel.from_mano(path)
    np.testing.assert_array_equal(mano.v_template, data["v_template"])
    np.testing.assert_array_equal(mano.j_regressor, reg)
    np.testing.assert_array_equal(mano.shapedirs, shapedirs)
    np.testing.assert_array_equal(mano.tip_vertices, [745, 317, 444, 556, 673])
    assert mano.posedirs.shape == (778, 3, 135)
    verts, kp = mano.forward(np.zeros(3), np.zeros(45), np.zeros(10), np.zeros(3))
    np.testing.assert_allclose(kp[Keypoint.INDEX_TIP], data["v_template"][317])
    np.testing.assert_allclose(kp[Keypoint.THUMB_CMC], reg[13] @ data["v_template"])
    np.testing.assert_allclose(kp[Keypoint.RING_MCP], reg[10] @ data["v_template"])
    # and through the environment variable
    monkeypatch.setenv("DIREG3D_MANO_DIR", str(tmp_path))
    assert HandModel.from_mano().num_vertices == 778
    # the torch layer's pose blend shapes (the built-in hand has none) match the NumPy model
    torch = pytest.importorskip("torch")
    from direg3d.handmodel import HandLayer

    rng = np.random.default_rng(2)
    go, pose = rng.normal(0, 0.5, (4, 3)), rng.normal(0, 0.4, (4, 45))
    shape, transl = rng.normal(0, 1, (4, 10)), rng.normal(0, 0.1, (4, 3))
    verts_np, kp_np = mano.forward(go, pose, shape, transl)
    layer = HandLayer(mano, dtype=torch.float64)
    verts, kp = layer(*(torch.as_tensor(a) for a in (go, pose, shape, transl)))
    assert np.abs(verts.numpy() - verts_np).max() < 1e-9
    assert np.abs(kp.numpy() - kp_np).max() < 1e-9


def test_mano_left_shapedirs_fixed(tmp_path, model, fake_mano_modules):
    path = tmp_path / "MANO_LEFT.pkl"
    _, _, broken = _write_fake_mano(path, model, left=True)
    from direg3d.handmodel.mano import load_mano

    # the loader reads (and fixes) a left file; HandModel itself is a right hand only
    shapedirs = load_mano(path, side="left")["shapedirs"]
    np.testing.assert_allclose(shapedirs[:, 0, :], -broken[:, 0, :])
    np.testing.assert_allclose(shapedirs[:, 1:, :], broken[:, 1:, :])


class _Evil:
    def __reduce__(self):
        return (print, ("this pickle runs code",))


def test_mano_loader_refuses_forbidden_globals(tmp_path, fake_mano_modules):
    path = tmp_path / "MANO_RIGHT.pkl"
    with open(path, "wb") as fh:
        pickle.dump({"v_template": _Evil()}, fh, protocol=2)
    with pytest.raises(
        pickle.UnpicklingError, match=r"refused to load global (__builtin__|builtins).print"
    ):
        HandModel.from_mano(path)
    with pytest.raises(ValueError, match="DIREG3D_MANO_DIR"):
        HandModel.from_mano(None)
