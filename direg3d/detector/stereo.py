"""Cross-view confirmation: a hand seen by two cameras of the rig is one hand (NumPy only).

The detector looks at each camera's canvas alone; a rig's cameras overlap, so most hands are in
two images at once (97 % of the hands to find in the synthetic world). Two candidates
(``decode.Candidates``, boxes in raw pixels) in two cameras are **the same hand** when

* the rays through the two box centres pass near each other: at their closest points (each
  kept ``depth_m[0]`` to ``depth_m[1]`` metres from its camera) the gap between them, seen
  from either camera, is at most ``max_epipolar`` x that camera's box (both as angles: the
  epipolar test in units of the box), and
* at those depths the two boxes have the same metric size within a factor ``max_size_ratio``
  (a box's metric size: its angular side x its depth; the visible part of a hand differs
  between views, hence the tolerance).

Candidates are paired greedily, the nearest to one hand first (both gaps in box units plus the
log size ratio: two hands side by side can each pass the tests with the other's box, along the
epipolar line, but fit their own better), each at most once per camera pair.
A pair then shares its evidence:

* score: each gets ``1 - (1 - s) (1 - support s_other)``, so two weak looks at one hand can
  make a detection that neither makes alone, and a phantom in one camera gains nothing;
* side: both get the side probability of the summed side logits (each clipped to
  +-``SIDE_LOGIT_CLIP``), the naive-Bayes fusion of two looks at one hand, so a confident view
  settles a doubtful one;
* size: both boxes are scaled about their centres to the pair's mean metric size (the
  geometric mean), which halves either view's error in the box size.

A candidate that no other camera's candidate pairs with, though every other camera sees its ray
from 0.2 to 0.8 m, scores ``lone_factor`` x its own: most phantoms are such (clutter in one
view), while most hands are found in both views.

A hand one camera found and the other did not is proposed to the other camera
(:func:`proposals`): where a verifier runs, it looks at that box before the fusion
(``decode_views``' ``propose``), and a hand it sees there joins that camera's candidates.

Rig cameras and transforms come from the ``Rig`` at run time, and from each frame's stored
cameras in an evaluation, so both take the same path (``decode_views``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from direg3d.contract import DetectorContract
from direg3d.detector.decode import Candidates, assign_sides, candidates, stack_hands
from direg3d.detector.decode import logit as to_logit
from direg3d.detector.frames import transform_boxes
from direg3d.geometry.boxes import square_boxes
from direg3d.geometry.fisheye import FisheyeCamera

SIDE_LOGIT_CLIP = 6.0


@dataclass(frozen=True)
class StereoOptions:
    """How candidates of two cameras are matched and fused (module docstring).

    max_epipolar: the largest gap between the two centre rays, seen from a camera, in units of
    its box (angles). max_size_ratio: the largest ratio of the two boxes' metric sizes.
    depth_m: the range of distances (m) from each camera a hand may have. support: the weight
    of the other view's score (0: scores are not fused). fuse_sides: whether a pair's side
    probabilities are fused. share_size: whether a pair's boxes are scaled to their mean
    metric size. lone_factor: what a candidate's score is multiplied by when every other camera
    sees its ray (0.2-0.8 m) yet none of their candidates pairs with it (1: not at all).
    floor: the least score of a candidate that takes part (decoding at a lower threshold, for
    a precision-recall curve, then fuses what the runtime fuses).
    propose_from: the least (refined) score of a candidate that no other camera's candidate pairs
    with whose box is proposed in those cameras, for the hand verifier to look at (None: none;
    only where a verifier runs, ``decode_views``' ``propose``); proposal_size_m: the metric box
    side (m) that places it at a depth along its ray; max_proposals: the most candidates of a
    view proposed (best first).
    """

    max_epipolar: float = 0.3
    max_size_ratio: float = 1.6
    depth_m: tuple[float, float] = (0.08, 2.0)
    support: float = 0.75
    fuse_sides: bool = True
    share_size: bool = True
    lone_factor: float = 0.9
    floor: float = 0.2
    propose_from: float | None = 0.3
    proposal_size_m: float = 0.2
    max_proposals: int = 2

    def __post_init__(self) -> None:
        if not self.max_epipolar > 0:
            raise ValueError(f"max_epipolar: expected > 0, got {self.max_epipolar!r}")
        if not self.max_size_ratio >= 1:
            raise ValueError(f"max_size_ratio: expected >= 1, got {self.max_size_ratio!r}")
        lo, hi = self.depth_m
        if not 0 < lo < hi:
            raise ValueError(f"depth_m: expected 0 < near < far metres, got {self.depth_m!r}")
        if not 0 <= self.support <= 1:
            raise ValueError(f"support: expected in [0, 1], got {self.support!r}")
        if not 0 < self.lone_factor <= 1:
            raise ValueError(f"lone_factor: expected in (0, 1], got {self.lone_factor!r}")
        if not 0 < self.floor < 1:
            raise ValueError(f"floor: expected in (0, 1), got {self.floor!r}")
        if self.propose_from is not None and not 0 < self.propose_from < 1:
            raise ValueError(f"propose_from: expected in (0, 1) or None, got {self.propose_from!r}")
        if not self.proposal_size_m > 0:
            raise ValueError(f"proposal_size_m: expected > 0 m, got {self.proposal_size_m!r}")
        m = self.max_proposals
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ValueError(f"max_proposals: expected a whole number >= 1, got {m!r}")


@dataclass(frozen=True)
class _Rays:
    """Candidate boxes of one view as rig-frame rays: ``origin`` (3,), ``direction`` (K, 3)
    unit, ``angle`` (K,) the box's angular side in radians, ``ok`` (K,) whether the box centre
    has a ray."""

    origin: np.ndarray
    direction: np.ndarray
    angle: np.ndarray
    ok: np.ndarray


def _rays(camera: FisheyeCamera, t_rig_cam: np.ndarray, boxes: np.ndarray) -> _Rays:
    """Boxes (K, 4) raw pixels of ``camera`` -> their centre rays in the rig frame, and each
    box's angular side (between the rays through the middles of its left and right edges)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    c = 0.5 * (b[:, :2] + b[:, 2:])
    half = 0.5 * (b[:, 2] - b[:, 0])
    off = np.stack([half, np.zeros_like(half)], 1)
    pts = np.concatenate([c, c - off, c + off])
    rays, ok = camera.unproject(pts)
    k = len(b)
    centre, left, right = rays[:k], rays[k : 2 * k], rays[2 * k :]
    cos = np.clip(np.sum(left * right, 1), -1.0, 1.0)
    r = np.asarray(t_rig_cam, np.float64)
    return _Rays(
        r[:3, 3].copy(), centre @ r[:3, :3].T, np.arccos(cos), ok[:k] & ok[k : 2 * k] & ok[2 * k :]
    )


def _view_rays(cand: Candidates, camera, t_rig_cam, options: StereoOptions) -> _Rays:
    """The rays of a view's candidates, ``ok`` False for those under ``options.floor``."""
    r = _rays(camera, t_rig_cam, cand.box)
    return replace(r, ok=r.ok & (np.asarray(cand.score) >= options.floor))


def _costs(ra: _Rays, rb: _Rays, options: StereoOptions) -> tuple[np.ndarray, np.ndarray]:
    """:func:`pair_costs` of two views' rays."""
    lo, hi = options.depth_m
    da, db = ra.direction[:, None, :], rb.direction[None, :, :]  # (Ka, 1, 3), (1, Kb, 3)
    w0 = ra.origin - rb.origin
    cos = np.sum(da * db, -1)  # (Ka, Kb)
    d, e = da @ w0, db @ w0  # (Ka, 1), (1, Kb)
    denom = np.maximum(1.0 - cos * cos, 1e-12)
    # the closest points of the two rays, kept within the depth range on both
    za = np.clip((cos * e - d) / denom, lo, hi)
    zb = np.clip(e + za * cos, lo, hi)
    za = np.clip(zb * cos - d, lo, hi)
    gap = np.linalg.norm(w0 + za[..., None] * da - zb[..., None] * db, axis=-1)
    angle_a = np.maximum(ra.angle[:, None], 1e-9)
    angle_b = np.maximum(rb.angle[None, :], 1e-9)
    # the gap seen from each camera, in box sides (angles: a box side is its angular side)
    miss_a = gap / za / angle_a
    miss_b = gap / zb / angle_b
    log_ratio = np.log(angle_b * zb) - np.log(angle_a * za)  # metric size b / a
    ok = (
        ra.ok[:, None]
        & rb.ok[None, :]
        & (miss_a <= options.max_epipolar)
        & (miss_b <= options.max_epipolar)
        & (np.abs(log_ratio) <= np.log(options.max_size_ratio))
    )
    cost = np.where(ok, miss_a + miss_b + np.abs(log_ratio), np.inf)
    return cost, np.where(ok, log_ratio, 0.0)


def pair_costs(
    view_a: tuple[Candidates, FisheyeCamera, np.ndarray],
    view_b: tuple[Candidates, FisheyeCamera, np.ndarray],
    options: StereoOptions,
) -> tuple[np.ndarray, np.ndarray]:
    """For candidates of view a and view b (candidates with raw-pixel boxes, camera, T_rig_cam
    (4, 4)): (Ka, Kb) costs, how far each two that pass the module's two tests are from one
    hand (both gaps in box units plus the absolute log size ratio), inf where they are not one
    hand (candidates under ``options.floor`` are no one's); and (Ka, Kb) log(metric size of b /
    metric size of a) (0 where not one hand)."""
    (ca, cam_a, t_a), (cb, cam_b, t_b) = view_a, view_b
    if not len(ca) or not len(cb):
        return np.full((len(ca), len(cb)), np.inf), np.zeros((len(ca), len(cb)))
    return _costs(_view_rays(ca, cam_a, t_a, options), _view_rays(cb, cam_b, t_b, options), options)


#: distances (m) along a lone candidate's ray at which the other cameras must see it
LONE_DEPTHS_M = np.array([0.2, 0.4, 0.8])


def _seen_by(r: _Rays, idx: np.ndarray, camera: FisheyeCamera, t_rig_cam) -> np.ndarray:
    """(len(idx),) bool: whether ``camera`` sees the rays ``idx`` of ``r`` at each of
    ``LONE_DEPTHS_M`` (a hand there would be in its image too)."""
    pts = r.origin + LONE_DEPTHS_M[None, :, None] * r.direction[idx, None, :]  # (L, 3, 3)
    t = np.asarray(t_rig_cam, np.float64)
    px, ok = camera.project(((pts - t[:3, 3]) @ t[:3, :3]).reshape(-1, 3))
    ok = ok & camera.in_image(px) & camera.in_lens(px)
    return ok.reshape(len(idx), -1).all(1) & r.ok[idx]


@dataclass(frozen=True)
class _Geometry:
    """One frame's candidates as rays (``rays`` per view, None without candidates) and the
    :func:`_costs` of each two views ``costs[(a, b)]``, a < b, both with rays: what
    :func:`proposals` and :func:`fuse_views` share within a frame."""

    rays: list[_Rays | None]
    costs: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]

    def cost(self, a: int, b: int) -> np.ndarray | None:
        """(Ka, Kb) pair costs of views a and b (either order); None where one has no rays."""
        if a < b:
            pair = self.costs.get((a, b))
            return None if pair is None else pair[0]
        pair = self.costs.get((b, a))
        return None if pair is None else pair[0].T


