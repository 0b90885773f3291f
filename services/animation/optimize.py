"""The motion optimiser: per-frame local joint quaternions and root translation fitted to 2-D video evidence.

Unknowns are frames 1..T-1 (frame 0 is the rest pose): local quaternions (T-1, J, 4) for every joint (the root's is
the root rotation, about the root joint) and the root translation (T-1, 3). Every iteration poses all frames at
once (FK from :mod:`services.rig.kinematics`, top-k skinning of surface samples from :mod:`.deform`), projects them
and sums: point tracks (vertices and joint anchors, under a Cauchy penalty so that drifted ones pull little), the
two-way silhouette chamfer, the colour of the video under the samples the current estimate shows against the
samples' own colour in the first frame (in chromaticity, which shading changes little: a point-sampled stand-in for
the paper's RGB term, and the one cue inside the silhouette once the point tracks are lost, which on flat-coloured
assets is within a few frames), optionally optical flow at the points the current estimate shows (off by default:
it did not help on the benchmark), where the user gives a monocular depth model the agreement of the visible
samples' disparity with it, the paper's temporal priors, and a pull of the root translation's part along the
viewing axis towards the rest pose's, the one unknown that a single view pins least.
The schedule follows the paper (AdamW, linear warm-up then linear decay, gradient clipping at 1, best-state reset)
and adds coarse-to-fine stages: few samples on small masks first, then more on larger ones.
A turn out of the image plane changes the silhouette only to second order at the rest pose, so a fit started
there leaves a body that falls towards or away from the camera upright; the first stage therefore also runs from
per-frame turned starts (:func:`_root_starts`; turned at the root and, where the root sits at the feet, at the
body: :func:`_pivots`). Each start's fit can be right on some frames and wrong on others,
so the first stage then runs once more from a start stitched from them frame by frame (:func:`_viterbi` over each
frame's image terms, colour included, at the last stage's resolution, and the priors between consecutive frames),
and the fit goes on from whichever of these ended the stage lowest.
A bone seen in one view shows the same image pointing towards the camera or away from it (its child on the same
ray at the same distance from the joint), and a fit that took the wrong side early keeps it: the benchmark's
Enemy_Flying held its left forearm behind the body for the whole clip, its hand 18 % of the diagonal off. So the
first stage's result is then tried with each of the few bones whose other side lies furthest turned to that side
at every frame (:func:`_mirror_candidates`, :func:`_mirrored`), the stage rerun from there, and the turn kept where
the stage's loss does not rise by more than a near tie and the last stage's terms prefer it; where one is kept,
the fit without the turns goes on through the later stages as well, and the one that ends lower wins.

Image-space terms are in pixels of a ``reference`` resolution (256 on the long side), whatever resolution each
term is computed at, so fixed weights replace the paper's calibration at iteration 0 (which divides by the RGB
term's value; there is no RGB term here).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from services.animation import losses
from services.animation.camera import Camera
from services.animation.deform import SurfacePoints, joint_transforms, skin
from services.animation.silhouette import (MaskTarget, coverage_pairs, coverage_term, outside_term, sample_at,
                                           sample_density, signed_distance)
from services.animation.visibility import point_visible
from services.rig.kinematics import quat_to_matrix

REFERENCE = 256.0


class Cancelled(RuntimeError):
    """Raised when ``should_cancel()`` returns True."""


@dataclass(frozen=True)
class Stage:
    """``mask_side`` long side of the masks in pixels; ``samples`` silhouette samples used; ``iterations``;
    ``lr`` peak learning rate; ``priors`` scales the priors' weights (smooth, coherence, root, root depth);
    ``aperture``: measure the tracks with the observations' ``track_metric`` (otherwise in plain pixels)."""

    mask_side: int
    samples: int
    iterations: int
    lr: float
    priors: float = 1.0
    aperture: bool = False


@dataclass(frozen=True)
class Weights:
    """Weights of the loss terms; image terms are in reference pixels, rotations in radians^2."""

    track: float = 1.0
    outside: float = 3.0     # the two silhouette terms: 3 beat 1 on 8 of the 9 benchmark clips (front views most)
    coverage: float = 3.0
    flow: float = 0.0        # off: on the benchmark clips DIS flow made the joints worse at 0.5 and at 0.1
    # the samples' chromaticity against the video's: on the 9-clip bench, against the same code without it on the
    # same machine, 2.45 to 2.42 % joint error with seed 0 and 2.68 to 2.55 % with seed 1 (Character 8.72 to 8.04
    # and 8.60 to 8.01, Fox 3.12 to 2.96 and 3.37 to 3.13; Enemy_Flying 4.38 to 4.94 with seed 0), IoU 0.963 to
    # 0.964, for 1.17x the optimiser's time; 30 made the Enemy_Flying worse still (5.51 %)
    colour: float = 10.0
    depth: float = 10.0      # with a depth model; on true depth 20 and 30 were no better, 100 and 300 much worse
    smooth: float = 0.2      # lambda_s, on rotation smoothness + 10 x acceleration
    coherence: float = 10.0  # lambda_c
    root: float = 1.0        # lambda_r, on root translation (normalised units) and root rotation smoothness
    # on the root translation's acceleration (normalised units): without it the root jumped for a frame at no cost
    # (the Character's, which stays put, by 23 % of the diagonal at frame 39). With the stitch scored at the last
    # stage's view (below), 9-clip bench on one machine, seed 0: 1.91 to 1.83 % joint error (Enemy_Flying 4.84 to
    # 4.45, Horse 1.82 to 1.72, Character 3.88 to 3.70), jitter 1.29 to 1.21; alone, without that: 2.04 to 2.01 %
    # (seed 0) and 2.28 to 2.27 % (seed 1), jitter 1.32 to 1.21
    root_acceleration: float = 30.0
    # on the root translation's part along the camera's viewing axis (normalised units, mean |.| over frames),
    # which one view pins least. Without it the Character's root, which stays put, drifted up to 6.6 % of the
    # diagonal along that axis (seed 0; with the root held at rest instead: 2.95 to 2.28 % joint error). 9-clip
    # bench, seeds 0-4, against none: 1.444 / 1.399 / 1.420 / 1.468 / 1.424 to 1.228 / 1.160 / 1.183 / 1.194 /
    # 1.196 % (mean 1.431 to 1.192; Character 3.02 to 2.39, Enemy_Flying 2.95 to 2.47, Horse 1.52 to 1.27, Fox
    # 2.29 to 2.12, Crab 0.67 to 0.51; the fish, whose roots lunge, as well: Koi 0.43 to 0.33, Tuna 0.82 to 0.70,
    # its seed 0 the one fit of 45 worse, 0.64 to 0.73), IoU 0.972 both, the timing clip 50.4 to 50.7 s; the
    # demos' IoU against their video masks 0.978 / 0.949 to 0.977 / 0.947. 10, on the Character with seeds
    # 0 / 1, Koi and Enemy_Flying with seed 0: 3.77 / 2.40, 0.35, 2.65 % against 30's 2.25 / 2.43, 0.30, 2.78
    root_depth: float = 30.0


