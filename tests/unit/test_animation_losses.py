"""The silhouette chamfer and the temporal priors of the motion optimiser, and how it builds and stitches its starts."""
from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from services.animation import losses
from services.animation.deform import SurfacePoints, joint_transforms
from services.animation.optimize import _mirror_candidates, _mirrored, _pivots, _Progress, _root_starts, _viterbi
from services.animation.silhouette import (MaskTarget, coverage_pairs, coverage_term, outside_term, sample_at,
                                           sample_density)


def _square_case(offset: float):
    """A 40 x 40 px square mask at 128 px and a dense grid of samples covering it, shifted by ``offset`` px."""
    mask = np.zeros((1, 512, 512), bool)
    mask[0, 160:320, 160:320] = True  # 160 px at 512 = 40 px at 128
    target = MaskTarget.from_masks(mask, 128, 128)
    g = torch.linspace(40 - 0.5 + 0.25, 80 - 0.5 - 0.25, 80)
    uv = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(1, -1, 2) + offset
    return target, uv


def test_silhouette_terms_measure_offsets_in_pixels():
    target, uv = _square_case(0.0)
    density = sample_density(uv[0], target)
    assert abs(density - 4.0) < 0.3  # 80 x 80 samples on 40 x 40 pixels
    radius = 0.75 / math.sqrt(density)
    aligned = float(outside_term(uv, target, density) + coverage_term(uv, coverage_pairs(uv, target, radius), radius))
    assert aligned < 0.05
    for d in (1.0, 2.0):
        out = float(outside_term(uv + d, target, density))
        cov = float(coverage_term(uv + d, coverage_pairs(uv + d, target, radius), radius))
        # a diagonal shift by d moves two of the four sides out and two in by d: per unit of perimeter, about
        # d / 2 outside (plus the small far-off pull) and (d - radius) / 2 uncovered inside
        assert 0.5 * d < out < 0.7 * d
        assert 0.7 * (d - radius) / 2 < cov < 1.3 * (d - radius) / 2


def test_targets_made_in_one_pass_equal_each_made_alone():
    """The fit builds its stages' targets in one pass over the frames: each must be what its size alone gives,
    the seeded subset of edge pixels included (a 64-px target keeps fewer than the frame's edge holds)."""
    yy, xx = np.mgrid[:300, :400]
    masks = np.stack([(xx - 200 - 3 * t) ** 2 / 150 ** 2 + (yy - 150) ** 2 / (60 + t) ** 2 < 1 for t in range(4)])
    masks[2] = False
    sizes = [(64, 48, 100), (256, 192, 4000), (128, 96, 300)]
    assert len(MaskTarget.from_masks(masks, 64, 48, max_points=10 ** 6).fg[0]) > 100
    for (width, height, points), target in zip(sizes, MaskTarget.at_sizes(masks, sizes)):
        alone = MaskTarget.from_masks(masks, width, height, max_points=points)
        assert target.size == (width, height) and len(target.fg[0]) <= points and len(target.fg[2]) == 0
        assert torch.equal(target.sdf, alone.sdf) and torch.equal(target.area, alone.area)
        assert torch.equal(target.edge_length, alone.edge_length)
        assert all(torch.equal(a, b) for a, b in zip(target.fg, alone.fg))


def test_per_frame_terms_tell_frames_apart_and_average_to_the_term():
    """What the optimiser's per-frame starts compare: frame 1 shifted 2 px costs more than frame 0 in place, and
    the per-frame values average to the term the fit minimises."""
    _, uv = _square_case(0.0)
    masks = np.zeros((2, 512, 512), bool)
    masks[:, 160:320, 160:320] = True
    target = MaskTarget.from_masks(masks, 128, 128)
    uv = torch.cat([uv, uv + 2.0])
    density = sample_density(uv[0], target)
    radius = 0.75 / math.sqrt(density)
    pairs = coverage_pairs(uv, target, radius)
    for term, args in ((outside_term, (uv, target, density)), (coverage_term, (uv, pairs, radius))):
        frames = term(*args, per_frame=True)
        assert frames.shape == (2,) and frames[1] > frames[0] + 0.3
        assert torch.isclose(frames.mean(), term(*args))
    tracks = torch.zeros(2, 3, 2)
    valid = torch.tensor([[True, True, False], [True, False, False]])
    pred = tracks + torch.tensor([[[1.0, 0.0]], [[3.0, 0.0]]])
    frames = losses.track_term(pred, tracks, valid, per_frame=True)
    assert frames[1] > frames[0] and torch.isclose(frames.mean(), losses.track_term(pred, tracks, valid))
    colours = torch.tensor([[0.3, 0.3, 0.4], [0.5, 0.2, 0.3], [0.2, 0.6, 0.2]])  # the samples' own, (N, 3)
    seen = colours.expand(2, 3, 3).clone()
    seen[1, 0] = torch.tensor([0.6, 0.2, 0.2])  # frame 1 shows another colour under sample 0
    frames = losses.colour_term(seen, colours, valid, per_frame=True)
    assert frames[0] < 1e-6 < frames[1] and torch.isclose(frames.mean(), losses.colour_term(seen, colours, valid))