def _geometry(cands, cameras, transforms, options: StereoOptions) -> _Geometry:
    rays = [
        _view_rays(c, cam, t, options) if len(c) else None
        for c, cam, t in zip(cands, cameras, transforms, strict=True)
    ]
    costs = {
        (a, b): _costs(rays[a], rays[b], options)
        for a in range(len(rays))
        for b in range(a + 1, len(rays))
        if rays[a] is not None and rays[b] is not None
    }
    return _Geometry(rays, costs)


def fuse_views(
    cands: Sequence[Candidates],
    cameras: Sequence[FisheyeCamera],
    transforms: Sequence[np.ndarray],
    options: StereoOptions,
    geometry: _Geometry | None = None,
) -> tuple[list[Candidates], list[tuple[int, int, int, int]]]:
    """The candidates of one frame's views (raw-pixel boxes; ``cameras`` and ``transforms``
    T_rig_cam (4, 4) per view) with each pair's evidence shared (module docstring);
    ``geometry``: their ``_geometry`` where already computed.

    Returns the fused candidates per view and the pairs ``(view a, candidate, view b,
    candidate)`` found.
    """
    n = len(cands)
    score = [np.array(c.score, np.float64) for c in cands]
    logit = [to_logit(c.p_left, SIDE_LOGIT_CLIP) for c in cands]
    boxes = [np.array(c.box, np.float64) for c in cands]
    geometry = geometry or _geometry(cands, cameras, transforms, options)
    rays = geometry.rays
    pairs: list[tuple[int, int, int, int]] = []
    resize: list[dict[int, float]] = [{} for _ in range(n)]  # view -> candidate -> log factor
    for a in range(n):
        for b in range(a + 1, n):
            if (a, b) not in geometry.costs:
                continue
            cost, log_ratio = geometry.costs[(a, b)]
            ia, ib = np.nonzero(np.isfinite(cost))
            order = np.argsort(cost[ia, ib], kind="stable")
            used_a: set[int] = set()
            used_b: set[int] = set()
            for o in order:
                i, j = int(ia[o]), int(ib[o])
                if i in used_a or j in used_b:
                    continue
                used_a.add(i)
                used_b.add(j)
                pairs.append((a, i, b, j))
                if options.share_size:  # both boxes to the pair's mean metric size
                    half = 0.5 * log_ratio[i, j]
                    resize[a][i] = resize[a].get(i, 0.0) + half
                    resize[b][j] = resize[b].get(j, 0.0) - half
    for v, factors in enumerate(resize):  # each view's resized boxes in one call
        if factors:
            idx = np.array(list(factors))
            boxes[v][idx] = square_boxes(boxes[v][idx], np.exp(np.array(list(factors.values()))))
    fused_score = [s.copy() for s in score]
    if options.lone_factor < 1 and n > 1:
        paired = {(a, i) for a, i, _, _ in pairs} | {(b, j) for _, _, b, j in pairs}
        for a in range(n):
            if rays[a] is None:
                continue
            lone = np.array([i for i in np.flatnonzero(rays[a].ok) if (a, int(i)) not in paired])
            if not len(lone):
                continue
            seen = np.ones(len(lone), bool)
            for b in range(n):
                if b != a:
                    seen &= _seen_by(rays[a], lone, cameras[b], transforms[b])
            fused_score[a][lone[seen]] *= options.lone_factor
    fused_logit = [g.copy() for g in logit]
    for a, i, b, j in pairs:
        sa, sb = score[a][i], score[b][j]
        fused_score[a][i] = max(fused_score[a][i], 1 - (1 - sa) * (1 - options.support * sb))
        fused_score[b][j] = max(fused_score[b][j], 1 - (1 - sb) * (1 - options.support * sa))
        if options.fuse_sides:
            both = logit[a][i] + logit[b][j]
            fused_logit[a][i] = both
            fused_logit[b][j] = both
    out = [
        Candidates(s, 1.0 / (1.0 + np.exp(-g)), bx)
        for s, g, bx in zip(fused_score, fused_logit, boxes, strict=True)
    ]
    return out, pairs