@dataclass(frozen=True)
class Config:
    """The schedule: coarse-to-fine ``stages``, each with its own AdamW (``warmup`` steps from ``min_lr`` to the
    stage's lr, then linear decay to ``min_lr``), gradient clipping at ``clip``, and the paper's reset to the best
    state when the loss exceeds ``blowup`` times the best or has not improved for ``patience`` steps, after which
    the stage goes on at ``reset_lr_decay`` times its lr."""

    # the 256-px stage (and filled mask holes) took the 9-clip bench from 3.98 to 3.47 % joint error, IoU 0.941 to
    # 0.950; weaker temporal priors (x0.1 in the first stage, x0.3 after) from 3.40 to 3.14 %, IoU 0.951 to 0.955: early
    # frames, where the motion is small and its direction out of the image plane unseen, no longer hold the later
    # ones (x0.1 only in the first stage: 3.22 %; x0.3 in all: 3.17 %). Iterations 60/100/100 instead of 80/60/60
    # (the first stage runs once per start): 2.79 to 2.66 %, IoU 0.959 to 0.961 (80/100/100: 2.64 %; 80/60/120: 2.66 %;
    # 80/140/140: worse, the tube 0.50 to 0.71 and the Shark 1.34 to 1.57). Priors x0.1 in the last stage instead of
    # x0.3 (the true motion's parent-child coherence cost outweighed its better silhouette and colour there): seeds
    # 0 / 1 / 2, 1.73 / 1.73 / 1.78 to 1.71 / 1.71 / 1.75 % joint error (Character 3.65 to 3.54 with seed 0, Tuna
    # 0.49 to 0.41, Koi 0.55 to 0.47; Shark 0.79 to 0.85), jitter 1.19 to 1.21 (seed 0); x0.03: 1.70 % with seed 0
    # but the tube's jitter 1.20 to 1.51; x0.1 in the middle stage as well: 1.71 %. With those priors, 200 iterations
    # in the last stage instead of 100: seeds 0 / 1 / 2, 1.71 / 1.71 / 1.75 to 1.64 / 1.64 / 1.67 % (Character 3.54 /
    # 3.42 / 3.95 to 3.14 / 3.00 / 3.47, Horse 1.93 / 2.05 / 1.95 to 1.69 / 1.76 / 1.73; Fox 2.66 / 2.60 / 2.62 to 2.74
    # / 2.66 / 2.68) for a median 22 to 29 s a clip; 140: 1.68 / 1.68 / 1.72 %; 300: 1.62 % (seed 0) for 35 s.
    # With fewer mask-edge pixels on the small stages (``edge_points``), which pays for it, 300 instead of 200
    # (an AMD EPYC machine, seeds 0 / 1 / 2): 1.542 / 1.488 / 1.533 to 1.496 / 1.481 / 1.540 % (Character 3.14 /
    # 3.00 / 3.47 to 2.87 / 2.84 / 3.12, Horse 1.69 / 1.76 / 1.73 to 1.57 / 1.61 / 1.60; Fox 2.71 / 2.66 / 2.79 to
    # 2.79 / 2.79 / 3.18, Tuna 0.64 to 0.76 and Koi 0.42 to 0.55 with seed 2), IoU 0.971 both, for 1.04-1.17x the
    # time (side by side: the timing clip 58.0 to 60.5 s, the fish demo 59.0 to 64.4 s, the crocodile, whose fit
    # keeps a turn and so runs the last stage twice, 73.7 to 86.1 s). 400 instead of 300, with the old skinning,
    # seeds 0-4: 1.496 / 1.481 / 1.540 / 1.481 / 1.510 to 1.486 / 1.473 / 1.529 / 1.477 / 1.498 % (mean 1.502 to
    # 1.493; the Fox 2.84 / 2.76 / 2.96 with seeds 0-2 without the cap: the iterations hurt it, not the cap), for
    # 1.17x the timing clip's time; with the sparse skinning (services.animation.deform.skin): 1.546 / 1.510 /
    # 1.527 / 1.548 / 1.535 (mean 1.533) to 1.543 / 1.494 / 1.490 / 1.543 / 1.530 (1.520). Lower on every seed
    # both times, but for 1.2x the time that the sparse skinning saved (the timing clip alone, old head against
    # new: 57.7-60.3 against 47.5-47.8 s at 300, 59.9-63.7 against 57.1-59.4 s at 400), so 300 stays. The sparse
    # product's rounding (1e-6) changes the benchmark's rendered videos by a few pixels a frame, and the Crab's
    # noise-background masks and tracks with them (0.76-0.84 to 0.88-1.05 %): unpaired figures move by more than
    # 300 to 400 moves them. The last stage measures the tracks along edges at 0.3 (``aperture``,
    # services.animation.tracks.aperture_metric), seeds 0-4: 1.510 / 1.466 / 1.504 / 1.513 / 1.496 to 1.586 /
    # 1.389 / 1.420 / 1.468 / 1.424 % (mean 1.498 to 1.457; Fox 2.81 to 2.29, Horse 1.67 to 1.52, Tuna 0.76 to
    # 0.82; Enemy_Flying 2.91 to 3.19, its forearm's turn lost with seed 0: 3.00 to 4.26), IoU 0.971 to 0.972. In
    # every stage: mean 1.524 (Fox 2.16, Character 3.02 to 3.74: the first frames' tracks, along edges too, hold the
    # start of its fall); floor 0.5 or a 21-px block there, seeds 0-2: the Character 4.01 and 3.63
    stages: tuple[Stage, ...] = (Stage(64, 1200, 60, 3e-2, priors=0.1), Stage(128, 2400, 100, 1e-2, priors=0.3),
                                 Stage(256, 4800, 300, 5e-3, priors=0.1, aperture=True))
    weights: Weights = field(default_factory=Weights)
    # the same AdamW first steps: warmed up over 20 steps instead of 10, 9-clip bench, seeds 0 / 1 / 2: 1.89 / 1.88 /
    # 1.90 to 1.81 / 1.90 / 1.88 % joint error (Enemy_Flying 4.44 / 4.44 / 4.17 to 4.19 / 4.11 / 4.09, Tuna 0.56 /
    # 0.64 / 0.56 to 0.55 / 0.46 / 0.54; Horse 2.02 / 2.04 / 1.94 to 1.94 / 2.14 / 2.00), IoU 0.967 to 0.969
    warmup: int = 20
    min_lr: float = 1e-5
    clip: float = 1.0
    patience: int = 40
    blowup: float = 2.0
    # each reset multiplies the stage's lr by this. A fresh AdamW's first steps move every unknown by about the lr
    # whatever its gradient, which from a fitted pose can double the loss within three steps (the Horse's middle
    # stage: 1.47 to 3.05); with the lr kept, the reset retraced that path every few steps and the stage never left
    # its start (22 resets in 100 iterations; the stitched first stage 18). 9-clip bench, seeds 0 / 1 / 2, against
    # 1.0: 1.92 / 1.90 / 2.02 to 1.89 / 1.88 / 1.90 % joint error (Horse 2.02 / 2.09 / 2.33 to 2.02 / 2.04 / 1.94,
    # Tuna 0.70 / 0.63 / 0.65 to 0.56 / 0.64 / 0.56, Character 4.51 / 4.53 / 5.76 to 4.40 / 4.34 / 5.23), IoU 0.967
    reset_lr_decay: float = 0.5
    translation_lr_scale: float = 1.0
    # the point tracks' Cauchy scale in reference pixels (None: Charbonnier, linear far out). On flat-shaded
    # low-poly textures LK drifts, and at the true motion the track term was 0.45 against 0.17 for a wrong fit
    # (Enemy_Flying) and 1.13 against 0.64 (Character): drifted tracks held the fit. 9-clip bench, seeds 0 / 1 / 2 on
    # one machine, against Charbonnier: 1.81 / 1.90 / 1.88 to 1.73 / 1.73 / 1.78 % joint error (Character 4.16 / 5.11 /
    # 5.02 to 3.65 / 3.50 / 4.09, Fox 2.79 / 2.67 / 2.70 to 2.63 / 2.58 / 2.60; Tuna 0.55 / 0.46 / 0.54 to 0.49 /
    # 0.64 / 0.66, Enemy_Flying 4.19 / 4.11 / 4.09 to 4.24 / 4.23 / 4.17), IoU 0.968-0.969 either way; scale 2 (seed
    # 0 / 1 / 2): 1.73 / 1.79 / 1.91, 1: 1.85, 5: 1.78 (seed 0)
    track_scale: float | None = 3.0
    # iterations between re-assignments of uncovered mask-edge pixels to samples; 8 would save a third of the
    # assignment's time (12.7 s of the timing clip's 58.8) but, seeds 0 / 1 / 2: Character 2.87 / 2.84 / 3.12 to
    # 3.15 / 3.18 / 3.45 %, Enemy_Flying 2.70 to 4.23 with seed 2 (Fox 2.79 / 2.79 / 3.18 to 2.70 / 2.60 / 2.96)
    coverage_refresh: int = 4
    depth_tolerance: float = 0.1  # depth slack of the flow term's visibility test (longest side of the mesh: 1)
    # the depth term's: with 0.1 the far side of thin bodies seen side-on counted as seen (the Fox's correlation with
    # the true disparity was 0.4 at the true motion); 0.01 took the bench with true depth from 2.73 to 2.50 %
    depth_term_tolerance: float = 0.01
    # where the first stage starts from (see _root_starts): the rest pose, and two sets of root turns out of the
    # image plane. On the 9-clip bench they took the joint error from 3.14 to 2.79 %, IoU 0.955 to 0.959 (the
    # Character falling backwards seen from the front 12.19 to 9.26 %, Koi 1.01 to 0.92, tube 0.60 to 0.50, no
    # clip worse) for a median 1.6x the optimiser's time (1.1x where the turned starts pick no turn and are skipped).
    # Turning the body as well where the root sits at the feet (_pivots): 2.32 to 2.04 % with seed 0 and 2.57 to
    # 2.28 % with seed 1 (Character 7.82 to 5.35 and 8.06 to 5.53; Fox and Horse within 0.07; the other clips have
    # no such pivot), for 1.2x the Fox's time and the same for the Character
    starts: tuple[tuple[float, ...], ...] = ((), (45.0, 90.0), (30.0, 60.0))
    # iterations of the first stage from the start stitched frame by frame from the starts' fits (0: none). On the
    # 9-clip bench, against the same code without it on the same machine: 2.65 to 2.45 % joint error (Enemy_Flying
    # 6.23 to 4.38, Koi 0.88 to 0.56, Horse 2.00 to 1.86; Character 8.25 to 8.72, Shark 1.35 to 1.43, Tuna 0.80 to
    # 0.85), IoU 0.961 to 0.963, jitter 1.36 to 1.33, 1.16x the optimiser's time where it runs; with seed 1 2.80 to
    # 2.68 % (Enemy_Flying 6.18 to 4.53, Koi 1.09 to 0.71; Character 7.89 to 8.60). Each frame's best fit
    # without the priors between frames: 2.43 %, jitter 1.45; priors x10 in the stitch: 2.60 %; a fourth start set
    # (20, 40 degrees): 2.49 %; 30 iterations at a third of the lr: 2.50 %. Each frame scored at the last stage's
    # masks with the colour term rather than at the first stage's without it (the root acceleration prior on both
    # sides, one machine): 2.01 to 1.83 % with seed 0 (Character 4.86 to 3.70: its first fall is the body's, not
    # the root's turned with the feet turned back, which the coarse masks could not tell apart; Enemy_Flying 4.40
    # to 4.45) and 2.27 to 2.24 % with seed 1; at the middle stage's masks 1.87 and 2.24 %
    stitch: int = 60
    # after the first stage, how many bones to try turned to their other side (see _mirror_candidates), and how
    # far (longest side of the mesh: 1, mean over frames) that must move a bone's children for it to be tried.
    # 9-clip bench, seeds 0 / 1 / 2 on one machine, against none: 1.64 / 1.64 / 1.67 to 1.49 / 1.55 / 1.59 %
    # joint error (Enemy_Flying 4.20 / 4.24 / 4.15 to 2.91 / 2.88 / 2.82: its left forearm; Horse 1.69 / 1.76 /
    # 1.73 to 1.69 / 2.24 / 2.15 and Fox 2.74 / 2.66 / 2.68 to 2.74 / 2.77 / 2.85: a back leg turned that the
    # last stage's fit would not have; Character unchanged: its fists go wrong on a few frames each, not all), IoU
    # 0.971, for a median 1.2x the time (33.0 to 39.7 s a clip, seed 2 side by side). Kept on the first stage's
    # loss alone (no check at the last stage's masks): Horse 2.32 with seed 0; the turned starts' pivots tried as
    # well: the Fox's Body, 3.33. Tried instead after the last stage (60 iterations at its lr) or after the middle
    # one (60 at the first's lr), no turn won, the Enemy_Flying's forearm included. ``flip_iterations``: the
    # first stage's reruns from the turns; 30 kept none (seed 1: 1.64 %, the Enemy_Flying 4.24), 90: seeds 1 / 2
    # 1.55 / 1.64 % (Tuna 0.64 to 0.77 and Enemy_Flying 2.82 to 3.05 with seed 2)
    # Where a turn is kept, the fit without it goes on through the later stages too and the lower final loss
    # wins: the Horse's wrong back-leg turn ends higher (0.804 against 0.731 with seed 1). On another machine
    # (an AMD EPYC, where the same code and seeds give other figures: the Tuna 0.90 % with seed 0, not 0.48),
    # seeds 0 / 1 / 2 against keeping every kept turn: 1.54 / 1.54 / 1.58 to 1.54 / 1.49 / 1.53 % (Horse 2.24 /
    # 2.18 to 1.76 / 1.73 with seeds 1 / 2; Shark 0.86 / 0.80 to 0.88 / 0.82 with seeds 0 / 2, where the two
    # ended within 0.001); the clips with a kept turn take 1.3-1.6x as long, seed 0's median 83 to 101 s a clip
    flips: int = 4
    flip_least: float = 0.005
    flip_iterations: int = 60
    # how much higher (relative) a turn's rerun may end the first stage and still go on to the last stage's check:
    # the small masks cannot always tell the sides apart. 0.005 against 0 (only a lower loss), 9-clip bench seeds
    # 0-4: 1.496 / 1.481 / 1.540 / 1.481 / 1.677 to 1.496 / 1.481 / 1.540 / 1.481 / 1.510 % joint error (mean
    # 1.535 to 1.502): with seed 4 the Enemy_Flying's forearm turn ends the rerun 0.26 % higher, is kept, and wins
    # at the end (4.14 to 2.63 %); the other turns it lets through (the Fox's, the Tuna's, the Shark's) fail the
    # check and change nothing. 0.01 against 0.005 (with the aperture metric, seeds 0-4): 1.585 / 1.389 / 1.420 /
    # 1.468 / 1.424 to 1.444 / 1.399 / 1.420 / 1.468 / 1.424 % (mean 1.457 to 1.431): with seed 0 the forearm's
    # turn ends the rerun 0.50 % higher and wins at the end (4.26 to 2.99 %); with seed 1 a second turn is kept
    # (2.86 to 2.95 %). The other turns it lets through (the Shark's, the Tuna's) lose at the end and change
    # nothing, and one more clip of 45 runs the later stages twice. 0.025: mean 1.430 (the Fox 2.22 to 2.16 with
    # seed 2), but it lets the timing clip's 2.3 % turn through
    flip_tie: float = 0.01
    # mask-edge pixels kept per frame (a seeded subset) at the reference side; a stage's smaller masks keep fewer
    # in proportion to their side, about as many per working pixel of edge (1,000 at 64 px, where 4,000 made the
    # first stage's coverage assignment its costliest step). Alone, seeds 0 / 1 / 2 on the 9-clip bench: 1.542 /
    # 1.489 / 1.534 to 1.506 / 1.510 / 1.583 % joint error, the median clip 101 to 86 s (seed 0, side by side)
    edge_points: int = 4000
    seed: int = 0

    def edge_points_at(self, side: int) -> int:
        """How many mask-edge pixels a stage whose masks' long side is ``side`` keeps per frame."""
        return max(1, round(self.edge_points * side / REFERENCE))