def test_silhouette_gradients_pull_samples_back():
    target, uv = _square_case(3.0)
    density = sample_density(_square_case(0.0)[1][0], target)
    uv.requires_grad_(True)
    radius = 0.75 / math.sqrt(density)
    loss = outside_term(uv, target, density) + coverage_term(uv, coverage_pairs(uv, target, radius), radius)
    loss.backward()
    assert (uv.grad.sum(dim=(0, 1)) > 0).all()  # descending moves the samples back towards -x, -y


def test_temporal_priors():
    rng = np.random.default_rng(0)
    still = torch.as_tensor(np.tile(Rotation.random(5, random_state=1).as_quat(), (6, 1, 1)), dtype=torch.float32)
    assert float(losses.rotation_smoothness(still)) < 1e-10
    assert float(losses.rotation_acceleration(still)) < 1e-10
    assert float(losses.coherence(still, [-1, 0, 1, 1, 3])) < 1e-10
    theta = 0.05
    step = torch.as_tensor(Rotation.from_rotvec([[0, 0, theta * t] for t in range(4)]).as_quat(), dtype=torch.float32)
    assert abs(float(losses.rotation_smoothness(step[:, None])) - theta ** 2) < 1e-5  # chordal form ~ theta^2
    assert float(losses.rotation_acceleration(step[:, None])) < 1e-10  # constant angular velocity
    flip = step.clone()
    flip[2] = -flip[2]  # q and -q are the same rotation
    assert abs(float(losses.rotation_smoothness(flip[:, None])) - theta ** 2) < 1e-5
    assert float(losses.rotation_acceleration(flip[:, None])) < 1e-10
    assert float(losses.rotation_acceleration(step[:2, None])) == 0.0  # two frames have no acceleration (not NaN)
    glide = torch.arange(5.0)[:, None] * torch.tensor([0.1, 0.0, -0.05])  # a root at constant velocity
    assert float(losses.translation_acceleration(glide)) < 1e-10 < float(losses.translation_smoothness(glide))
    jump = torch.zeros(5, 3)
    jump[2, 0] = 0.3  # a root that stays put but for one frame: accelerations 0.3, -0.6, 0.3 over 3 triples
    assert abs(float(losses.translation_acceleration(jump)) - (0.09 + 0.36 + 0.09) / 3) < 1e-6
    assert float(losses.translation_acceleration(jump[:2])) == 0.0
    view = torch.tensor([0.0, 0.6, 0.8])  # a root moving across the view costs nothing, along it its distance
    assert abs(float(losses.offset_along(glide * torch.tensor([1.0, 0.0, 0.0]), view))) < 1e-10
    assert abs(float(losses.offset_along(torch.tensor([[0.0, 0.0, 0.0], [0.0, -0.3, -0.4]]), view)) - 0.25) < 1e-6
    x = torch.as_tensor(rng.normal(size=(3, 2)), dtype=torch.float32)
    assert float(losses.charbonnier(torch.zeros(3, 2), 1.0).abs().max()) == 0.0
    assert torch.all(losses.charbonnier(x, 1.0) <= x.norm(dim=-1))


def test_a_track_far_off_pulls_the_fit_less_than_one_near_it():
    """The tracks' Cauchy penalty: quadratic near zero, and its pull falls off beyond the scale, where
    Charbonnier's stays at 1; a drifted track (20 px off) pulls a fifth of what Charbonnier's does at scale 2."""
    r = torch.tensor([[0.1, 0.0], [2.0, 0.0], [20.0, 0.0]], requires_grad=True)
    losses.cauchy(r, 2.0).sum().backward()
    pull = r.grad[:, 0]
    assert abs(float(losses.cauchy(r[:1].detach(), 2.0)) - 0.1 ** 2 / 2.0) < 1e-4
    assert float(pull[2]) < float(pull[1]) and abs(float(pull[2]) - 0.198) < 1e-3
    tracks, valid = torch.zeros(1, 3, 2), torch.ones(1, 3, dtype=torch.bool)
    assert float(losses.track_term(r[None].detach(), tracks, valid, robust=2.0)) < float(
        losses.track_term(r[None].detach(), tracks, valid))