def proposals(
    cands: Sequence[Candidates],
    cameras: Sequence[FisheyeCamera],
    transforms: Sequence[np.ndarray],
    options: StereoOptions,
    geometry: _Geometry | None = None,
) -> list[tuple[int, np.ndarray]]:
    """Where another camera should look for a hand one camera found: for each view's candidates
    (score >= ``options.propose_from``, at most ``max_proposals``, best first) that no candidate
    of another view pairs with (:func:`pair_costs`' tests), the box the hand would have in that
    view, if its centre falls in that image: the candidate's ray at the depth where its box has
    the metric side ``proposal_size_m``, projected, with that side at that distance.
    ``geometry``: the candidates' ``_geometry`` where already computed. Returns (view, box (4,)
    raw px) pairs.

    Two cameras of a headset see a hand from a few centimetres apart, so its disparity is
    about baseline / hand size (half a box at 0.1 m / 0.2 m) whatever its depth: a metric size
    off by 20 % moves the proposal by a tenth of its box, which the verifier's box refines."""
    if options.propose_from is None:
        return []
    geometry = geometry or _geometry(cands, cameras, transforms, options)
    rays = geometry.rays
    lo, hi = options.depth_m
    out: list[tuple[int, np.ndarray]] = []
    for a, ra in enumerate(rays):
        if ra is None:
            continue
        src = np.flatnonzero(ra.ok & (np.asarray(cands[a].score) >= options.propose_from))
        src = src[: options.max_proposals]
        if not len(src):
            continue
        depth = np.clip(options.proposal_size_m / np.maximum(ra.angle[src], 1e-9), lo, hi)
        points = ra.origin + depth[:, None] * ra.direction[src]  # (S, 3) rig frame
        for b in range(len(rays)):
            if b == a:
                continue
            cost = geometry.cost(a, b)
            lone = np.ones(len(src), bool) if cost is None else ~np.isfinite(cost[src]).any(1)
            if lone.any():
                out += [
                    (b, box) for box in _boxes_at(points[lone], cameras[b], transforms[b], options)
                ]
    return out


