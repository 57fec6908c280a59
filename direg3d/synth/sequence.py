"""A rendered two-hand sequence: a right and a left hand, each moving between two sampled poses,
through a rig, frame by frame (``direg3d-demo`` tracks it, ``direg3d-bench`` times it).

One scene for the whole sequence: lighting, skins, background and the forearms' build (a
sleeve at times) stay fixed while the hands move. NumPy and OpenCV only.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from direg3d.geometry import Rig


def two_hand_poses(rng: np.random.Generator, model, n: int) -> list[list[dict]]:
    """Per-frame right-hand parameters of two hands (``n`` frames each, eased from one sampled
    pose to another; the second hand is mirrored into a left hand when rendered), kept in front
    of the rig (wrist depth 0.25-0.5 m, x -0.05-0.2 m), where both cameras often see them."""
    from direg3d.handmodel import PoseSampler
    from direg3d.handmodel.kinematics import matrix_to_rotvec, rodrigues

    sampler = PoseSampler(model, int(rng.integers(1 << 30)))
    out = []
    for _ in range(2):
        a, b = sampler.sample_hands(1), sampler.sample_hands(1)
        for h in (a, b):
            h["transl"][0, 2] = np.clip(h["transl"][0, 2], 0.25, 0.5)
            h["transl"][0, 0] = np.clip(h["transl"][0, 0], -0.05, 0.2)
        b["shape"] = a["shape"]
        ra, rb = rodrigues(a["global_orient"][0]), rodrigues(b["global_orient"][0])
        rel = matrix_to_rotvec(ra.T @ rb)
        seq = []
        for t in np.linspace(0, 1, n):
            s = 0.5 - 0.5 * np.cos(np.pi * t)
            seq.append(
                {
                    "global_orient": matrix_to_rotvec(ra @ rodrigues(s * rel)),
                    "pose": (1 - s) * a["pose"][0] + s * b["pose"][0],
                    "shape": a["shape"][0],
                    "transl": (1 - s) * a["transl"][0] + s * b["transl"][0],
                }
            )
        out.append(seq)
    return out


def render_sequence(
    rig: Rig, model, rng: np.random.Generator, seed: int, n: int
) -> Iterator[tuple[list, list]]:
    """Yields each of ``n`` frames' ``(hands, views)``: the two ``SceneHand`` (right, left;
    rig frame, metres) and the rig's rendered views (``synth.dataset.render_scene``, rig
    order). ``rng`` draws the poses and the scene and renders each frame; between frames the
    caller may draw from it too (the demo's simulated detector does), and the frames stay
    those of ``seed`` as long as it draws the same. ``seed`` seeds the forearms' build."""
    from direg3d.synth.background import sample_background
    from direg3d.synth.dataset import render_scene
    from direg3d.synth.props import PropOptions
    from direg3d.synth.render import Lighting, Skin, hand_texture
    from direg3d.synth.scene import RIG_MIRROR, Scene, SceneHand, hand_props

    seqs = two_hand_poses(rng, model, n)
    lighting = Lighting.sample(rng)
    texture = hand_texture(model)  # the hand's crease and nail coordinates, once
    skins = [Skin.sample(rng) for _ in range(2)]
    noise = [s.variation * rng.standard_normal(model.num_vertices) for s in skins]
    cam0 = rig.cameras[0].camera
    background, _ = sample_background(rng, cam0.width + 64, cam0.height + 16, "clutter")
    for f in range(n):
        hands = []
        for side, seq in zip(("right", "left"), seqs, strict=True):
            verts, kps = model.forward(**seq[f])
            if side == "left":
                verts, kps = verts @ RIG_MIRROR, kps @ RIG_MIRROR
            hands.append(SceneHand(side, seq[f], verts, kps))
        props = [
            p
            for h, hand in enumerate(hands)
            for p in hand_props(np.random.default_rng([seed, h]), model, hand, h, PropOptions())
        ]
        scene = Scene(rig, hands, props)
        yield hands, render_scene(scene, model, rng, lighting, skins, background, noise, texture)