def test_a_track_metric_measures_each_residual_in_its_own_frame():
    """track_term with a metric: a residual along an edge (metric 0.3 there) costs what 0.3 of it costs plainly."""
    pred = torch.tensor([[[0.0, 3.0], [4.0, 0.0]]])
    tracks, valid = torch.zeros(1, 2, 2), torch.ones(1, 2, dtype=torch.bool)
    metric = torch.tensor([[[1.0, 0.0], [0.0, 0.3]]]).expand(1, 2, 2, 2)
    scaled = torch.tensor([[[0.0, 0.9], [4.0, 0.0]]])
    assert torch.isclose(losses.track_term(pred, tracks, valid, robust=3.0, metric=metric),
                         losses.track_term(scaled, tracks, valid, robust=3.0))


def test_stitching_finds_the_cheapest_sequence_of_starts():
    """Each frame comes from the start that fits it best unless switching between starts costs more."""
    unary = torch.tensor([[0.0, 0.0, 0.0, 1.0, 1.0, 0.0],
                          [1.0, 1.0, 0.6, 0.0, 0.0, 0.3]])
    free = torch.zeros(2, 2, 5)
    assert _viterbi(unary, free).tolist() == [0, 0, 0, 1, 1, 0]
    switch = 0.5 * (1 - torch.eye(2))[:, :, None].expand(2, 2, 5)
    assert _viterbi(unary, switch).tolist() == [0, 0, 0, 1, 1, 1]  # the last frame's 0.3 does not pay a switch
    g = torch.Generator().manual_seed(0)
    unary, pair = torch.rand(3, 6, generator=g), torch.rand(3, 3, 5, generator=g)

    def cost(path):
        return sum(float(unary[s, t]) for t, s in enumerate(path)) + sum(
            float(pair[a, b, t]) for t, (a, b) in enumerate(zip(path, path[1:])))

    best = min(itertools.product(range(3), repeat=6), key=cost)
    assert _viterbi(unary, pair).tolist() == list(best)


def _skinned_to(load: list[float]) -> SurfacePoints:
    """Surface samples, one per joint, each skinned wholly to its joint and weighing ``load[j]`` of the surface."""
    J = len(load)
    return SurfacePoints(torch.zeros(J, 3), torch.arange(J)[:, None], torch.as_tensor(load)[:, None])


def test_turned_starts_also_turn_the_body_of_a_rig_rooted_at_the_feet():
    # root (0) at the feet; its children: the body (1, with the arm 3 below it) and a planted foot (2)
    parents = [-1, 0, 0, 1]
    assert _pivots(parents, _skinned_to([0.0, 0.5, 0.03, 0.47])) == [0, 1]
    assert _pivots(parents, _skinned_to([0.0, 0.6, 0.4, 0.0])) == [0]  # a leg that big is not a planted foot
    assert _pivots(parents, _skinned_to([0.0, 0.7, 0.0, 0.3])) == [0]  # the body is everything: same as the root
    # a frame whose video shows the body turned 30 degrees about the camera's horizontal axis (the world's x)
    T = 3
    rest = torch.zeros(T, 4, 4)
    rest[..., 3] = 1.0
    body_turn = torch.as_tensor(Rotation.from_rotvec([math.radians(30.0), 0.0, 0.0]).as_quat(), dtype=torch.float32)

    def score(quats):  # (T, J, 4) -> (T,): frame 2 wants the body turned and the root still
        miss = (quats[:, 1] - body_turn).norm(dim=-1) + (quats[:, 0] - rest[0, 0]).norm(dim=-1)
        return torch.where(torch.arange(T) == 2, miss, torch.zeros(T) + 1.0)

    starts = _root_starts(((), (30.0, 60.0)), rest, np.eye(3), score, pivots=[0, 1])
    assert len(starts) == 2 and torch.equal(starts[0], rest)
    assert torch.allclose(starts[1][2, 1], body_turn) and torch.equal(starts[1][2, 0], rest[0, 0])
    assert torch.equal(starts[1][:2], rest[:2])  # frame 0 stays at rest; frame 1 prefers no turn (all cost 1)
    # without the pivot no root turn beats standing still, so the turned set is the rest pose again (dropped)
    assert len(_root_starts(((), (30.0, 60.0)), rest, np.eye(3), score)) == 1