def _boxes_at(
    points: np.ndarray, camera: FisheyeCamera, t_rig_cam: np.ndarray, options: StereoOptions
) -> list[np.ndarray]:
    """The square boxes (raw px) of hands of metric side ``options.proposal_size_m`` centred at
    rig-frame ``points`` (S, 3), for those whose centre falls in ``camera``'s image."""
    t = np.asarray(t_rig_cam, np.float64)
    local = (points - t[:3, 3]) @ t[:3, :3]
    px, ok = camera.project(local)
    ok &= camera.in_image(px) & camera.in_lens(px)
    if not ok.any():
        return []
    px, local = px[ok], local[ok]
    pixel = _rays(camera, t, np.concatenate([px - 0.5, px + 0.5], 1))  # a 1-px box at each
    side = options.proposal_size_m / np.linalg.norm(local, axis=1) / np.maximum(pixel.angle, 1e-9)
    boxes = np.concatenate([px - 0.5 * side[:, None], px + 0.5 * side[:, None]], 1)
    return [box for box, v in zip(boxes, pixel.ok, strict=True) if v]


def raw_candidates(
    maps: np.ndarray, to_raw: np.ndarray, floor: float, contract: DetectorContract | None = None
) -> list[Candidates]:
    """Each view's candidates (``decode.candidates`` down to ``floor``) with their boxes mapped
    to raw pixels through ``to_raw`` (K, 2, 3) and squared about their centres."""
    return [
        replace(c, box=square_boxes(transform_boxes(c.box, a))) if len(c) else c
        for c, a in zip(candidates(maps, floor, contract), to_raw, strict=True)
    ]


