"""Virtual cameras, crops, metadata layout, mirroring and stereo extrinsics."""

import cv2
import numpy as np
import pytest

from direg3d.geometry import (
    CROP_SIZE,
    MetadataNormalizer,
    camera_to_crop_pixels,
    camera_to_virtual,
    crop_camera,
    crop_images,
    crop_intrinsics,
    crop_pixels_to_camera_rays,
    default_rig,
    metadata_vector,
    metadata_vectors,
    mirror_boxes,
    mirror_image,
    mirror_pixels,
    mirror_points,
    mirror_rotations,
    square_boxes,
    stereo_extrinsics,
    stereo_vectors,
    triangulate_midpoints,
    virtual_camera_rotations,
    virtual_to_camera,
)


@pytest.fixture
def camera():
    return default_rig()["left"].camera


def random_boxes(rng, n, camera):
    centre = rng.uniform([40, 40], [camera.width - 40, camera.height - 40], (n, 2))
    half = rng.uniform(30, 130, n)[:, None]
    return np.concatenate([centre - half, centre + half], axis=1)


def test_metadata_layout_value_by_value(camera):
    box = np.array([100.0, 140.0, 228.0, 268.0])  # side 128 -> s = 1
    meta = metadata_vector(camera, box)
    assert meta.shape == (28,)
    assert meta[0] == pytest.approx(np.hypot(164.0 - 319.5, 204.0 - 239.5))
    np.testing.assert_array_equal(meta[1:5], box)
    assert meta[5] == 1.0
    rot = meta[6:15].reshape(3, 3)
    ray, _ = camera.unproject(np.array([[164.0, 204.0]]))
    np.testing.assert_allclose(rot @ ray[0], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(
        meta[15:24], [240.0, 0, 319.5 - 100.0, 0, 240.0, 239.5 - 140.0, 0, 0, 1.0]
    )
    np.testing.assert_array_equal(meta[24:28], camera.k)

    box2 = np.array([300.0, 200.0, 556.0, 456.0])  # side 256 -> s = 2
    meta2 = metadata_vector(camera, box2)
    assert meta2[5] == 2.0
    np.testing.assert_allclose(
        meta2[15:24], [120.0, 0, (319.5 - 300) / 2, 0, 120.0, (239.5 - 200) / 2, 0, 0, 1]
    )


def test_virtual_rotation_is_smallest_rotation(camera, rng):
    boxes = square_boxes(random_boxes(rng, 200, camera))
    rots = virtual_camera_rotations(camera, boxes)
    rays, _ = camera.unproject(0.5 * (boxes[:, :2] + boxes[:, 2:]))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", rots, rays), [[0, 0, 1]] * 200, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-12)
    # smallest rotation: the angle equals the angle between the ray and the axis, and the
    # rotation axis is perpendicular to z (no roll about the optical axis)
    angle = np.arccos(np.clip((np.trace(rots, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(angle, np.arccos(rays[:, 2]), atol=1e-7)
    axis = np.stack(
        [
            rots[:, 2, 1] - rots[:, 1, 2],
            rots[:, 0, 2] - rots[:, 2, 0],
            rots[:, 1, 0] - rots[:, 0, 1],
        ],
        1,
    )
    np.testing.assert_allclose(axis[:, 2], 0.0, atol=1e-12)
    pts = rng.normal(size=(200, 5, 3))
    np.testing.assert_allclose(
        virtual_to_camera(rots, camera_to_virtual(rots, pts)), pts, atol=1e-12
    )


def test_crop_samples_the_box(camera, rng):
    # A linear ramp is reproduced exactly by bilinear sampling: crop(i, j) = I(x0 + s i, y0 + s j)
    v, u = np.mgrid[0:480, 0:640].astype(np.float32)
    image = u + 1000.0 * v
    boxes = square_boxes(random_boxes(rng, 20, camera))
    boxes = boxes[(boxes[:, :2] >= 0).all(1) & (boxes[:, 2] < 500) & (boxes[:, 3] < 350)]
    crops = crop_images(image, boxes, camera.cx)
    s = (boxes[:, 2] - boxes[:, 0]) / CROP_SIZE
    jj, ii = np.mgrid[0:CROP_SIZE, 0:CROP_SIZE]
    expect = (boxes[:, 0, None, None] + s[:, None, None] * ii) + 1000.0 * (
        boxes[:, 1, None, None] + s[:, None, None] * jj
    )
    np.testing.assert_allclose(crops, expect, rtol=2e-4, atol=0.6)


def test_crop_outside_image_is_padded(camera):
    image = np.full((480, 640), 200, np.uint8)
    box = np.array([[-64.0, -64.0, 64.0, 64.0]])
    crop = crop_images(image, box, camera.cx)[0]
    assert crop.shape == (128, 128) and crop.dtype == np.uint8
    assert (crop[:60, :60] == 0).all()
    assert (crop[70:, 70:] == 200).all()


def test_crop_writes_into_buffer(camera, rng):
    image = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    buf = np.zeros((4, 128, 128), np.uint8)
    boxes = square_boxes(random_boxes(rng, 3, camera))
    out = crop_images(image, boxes, camera.cx, out=buf)
    assert np.shares_memory(out, buf)
    with pytest.raises(ValueError, match="out"):
        crop_images(image, boxes, camera.cx, out=np.zeros((2, 128, 128), np.uint8))


def test_points_to_crop_consistent_with_crop_camera(camera, rng):
    boxes = square_boxes(random_boxes(rng, 5, camera))
    centres = 0.5 * (boxes[:, :2] + boxes[:, 2:])
    rays, _ = camera.unproject(centres)
    pts = rays[:, None, :] * 0.4 + rng.normal(0, 0.03, (5, 30, 3))
    pix, valid = camera_to_crop_pixels(camera, boxes, pts)
    assert valid.all()
    for n in range(5):
        cam_n = crop_camera(camera, boxes[n])
        ref, _ = cam_n.project(pts[n])
        np.testing.assert_allclose(pix[n], ref, atol=1e-9)
        np.testing.assert_allclose(cam_n.K, crop_intrinsics(camera, boxes[n])[0])
    back, ok = crop_pixels_to_camera_rays(camera, boxes, pix)
    assert ok.all()
    np.testing.assert_allclose(back, pts / np.linalg.norm(pts, axis=-1, keepdims=True), atol=1e-9)


def test_mirror_commutes_with_projection(camera, rng):
    pts = rng.normal([0, 0.1, 0.4], 0.2, (5000, 3))
    pix, valid = camera.project(pts)
    mpix, mvalid = camera.project(mirror_points(pts))
    np.testing.assert_array_equal(valid, mvalid)
    np.testing.assert_allclose(mpix[valid], mirror_pixels(pix, camera.cx)[valid], atol=1e-9)


def test_mirrored_crop_is_crop_of_mirrored_image(camera, rng):
    image = rng.integers(0, 255, (480, 640), dtype=np.uint8)
    boxes = np.array([[200.0, 100.0, 328.0, 228.0], [10.0, 300.0, 138.0, 428.0]])
    mboxes = mirror_boxes(boxes, camera.cx)
    direct = crop_images(image, mboxes, camera.cx, mirror=np.array([True, True]))
    # cx = 319.5 -> the mirror maps pixel centres onto pixel centres: both paths are exact
    via_image = crop_images(mirror_image(image, camera.cx), mboxes, camera.cx)
    np.testing.assert_array_equal(direct, via_image)
    # and the mirrored box's metadata is that of the mirrored image (same camera)
    rot = virtual_camera_rotations(camera, boxes)
    mrot = virtual_camera_rotations(camera, mboxes)
    np.testing.assert_allclose(mrot, mirror_rotations(rot), atol=1e-12)


def test_mirror_boxes_involution(camera, rng):
    boxes = random_boxes(rng, 10, camera)
    np.testing.assert_allclose(mirror_boxes(mirror_boxes(boxes, camera.cx), camera.cx), boxes)


def test_stereo_extrinsics_map_virtual_cameras():
    rig = default_rig()
    a, b = rig["left"], rig["right"]
    rng = np.random.default_rng(0)
    hand = rng.normal([0.0, 0.15, 0.4], 0.02, (21, 3))  # a hand in front, rig frame
    pa, va = a.camera.project(a.rig_to_camera(hand))
    pb, vb = b.camera.project(b.rig_to_camera(hand))
    assert va.all() and vb.all()
    box_a = square_boxes(np.concatenate([pa.min(0), pa.max(0)])[None], 1.2)
    box_b = square_boxes(np.concatenate([pb.min(0), pb.max(0)])[None], 1.2)
    ra = virtual_camera_rotations(a.camera, box_a)
    rb = virtual_camera_rotations(b.camera, box_b)
    r_ab, t_ab = stereo_extrinsics(ra, a.T_rig_cam, rb, b.T_rig_cam)
    p_va = camera_to_virtual(ra, a.rig_to_camera(hand)[None])[0]
    p_vb = camera_to_virtual(rb, b.rig_to_camera(hand)[None])[0]
    np.testing.assert_allclose(p_va @ r_ab[0].T + t_ab[0], p_vb, atol=1e-12)
    vec = stereo_vectors(r_ab, t_ab)
    assert vec.shape == (1, 12)
    np.testing.assert_allclose(np.linalg.norm(vec[0, 9:]), 0.10, atol=1e-9)  # the baseline


def test_triangulate_midpoints_against_opencv(rng):
    rig = default_rig()
    a, b = rig["left"], rig["right"]
    hand = rng.normal([0.0, 0.15, 0.45], 0.03, (6, 21, 3))  # rig frame
    ca, cb = a.T_rig_cam[:3, 3], b.T_rig_cam[:3, 3]
    # any point on each camera's ray through the keypoint: scaled about the centre
    on_a = ca + rng.uniform(0.5, 2.0, (6, 21, 1)) * (hand - ca)
    on_b = cb + rng.uniform(0.5, 2.0, (6, 21, 1)) * (hand - cb)
    centres = lambda c: np.broadcast_to(c, (6, 3))  # noqa: E731
    got = triangulate_midpoints(centres(ca), on_a, centres(cb), on_b)
    np.testing.assert_allclose(got, hand, atol=1e-12)

    # OpenCV's DLT on the normalised image points of the same rays agrees
    def normalised(cam, pts):
        pc = cam.rig_to_camera(pts.reshape(-1, 3))
        return (pc[:, :2] / pc[:, 2:]).T, np.linalg.inv(cam.T_rig_cam)[:3]

    xa, pa = normalised(a, hand)
    xb, pb = normalised(b, hand)
    h = cv2.triangulatePoints(pa, pb, xa, xb)
    np.testing.assert_allclose((h[:3] / h[3]).T.reshape(6, 21, 3), got, atol=1e-9)
    # rays that miss each other: the midpoint is equally far from both
    noisy = on_b + rng.normal(0, 0.002, on_b.shape)
    mid = triangulate_midpoints(centres(ca), on_a, centres(cb), noisy)

    def ray_distance(c, p, x):
        d = (p - c) / np.linalg.norm(p - c, axis=-1, keepdims=True)
        v = x - c
        return np.linalg.norm(v - (v * d).sum(-1, keepdims=True) * d, axis=-1)

    np.testing.assert_allclose(
        ray_distance(ca, on_a, mid), ray_distance(cb, noisy, mid), atol=1e-12
    )
    with pytest.raises(ValueError, match="points_b"):
        triangulate_midpoints(centres(ca), on_a, centres(cb), on_b[:, :5])


def test_normalizer(tmp_path, camera, rng):
    meta = metadata_vectors(camera, square_boxes(random_boxes(rng, 500, camera)))
    norm = MetadataNormalizer.fit(meta)
    out = norm(meta)
    assert out.min() >= -1 - 1e-12 and out.max() <= 1 + 1e-12
    # k1..k4 and constant K' entries have zero range -> 0
    np.testing.assert_array_equal(out[:, 24:28], 0.0)
    np.testing.assert_array_equal(out[:, 23], 0.0)
    np.testing.assert_allclose(out[:, 1].min(), -1) and np.testing.assert_allclose(
        out[:, 1].max(), 1
    )
    norm.save(tmp_path / "n.json")
    again = MetadataNormalizer.load(tmp_path / "n.json")
    np.testing.assert_array_equal(again(meta), out)
    with pytest.raises(ValueError, match=r"values: expected shape \(\.\.\., 28\)"):
        norm(meta[:, :5])


@pytest.mark.parametrize(
    "box, match",
    [
        ([10, 10, 5, 50], "non-degenerate"),
        ([np.nan, 0, 10, 10], "finite"),
        ([0, 0, 10], r"shape \(\.\.\., 4\)"),
        ([0, 0, 10, 20], "square"),
    ],
)
def test_bad_boxes(camera, box, match):
    with pytest.raises(ValueError, match=match):
        metadata_vectors(camera, np.array([box], dtype=float))


def test_fused_views_match_reference_functions(rng):
    from direg3d.geometry.views import prepare_views, warp_crops

    rig = default_rig()
    cams = [rig[n].camera for n in rig.names]
    n = 40
    idx = rng.integers(0, 2, n)
    boxes = random_boxes(rng, n, cams[0])
    boxes[:, 2] += rng.uniform(-20, 20, n)  # not square: prepare_views squares them
    mirror = rng.random(n) < 0.5
    views = prepare_views(cams, idx, boxes, mirror, box_scale=1.1)
    images = [rng.integers(0, 255, (480, 640), dtype=np.uint8) for _ in cams]
    crops = warp_crops(images, idx, views.affines, np.zeros((n, 128, 128), np.uint8))
    for i in range(n):
        cam = cams[idx[i]]
        sq = square_boxes(boxes[i : i + 1], 1.1)
        if mirror[i]:
            sq = mirror_boxes(sq, cam.cx)
        np.testing.assert_allclose(views.boxes[i], sq[0], atol=1e-9)
        np.testing.assert_allclose(views.metadata[i], metadata_vectors(cam, sq)[0], atol=1e-9)
        ref = crop_images(images[idx[i]], sq, cam.cx, mirror[i : i + 1])
        np.testing.assert_array_equal(crops[i], ref[0])


def test_mirror_transform_maps_mirrored_points():
    from direg3d.geometry.mirror import mirror_transform

    t = default_rig()["left"].T_rig_cam
    p_cam = np.array([0.05, 0.1, 0.4])
    p_rig = t[:3, :3] @ p_cam + t[:3, 3]
    m = mirror_transform(t)
    np.testing.assert_allclose(
        m[:3, :3] @ mirror_points(p_cam) + m[:3, 3], mirror_points(p_rig), atol=1e-12
    )
    np.testing.assert_allclose(mirror_transform(m), t, atol=1e-12)