def test_colour_term_ignores_shading_and_pulls_samples_onto_their_colour():
    # a red left half and a blue right half; shading the blue half darker leaves its chromaticity
    img = torch.zeros(1, 3, 32, 32)
    img[0, 0, :, :16] = 0.8
    img[0, 2, :, 16:] = 0.8
    shaded = img.clone()
    shaded[0, :, :, 16:] *= 0.6
    a, b = losses.chromaticity(img), losses.chromaticity(shaded)
    assert float((a[..., 16:] - b[..., 16:]).abs().max()) < 0.15  # 40 % darker: 0.73 -> 0.62 (dark pixels damped)
    assert float((a[..., :16] - a[..., 16:]).abs().max()) > 0.5
    # red samples 2 px into the blue half (within the blur) move back across the edge under the term's gradient
    blurred = torch.nn.functional.avg_pool2d(a, 5, stride=1, padding=2, count_include_pad=False)
    reference = a[0, :, 16, 4].expand(8, 3)
    uv = torch.stack([torch.full((8,), 17.0), torch.linspace(8, 24, 8)], -1)[None].requires_grad_(True)
    shown = torch.ones(1, 8, dtype=torch.bool)

    def cost(which=shown):
        return losses.colour_term(sample_at(blurred, uv).transpose(1, 2), reference, which)

    start = float(cost().detach())
    for _ in range(100):
        (g,) = torch.autograd.grad(cost(), uv)
        with torch.no_grad():
            uv -= 20.0 * g
    assert float(cost().detach()) < 0.2 * start
    assert float(uv.detach()[0, :, 0].max()) < 15.5
    assert float(cost(~shown).detach()) == 0.0  # samples the estimate does not show cost nothing


def _arm(elbow_turn: float) -> tuple[torch.Tensor, list[int], torch.Tensor]:
    """A root, a shoulder, an elbow and a hand along the world's x (the image plane of a camera on the z axis),
    and two frames: the rest pose, and the forearm turned by ``elbow_turn`` degrees about y (out of that plane).
    Returns (joints (4, 3), parents, quaternions (2, 4, 4))."""
    joints = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.4, 0.0, 0.0], [0.7, 0.0, 0.0]])
    quats = torch.zeros(2, 4, 4)
    quats[..., 3] = 1.0
    quats[1, 2] = torch.as_tensor(Rotation.from_rotvec([0.0, math.radians(elbow_turn), 0.0]).as_quat())
    return joints, [-1, 0, 1, 2], quats


def test_a_mirrored_bone_shows_the_camera_the_same_image_from_its_other_side():
    joints, parents, quats = _arm(40.0)
    centre = np.array([0.2, 0.1, 3.0])
    still = torch.zeros(2, 3)
    _, _, before = joint_transforms(joints, parents, quats, still)
    turned = _mirrored(joints, parents, quats, still, 2, centre)
    _, _, after = joint_transforms(joints, parents, turned, still)
    assert torch.allclose(after[:, :3], before[:, :3], atol=1e-6)  # the elbow and what holds it stay
    hand, moved = before[1, 3], after[1, 3]
    c = torch.as_tensor(centre, dtype=torch.float32)
    ray, ray_after = (hand - c) / (hand - c).norm(), (moved - c) / (moved - c).norm()
    assert torch.allclose(ray, ray_after, atol=1e-5)  # the same pixel ...
    assert abs(float((moved - before[1, 2]).norm() - (hand - before[1, 2]).norm())) < 1e-5  # ... the same bone
    assert float((moved - hand).norm()) > 0.2  # ... on the other side: towards the camera, not away from it
    assert float((moved - c).norm()) < float((hand - c).norm())
    # mirrored twice is where it started
    back = _mirrored(joints, parents, turned, still, 2, centre)
    assert torch.allclose(joint_transforms(joints, parents, back, still)[2], before, atol=1e-5)


def test_the_bones_tried_on_their_other_side_are_those_out_of_the_image_plane():
    joints, parents, quats = _arm(40.0)
    centre = np.array([0.4, 0.0, 3.0])  # above the elbow: the upper arm is square to the elbow's ray
    still = torch.zeros(2, 3)
    # the forearm's other side is 0.42 away at frame 1 (0.06 at rest, in perspective); the upper arm has none
    assert _mirror_candidates(joints, parents, quats, still, centre, count=3, least=0.1) == [2]
    assert _mirror_candidates(joints, parents, quats, still, centre, count=3, least=0.1, skip=[2]) == []
    assert _mirror_candidates(joints, parents, quats, still, centre, count=3, least=0.3) == []
    # a forearm that stays in the image plane is not worth a try
    assert _mirror_candidates(joints, parents, _arm(0.0)[2], still, centre, count=3, least=0.1) == []


def test_progress_never_goes_back_when_the_fit_finds_more_to_do():
    """The fit adds iterations as it goes (more starts, a kept turn carried through the later stages): the bar
    spreads what is left over them instead of going back, and ends at 100 with the last iteration."""
    seen = []
    bar = _Progress(seen.append, 100)
    for _ in range(60):
        bar.advance()
    assert seen[-1] == 60.0
    bar.grow(100)  # 140 iterations left where 40 were
    bar.advance()
    assert seen[-1] > 60.0 and abs(seen[-1] - (60.0 + 40.0 / 140)) < 1e-9
    bar.advance(139)
    assert seen[-1] == 100.0 and all(b >= a for a, b in zip(seen, seen[1:]))