def decode_views(
    maps: np.ndarray,
    to_raw: np.ndarray,
    cameras: Sequence[FisheyeCamera],
    transforms: Sequence[np.ndarray],
    threshold: float,
    options: StereoOptions | None,
    contract: DetectorContract | None = None,
    floor: float | None = None,
    refine: Callable[[list[Candidates]], list[Candidates]] | None = None,
    propose: Callable[[list[Candidates], list[tuple[int, np.ndarray]]], list[Candidates]]
    | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's hands: maps (K, 5, G, G) of its K views, ``to_raw`` (K, 2, 3) canvas -> raw
    affines, the views' cameras and T_rig_cam (4, 4); ``options`` None: each view alone.

    Candidates down to ``floor`` (default: the lower of ``threshold`` and ``options.floor``)
    are mapped to raw pixels, refined (``refine``: the hand verifier's step,
    ``detector/verify.py``; None: none), fused across views, and each view's hands assigned
    (``decode.assign_sides``) at ``threshold``. ``propose``: the hand verifier's look at the
    boxes :func:`proposals` gives (candidates, [(view, box)]) -> candidates, after ``refine``
    and before the fusion (None: no proposals). Returns (scores (K, 2), boxes (K, 2, 4) raw
    pixels, squared about their centres), slot = side.
    """
    if floor is None:
        floor = threshold if options is None else min(threshold, options.floor)
    raw = raw_candidates(maps, to_raw, floor, contract)
    if refine is not None:
        raw = refine(raw)
    if options is not None and len(raw) > 1:
        geometry = _geometry(raw, cameras, transforms, options)
        if propose is not None and options.propose_from is not None:
            grown = propose(raw, proposals(raw, cameras, transforms, options, geometry))
            if any(c is not old for c, old in zip(grown, raw, strict=True)):  # a view gained one
                geometry = _geometry(grown, cameras, transforms, options)
            raw = grown
        raw, _ = fuse_views(raw, cameras, transforms, options, geometry)
    return stack_hands([assign_sides(c, threshold) for c in raw])