@dataclass
class Observations:
    """2-D evidence for T frames. ``camera`` at the resolution of ``tracks`` (T, N, 2) pixels, ``valid`` (T, N)
    bool, ``track_weight`` (N,) per-track weight; ``masks`` (T, H, W) bool at any resolution with the camera's
    aspect ratio; ``flow`` (T-1, H', W', 2) forward flow in pixels at its own resolution, or None; ``depth``
    (T, H'', W'') disparity (1 / depth, up to a per-frame scale and shift) at its own resolution, or None;
    ``frames`` (T, H, W, 3) uint8 RGB at the camera's resolution for the colour term, or None; ``track_metric``
    (T, N, 2, 2) each track entry's residual metric (:func:`services.animation.tracks.aperture_metric`), or None
    (the identity)."""

    camera: Camera
    tracks: np.ndarray
    valid: np.ndarray
    track_weight: np.ndarray
    masks: np.ndarray
    flow: np.ndarray | None = None
    depth: np.ndarray | None = None
    frames: np.ndarray | None = None
    track_metric: np.ndarray | None = None


def optimize(joints: np.ndarray, parents: list[int], samples: SurfacePoints, track_points: SurfacePoints,
             obs: Observations, config: Config = Config(), *,
             initial: Sequence[tuple[np.ndarray, np.ndarray]] = (),
             progress: Callable[[float], None] | None = None,
             should_cancel: Callable[[], bool] | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Fit the motion. joints (J, 3) rest positions in the camera's world frame; samples: surface samples for the
    silhouette, in an order whose every prefix spreads over the surface (random, or the farthest-point order of
    :func:`services.geometry.surface_samples.sample_faces_evenly`): stage s uses the first ``samples``;
    track_points: the N tracked surface points.

    The first stage runs from each of ``config.starts`` (see :func:`_root_starts`) and from each motion of
    ``initial`` (quaternions (T, J, 4), root translation (T, 3) in the camera's world frame; frame 0 stays at rest:
    a fit to refine, or the truth in the benchmark), and the rest continue from the one that ended with the lowest
    loss. Returns (quaternions (T, J, 4) xyzw local, root_translation (T, 3), report). ``progress`` gets 0..100.
    Raises :class:`Cancelled`.
    """
    torch.manual_seed(config.seed)
    T, J = obs.tracks.shape[0], len(parents)
    jt = torch.as_tensor(joints, dtype=torch.float32)
    cam = obs.camera
    w = config.weights
    track_scale = REFERENCE / max(cam.width, cam.height)
    tracks = torch.as_tensor(obs.tracks, dtype=torch.float32) * track_scale
    valid = torch.as_tensor(obs.valid)
    tw = torch.as_tensor(obs.track_weight, dtype=torch.float32)
    use_flow = obs.flow is not None and config.weights.flow > 0 and T > 1
    if use_flow:
        flow = torch.as_tensor(obs.flow, dtype=torch.float32).permute(0, 3, 1, 2)  # (T-1, 2, h, w)
        flow_scale = obs.flow.shape[2] / cam.width  # track pixels -> flow pixels
    use_depth = obs.depth is not None and w.depth > 0
    use_colour = obs.frames is not None and w.colour > 0
    if use_depth:
        disparity = torch.as_tensor(obs.depth, dtype=torch.float32).unsqueeze(1)  # (T, 1, h, w)
    view_axis = torch.as_tensor(cam.rotation[2], dtype=torch.float32)  # the camera's, in its world frame
    rest = torch.zeros(T, J, 4)
    rest[..., 3] = 1.0

    def full(q, tr):
        return torch.cat([rest[:1], q / q.norm(dim=-1, keepdim=True)]), torch.cat([torch.zeros(1, 3), tr])

    def image_terms(view: _View, uv_s, uv_t, pairs, per_frame: bool = False) -> dict[str, torch.Tensor]:
        """uv_s (T, N, 2) the samples at the view's resolution, uv_t (T, M, 2) the tracked points in reference
        pixels -> the track and silhouette terms, () or (T,) with ``per_frame``."""
        return {"track": losses.track_term(uv_t, tracks, valid, tw, robust=config.track_scale, per_frame=per_frame,
                                           metric=view.track_metric),
                "outside": outside_term(uv_s, view.target, view.density, per_frame=per_frame) * view.sil_scale,
                "coverage": coverage_term(uv_s, pairs, view.radius, per_frame=per_frame) * view.sil_scale}

    def image_cost(terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """The weighted sum of :func:`image_terms`' terms."""
        return w.track * terms["track"] + w.outside * terms["outside"] + w.coverage * terms["coverage"]

    def prior_terms(qf: torch.Tensor, tf: torch.Tensor) -> dict[str, torch.Tensor]:
        """qf (T, J, 4), tf (T, 3) -> the paper's temporal priors and the root's depth prior."""
        return {"rotation": losses.rotation_smoothness(qf[:, 1:]) + 10.0 * losses.rotation_acceleration(qf[:, 1:]),
                "coherence": losses.coherence(qf, parents),
                "root": losses.translation_smoothness(tf) + losses.rotation_smoothness(qf[:, 0]),
                "root_acceleration": losses.translation_acceleration(tf),
                "root_depth": losses.offset_along(tf, view_axis)}

    def prior_cost(terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """The weighted sum of :func:`prior_terms`' terms."""
        return (w.smooth * terms["rotation"] + w.coherence * terms["coherence"] + w.root * terms["root"]
                + w.root_acceleration * terms["root_acceleration"] + w.root_depth * terms["root_depth"])

    def transitions(fits: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """S fits (quaternions (T, J, 4), translation (T, 3)) -> (S, S, T-1): the priors' cost of frame t of fit
        a followed by frame t+1 of fit b, as a two-frame clip (no acceleration term)."""
        pair_cost = torch.func.vmap(lambda qf, tf: prior_cost(prior_terms(qf, tf)))
        return torch.stack([torch.stack([pair_cost(torch.stack([qa[:-1], qb[1:]], 1),
                                                   torch.stack([ta[:-1], tb[1:]], 1))
                                         for qb, tb in fits]) for qa, ta in fits])

    bar = _Progress(progress, sum(s.iterations for s in config.stages))
    t0 = time.perf_counter()

    def fit_stage(stage: Stage, view: _View, q: torch.Tensor, tr: torch.Tensor, curves: dict[str, list[float]]
                  ) -> float:
        """Runs one stage on the leaves q (T-1, J, 4), tr (T-1, 3) in place; returns its best loss."""
        scam, target = view.camera, view.target
        if use_flow:  # which tracked points the current estimate shows at each frame (fixed for the stage)
            with torch.no_grad():
                R, t, _ = joint_transforms(jt, parents, *full(q, tr))
                uv_v, z_v = scam.project(skin(track_points, R, t))
                uv_o, z_o = scam.project(skin(view.samples, R, t))
                seen = point_visible(uv_v, z_v, uv_o, z_o, cell=1.5 / math.sqrt(view.density),
                                     tol=config.depth_tolerance)
                seen &= signed_distance(uv_v, target.sdf) < -0.5  # on the object in the video too
            flow_visible = seen[:-1]

        pairs = shown = coloured = None

        def loss_fn(refresh: bool):
            nonlocal pairs, shown, coloured
            qf, tf = full(q, tr)
            R, t, _ = joint_transforms(jt, parents, qf, tf)
            uv_s, z_s = scam.project(skin(view.samples, R, t))
            uv_t = cam.project(skin(track_points, R, t))[0] * track_scale
            if refresh or pairs is None:
                pairs = coverage_pairs(uv_s, target, view.radius)
                if use_depth or use_colour:  # samples the estimate shows, inside the video's mask
                    with torch.no_grad():
                        seen = _unhidden(uv_s, z_s, view.density, config.depth_term_tolerance)
                        inner = signed_distance(uv_s, target.sdf)
                        if use_depth:
                            shown = seen & (inner < -1.5)
                        if use_colour:
                            coloured = _coloured(view, seen, inner)
            terms = image_terms(view, uv_s, uv_t, pairs)
            terms.update(prior_terms(qf, tf))
            total = image_cost(terms) + stage.priors * prior_cost(terms)
            if use_flow:
                terms["flow"] = losses.flow_term(uv_t * (flow_scale / track_scale), flow, flow_visible) \
                    * (REFERENCE / max(flow.shape[-2:]))
                total = total + w.flow * terms["flow"]
            if use_colour:
                terms["colour"] = _colour_term(view, uv_s, coloured)
                total = total + w.colour * terms["colour"]
            if use_depth:
                with torch.no_grad():
                    seen = sample_at(disparity, uv_s * (disparity.shape[-1] / scam.width))[:, 0]
                terms["depth"] = losses.depth_term(1.0 / z_s.clamp_min(1e-4), seen, shown)
                total = total + w.depth * terms["depth"]
            return total, terms

        def make_opt():
            opt = torch.optim.AdamW([{"params": [q], "lr": stage.lr},
                                     {"params": [tr], "lr": stage.lr * config.translation_lr_scale}])
            base = [g["lr"] for g in opt.param_groups]
            return opt, base

        opt, base = make_opt()
        best, best_state, since_best, k, decay = math.inf, None, 0, 0, 1.0
        for it in range(stage.iterations):
            if should_cancel is not None and should_cancel():
                raise Cancelled("cancelled")
            f = _lr_factor(k, stage.iterations, config.warmup, config.min_lr / stage.lr) * decay
            for g, b in zip(opt.param_groups, base):
                g["lr"] = b * f
            opt.zero_grad(set_to_none=True)
            total, terms = loss_fn(it % config.coverage_refresh == 0)
            total.backward()
            torch.nn.utils.clip_grad_norm_([q, tr], config.clip)
            value = float(total.detach())
            if value < best:
                best, since_best = value, 0
                best_state = (q.detach().clone(), tr.detach().clone())
            else:
                since_best += 1
            if best_state is not None and (value > config.blowup * best or since_best > config.patience):
                with torch.no_grad():
                    q.copy_(best_state[0])
                    tr.copy_(best_state[1])
                opt, base = make_opt()
                since_best, k, decay = 0, 0, decay * config.reset_lr_decay
            else:
                opt.step()
                with torch.no_grad():
                    q /= q.norm(dim=-1, keepdim=True)
                k += 1
                for name, v in terms.items():
                    curves.setdefault(name, []).append(float(v.detach()))
                curves.setdefault("total", []).append(value)
            bar.advance()
        with torch.no_grad():
            q.copy_(best_state[0])
            tr.copy_(best_state[1])
        return best

    first = config.stages[0]
    views = [_view(jt, parents, rest[:1], samples, obs, stage, target, config, use_colour)
             for stage, target in zip(config.stages, _mask_targets(obs.masks, obs.camera, config))]
    view = views[0]

    def score(view: _View, quats: torch.Tensor, translation: torch.Tensor | None = None, colour: bool = False
              ) -> torch.Tensor:
        """quats (T, J, 4), translation (T, 3) or None (zero) -> (T,) each frame's weighted image terms at
        ``view``, with ``colour`` the colour term too."""
        R, t, _ = joint_transforms(jt, parents, quats, torch.zeros(T, 3) if translation is None else translation)
        uv_s, z_s = view.camera.project(skin(view.samples, R, t))
        uv_t = cam.project(skin(track_points, R, t))[0] * track_scale
        cost = image_cost(image_terms(view, uv_s, uv_t, coverage_pairs(uv_s, view.target, view.radius),
                                      per_frame=True))
        if colour:
            seen = _unhidden(uv_s, z_s, view.density, config.depth_term_tolerance)
            coloured = _coloured(view, seen, signed_distance(uv_s, view.target.sdf))
            cost = cost + w.colour * _colour_term(view, uv_s, coloured, per_frame=True)
        return cost

    pivots = _pivots(parents, samples)
    with torch.no_grad():
        turned = _root_starts(config.starts or ((),), rest, cam.rotation, lambda quats: score(view, quats), pivots)
    starts = [(s, torch.zeros(T, 3)) for s in turned]
    for qi, ti in initial:
        if np.shape(qi) != (T, J, 4) or np.shape(ti) != (T, 3):
            raise ValueError(f"an initial motion must be (T, J, 4) and (T, 3) with T={T}, J={J}; got "
                             f"{np.shape(qi)} and {np.shape(ti)}")
        starts.append((torch.as_tensor(qi, dtype=torch.float32), torch.as_tensor(ti, dtype=torch.float32)))
    bar.grow((len(starts) - 1) * first.iterations + config.flips * config.flip_iterations
             + (config.stitch if len(starts) > 1 else 0))
    runs = []
    for s, s_tr in starts:
        q = s[1:].clone().requires_grad_(True)
        tr = s_tr[1:].clone().requires_grad_(True)
        curves: dict[str, list[float]] = {}
        runs.append((fit_stage(first, view, q, tr, curves), q, tr, curves))
    chosen = min(range(len(runs)), key=lambda i: runs[i][0])
    stitched = None
    if config.stitch and len(runs) > 1:
        with torch.no_grad():
            fits = [full(r[1], r[2]) for r in runs]
            path = _viterbi(torch.stack([score(views[-1], *f, colour=use_colour) for f in fits]) / T,
                            first.priors * transitions(fits) / (T - 1))[1:]
        if len(set(path.tolist())) > 1:
            frames = torch.arange(T - 1)
            q = torch.stack([r[1].detach() for r in runs])[path, frames].requires_grad_(True)
            tr = torch.stack([r[2].detach() for r in runs])[path, frames].requires_grad_(True)
            curves = {}
            loss = fit_stage(replace(first, iterations=config.stitch), view, q, tr, curves)
            stitched = {"best_loss": loss, "frames_from_start": [0] + path.tolist()}
            if loss < runs[chosen][0]:
                runs.append((loss, q, tr, curves))
                chosen = len(runs) - 1
        else:
            bar.advance(config.stitch)
    best, q, tr, curves = runs[chosen]

    def settled(q: torch.Tensor, tr: torch.Tensor) -> float:
        """The last stage's image terms (colour included) and priors of leaves q (T-1, J, 4), tr (T-1, 3), as
        they are: the first stage's small masks can prefer a turn that the large ones do not."""
        qf, tf = full(q, tr)
        return float(score(views[-1], qf, tf, colour=use_colour).mean()
                     + config.stages[-1].priors * prior_cost(prior_terms(qf, tf)))

    flipped, unturned = [], (best, q, tr, curves)
    settled_now = None  # settled(q, tr) of the current fit, once a try needs it
    with torch.no_grad():
        candidates = _mirror_candidates(jt, parents, *full(q, tr), cam.centre, config.flips, config.flip_least,
                                        skip=pivots)
    for joint in candidates:
        with torch.no_grad():
            turned = _mirrored(jt, parents, *full(q, tr), joint, cam.centre)
        q2 = turned[1:].clone().requires_grad_(True)
        tr2 = tr.detach().clone().requires_grad_(True)
        curves2: dict[str, list[float]] = {}
        loss = fit_stage(replace(first, iterations=config.flip_iterations), view, q2, tr2, curves2)
        entry = {"joint": joint, "best_loss": loss, "loss_before": best, "kept": False}
        if loss < best * (1.0 + config.flip_tie):
            with torch.no_grad():
                if settled_now is None:
                    settled_now = settled(q, tr)
                entry.update(settled=settled(q2, tr2), settled_before=settled_now)
            entry["kept"] = entry["settled"] < entry["settled_before"]
        flipped.append(entry)
        if entry["kept"]:
            best, q, tr, curves, settled_now = loss, q2, tr2, curves2, entry["settled"]
    bar.advance((config.flips - len(candidates)) * config.flip_iterations)
    # a kept turn is decided by the finished fits: the unturned one goes on through the later stages as well
    fits = [(best, q, tr, curves)]
    any_kept = any(e["kept"] for e in flipped)
    if any_kept and len(config.stages) > 1:
        fits.append(unturned)
        bar.grow(sum(s.iterations for s in config.stages[1:]))
    later = [[fit_stage(stage, view, *fit[1:]) for stage, view in zip(config.stages[1:], views[1:])]
             for fit in fits]
    pick = min(range(len(fits)), key=lambda i: later[i][-1]) if len(fits) > 1 else 0
    best, q, tr, curves = fits[pick]
    stages_report = [{"mask_side": first.mask_side, "samples": view.samples.count,
                      "iterations": first.iterations, "best_loss": best,
                      "start_losses": [r[0] for r in runs[:len(starts)]],
                      "start": chosen if chosen < len(starts) else "stitched",
                      "initial_starts": len(initial),  # how many of start_losses, at its end, are theirs
                      "stitched": stitched, "flipped": flipped,
                      # the final losses with the kept turns and without them, where they were kept
                      "turned_final": [later[0][-1], later[1][-1]] if len(fits) > 1 else None,
                      "turns_kept": any_kept and pick == 0}]
    for stage, view, loss in zip(config.stages[1:], views[1:], later[pick]):
        stages_report.append({"mask_side": stage.mask_side, "samples": view.samples.count,
                              "iterations": stage.iterations, "best_loss": loss})
    with torch.no_grad():
        qf, tf = full(q, tr)
    report = {"seconds": time.perf_counter() - t0, "iterations": bar.total, "stages": stages_report,
              "curves": curves}
    return qf.numpy(), tf.numpy(), report


class _Progress:
    """A percentage over a count of iterations that can grow as the fit goes: after a growth the rest of the bar
    spreads over what is left, so the percentage never goes back. ``callback`` (or None) gets 0..100."""

    def __init__(self, callback: Callable[[float], None] | None, total: int):
        self.callback, self.total, self.done = callback, total, 0
        self.shown = 0.0
        self.base = (0.0, 0)  # the percentage shown and the iterations done at the last growth

    def grow(self, iterations: int) -> None:
        self.total += iterations
        self.base = (self.shown, self.done)

    def advance(self, iterations: int = 1) -> None:
        self.done += iterations
        shown, done = self.base
        self.shown = min(100.0, shown + (100.0 - shown) * (self.done - done) / max(self.total - done, 1))
        if self.callback is not None:
            self.callback(self.shown)


@dataclass
class _View:
    """One stage's view of the evidence: the camera at the masks' ``target`` resolution, the ``samples`` it uses,
    their density on the rest pose (per square pixel), the coverage radius, and pixels to reference pixels; with
    video frames, their chromaticity ``colour`` (T, 3, h, w) at the masks' resolution, and ``sample_colour``
    (N, 3) the samples' own, read off frame 0 where the rest pose shows them (``colour_known`` (N,) bool);
    ``track_metric`` (T, N, 2, 2) the tracks' residual metric at a stage with ``aperture``, or None."""

    camera: Camera
    target: MaskTarget
    samples: SurfacePoints
    density: float
    radius: float
    sil_scale: float
    colour: torch.Tensor | None = None
    sample_colour: torch.Tensor | None = None
    colour_known: torch.Tensor | None = None
    track_metric: torch.Tensor | None = None


def _view(jt: torch.Tensor, parents: list[int], rest: torch.Tensor, samples: SurfacePoints, obs: Observations,
          stage: Stage, target: MaskTarget, config: Config, colour: bool) -> _View:
    """rest (1, J, 4) identity quaternions: frame 0's projection measures the samples' density (and, with
    ``colour``, shows which samples frame 0's colours belong to: those no other sample hides by more than the
    config's ``depth_term_tolerance``); ``target`` the stage's masks."""
    tol = config.depth_term_tolerance
    scam = obs.camera.resized(*target.size)
    sub = SurfacePoints(samples.rest[: stage.samples], samples.joint[: stage.samples],
                        samples.weight[: stage.samples])
    with torch.no_grad():
        R0, t0, _ = joint_transforms(jt, parents, rest, torch.zeros(1, 3))
        uv0, z0 = scam.project(skin(sub, R0, t0))
        density = sample_density(uv0[0], target)
    view = _View(scam, target, sub, density, max(0.5, 0.75 / math.sqrt(density)), REFERENCE / max(target.size))
    if stage.aperture and obs.track_metric is not None:
        view.track_metric = torch.as_tensor(obs.track_metric, dtype=torch.float32)
    if colour:
        small = np.stack([cv2.resize(f, target.size, interpolation=cv2.INTER_AREA) for f in obs.frames])
        view.colour = losses.chromaticity(torch.as_tensor(small, dtype=torch.float32).permute(0, 3, 1, 2) / 255.0)
        with torch.no_grad():
            view.sample_colour = sample_at(view.colour[:1], uv0)[0].T
            view.colour_known = (_unhidden(uv0, z0, density, tol) & (signed_distance(uv0, target.sdf[:1]) < -1.0))[0]
    return view


def _coloured(view: _View, seen: torch.Tensor, inner: torch.Tensor) -> torch.Tensor:
    """seen (T, N) the samples no other hides, inner (T, N) their signed distance to the video's mask in pixels ->
    (T, N) bool: the samples whose colour the colour term compares, those seen inside the mask whose own colour
    frame 0 shows."""
    return seen & (inner < -1.0) & view.colour_known


def _colour_term(view: _View, uv: torch.Tensor, coloured: torch.Tensor, per_frame: bool = False) -> torch.Tensor:
    """uv (T, N, 2) the view's samples in its pixels, coloured (T, N) bool -> () or, ``per_frame``, (T,):
    :func:`losses.colour_term` of the video's chromaticity under them against their own."""
    return losses.colour_term(sample_at(view.colour, uv).transpose(1, 2), view.sample_colour, coloured,
                              per_frame=per_frame)


def _unhidden(uv: torch.Tensor, z: torch.Tensor, density: float, tol: float) -> torch.Tensor:
    """uv (T, N, 2) pixels, z (T, N) depths of surface samples with ``density`` per square pixel -> (T, N) bool:
    the samples that no other sample hides by more than ``tol`` (:func:`point_visible` on their own z-buffer)."""
    return point_visible(uv, z, uv, z, cell=1.5 / math.sqrt(density), tol=tol)


def _pivots(parents: list[int], samples: SurfacePoints, share: tuple[float, float] = (0.9, 0.99)) -> list[int]:
    """The joints the turned starts turn about: the root, and each child of the root whose subtree carries a part
    of the samples' skin weight in the range ``share``: the body of a rig whose root sits at the feet, with the
    body, the IK targets and the planted feet as its children (the benchmark's Character falls backwards by its
    Body joint while its root stays still, so turning the root lifts the feet too; its Body carries 98 %, the Fox's
    and the Horse's 96 %). A child that carries all the weight turns the mesh as the root does, up to a
    translation the fit finds; one that carries less (the tube's, the fishes' and the Crab's, 56 to 68 %) is a
    part of the body that the turn would tear off the rest."""
    top = list(range(len(parents)))  # each joint's ancestor among the root's children (the root: itself)
    for j, p in enumerate(parents):
        if p > 0:
            top[j] = top[p]
    load = torch.zeros(len(parents)).index_add_(0, samples.joint.reshape(-1), samples.weight.reshape(-1))
    carried = torch.zeros(len(parents)).index_add_(0, torch.as_tensor(top), load) / load.sum().clamp_min(1e-12)
    return [0] + [j for j, p in enumerate(parents) if p == 0 and share[0] <= carried[j] < share[1]]


def _root_starts(angle_sets: tuple[tuple[float, ...], ...], rest: torch.Tensor, rotation: np.ndarray,
                 score: Callable[[torch.Tensor], torch.Tensor], pivots: Sequence[int] = (0,)) -> list[torch.Tensor]:
    """Starts for the fit, one per set of ``angle_sets`` (duplicates dropped): for every frame, the rest pose
    turned about one of the ``pivots`` (joint indices, the root first; see :func:`_pivots`) by the candidate of
    the set that ``score`` rates best on that frame. A set's candidates: no turn, and each of +-its angles in
    degrees about the camera's horizontal and vertical axes (rows 0 and 1 of the world-to-camera ``rotation``
    (3, 3)) at each pivot, the turns out of the image plane that the silhouette alone cannot start (its gradient
    vanishes at the rest pose). Each distinct turn is scored once; a set with no angles is the rest pose, unscored.

    rest (T, J, 4) identity quaternions; score maps poses (T, J, 4) to per-frame costs (T,). Returns a list of
    (T, J, 4); frame 0 stays at rest.
    """
    costs: dict[tuple[int, int, float], torch.Tensor] = {}  # (pivot, axis, signed degrees) -> (T,)

    def turn(axis: int, degrees: float) -> torch.Tensor:
        # a local rotation at rest: the pivot's parent frame has the world's axes
        return torch.as_tensor(Rotation.from_rotvec(math.radians(degrees) * rotation[axis]).as_quat(),
                               dtype=torch.float32)

    def turned(key: tuple[int, int, float], quats: torch.Tensor) -> torch.Tensor:
        if key[2] != 0.0:
            quats[:, key[0]] = turn(*key[1:])
        return quats

    def cost(key: tuple[int, int, float]) -> torch.Tensor:
        if key not in costs:
            costs[key] = score(turned(key, rest.clone()))
        return costs[key]

    starts: list[torch.Tensor] = []
    for angles in angle_sets:
        out = rest.clone()
        if angles:
            keys = [(0, 0, 0.0)] + [(j, axis, sign * a) for j in pivots for axis in (0, 1) for a in angles
                                    for sign in (1.0, -1.0)]
            pick = torch.stack([cost(k) for k in keys]).argmin(0)
            pick[0] = 0
            for i, key in enumerate(keys[1:], start=1):
                out[pick == i] = turned(key, rest[pick == i].clone())
        if not any(torch.equal(out, other) for other in starts):
            starts.append(out)
    return starts


def _mirror_turn(X: torch.Tensor, parents: list[int], joint: int, centre: np.ndarray) -> torch.Tensor:
    """X (T, J, 3) posed joints, ``joint`` a non-root joint with children, centre (3,) the camera centre -> (T, 4)
    xyzw: the turn about ``joint``, in the world, that takes its children's mean to the other point of its camera
    ray at the same distance from the joint (a bone's depth ambiguity in one view: the point mirrored along its ray
    about the joint). A bone along its ray has no such turn's axis, and gets none."""
    kids = [c for c, p in enumerate(parents) if p == joint]
    child, at = X[:, kids].mean(1), X[:, joint]
    ray = child - torch.as_tensor(centre, dtype=child.dtype)
    ray = ray / ray.norm(dim=-1, keepdim=True)
    d = child - at
    d2 = d - 2.0 * (d * ray).sum(-1, keepdim=True) * ray
    a, b = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9), d2 / d2.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    Q = torch.cat([torch.linalg.cross(a, b), 1.0 + (a * b).sum(-1, keepdim=True)], -1)
    return torch.where(Q[:, 3:] > 1e-6, Q / Q.norm(dim=-1, keepdim=True), torch.tensor([0.0, 0.0, 0.0, 1.0]))


def _mirrored(jt: torch.Tensor, parents: list[int], quats: torch.Tensor, translation: torch.Tensor, joint: int,
              centre: np.ndarray) -> torch.Tensor:
    """quats (T, J, 4) xyzw local, translation (T, 3), ``joint`` a non-root joint with children, centre (3,) the
    camera centre -> (T, J, 4): ``joint``'s local rotation turned by :func:`_mirror_turn` at every frame."""
    R, _, X = joint_transforms(jt, parents, quats, translation)
    Q = _mirror_turn(X, parents, joint, centre)
    # the world turn in the parent's frame: its axis rotated by the inverse of the parent's world rotation
    axis = (R[:, parents[joint]].transpose(-1, -2) @ Q[:, :3, None])[..., 0]
    out = quats.clone()
    out[:, joint] = losses.quat_mul(torch.cat([axis, Q[:, 3:]], -1), quats[:, joint])
    return out


def _mirror_candidates(jt: torch.Tensor, parents: list[int], quats: torch.Tensor, translation: torch.Tensor,
                       centre: np.ndarray, count: int, least: float, skip: Sequence[int] = ()) -> list[int]:
    """quats (T, J, 4) xyzw local, translation (T, 3), centre (3,) the camera centre -> the ``count`` joints
    whose :func:`_mirror_turn` moves their children furthest (mean over frames), of those it moves by at least
    ``least``; the joints in ``skip`` (the turned starts' pivots, whose other side those starts try) are not
    tried."""
    _, _, X = joint_transforms(jt, parents, quats, translation)
    moved = {}
    for j in range(1, len(parents)):
        if j in parents and j not in skip:
            offsets = X[:, [c for c, p in enumerate(parents) if p == j]] - X[:, j:j + 1]  # (T, K, 3)
            turned = offsets @ quat_to_matrix(_mirror_turn(X, parents, j, centre)).transpose(-1, -2)
            moved[j] = float((turned - offsets).norm(dim=-1).mean())
    ranked = sorted((j for j in moved if moved[j] >= least), key=lambda j: -moved[j])
    return ranked[:count]


def _viterbi(unary: torch.Tensor, pair: torch.Tensor) -> torch.Tensor:
    """The sequence of states of least total cost. unary (S, T) the cost of state s at frame t; pair (S, S, T-1)
    the cost of state a at frame t followed by state b at frame t+1. Returns (T,) long, the state of each frame."""
    total, back = unary[:, 0], []
    for t in range(1, unary.shape[1]):
        total, arg = (total[:, None] + pair[:, :, t - 1]).min(0)
        total = total + unary[:, t]
        back.append(arg)
    path = [int(total.argmin())]
    for arg in reversed(back):
        path.append(int(arg[path[-1]]))
    return torch.as_tensor(path[::-1])


def _mask_targets(masks: np.ndarray, cam: Camera, config: Config) -> list[MaskTarget]:
    """masks (T, H0, W0) bool -> each stage's masks, their longer side its ``mask_side``."""
    sizes = []
    for stage in config.stages:
        scale = stage.mask_side / max(cam.width, cam.height)
        sizes.append((max(1, round(cam.width * scale)), max(1, round(cam.height * scale)),
                      config.edge_points_at(stage.mask_side)))
    return MaskTarget.at_sizes(masks, sizes)


def _lr_factor(k: int, n: int, warmup: int, floor: float) -> float:
    """Linear warm-up from ``floor`` to 1 over ``warmup`` steps, then linear decay to ``floor`` at step n."""
    if k < warmup:
        return floor + (1.0 - floor) * k / max(warmup, 1)
    return max(floor, 1.0 - (1.0 - floor) * (k - warmup) / max(n - warmup, 1))
