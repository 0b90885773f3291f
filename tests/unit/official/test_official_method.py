"""Official weights dropped into ``{models_dir}/official/`` are picked up by ``skeleton: official`` /
``skin: official`` (job options, `puppeteer3d rig`) through the same loaders; without them the method is refused
with a message that names the file to install."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from services.assets.mesh_io import load_mesh
from services.pipeline import methods
from services.pipeline.rigging import make_skeleton
from services.settings import Settings

FIX = Path(__file__).resolve().parents[2] / "fixtures" / "puppeteer_compat" / "tiny"
FISH = Path(__file__).resolve().parents[3] / "examples" / "fish" / "fish.glb"


@pytest.fixture
def settings(tmp_path):
    return Settings(models_dir=tmp_path / "models")


def install(settings: Settings, fixture: str, published_name: str) -> None:
    folder = Path(settings.models_dir) / "official"
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy(FIX / fixture, folder / published_name)
    methods._listings.clear()  # as after LISTING_TTL_S


def test_official_is_refused_until_the_file_is_installed(settings):
    with pytest.raises(methods.MethodUnavailable, match="puppeteer_skeleton"):
        methods.resolve("skeleton", "official", settings)
    install(settings, "tiny_skeleton.pth", "puppeteer_skeleton_w_diverse_pose.pth")
    assert methods.resolve("skeleton", "official", settings) == "official"
    assert methods.resolve("skeleton", "auto", settings) == "geometric"  # auto stays ours


def test_a_dropped_in_skeleton_checkpoint_rigs_a_mesh(settings):
    install(settings, "tiny_skeleton.pth", "puppeteer_skeleton_w_diverse_pose.pth")
    mesh = load_mesh(FISH)
    rig, chosen = make_skeleton(mesh, "official", settings=settings)  # constrained decoding: cannot fail
    assert rig.meta["skeleton_method"] == "official" and rig.num_joints >= 2
    assert chosen.checkpoint_name == "puppeteer_skeleton_w_diverse_pose.pth"
    # back in the mesh frame: inside the cube the official frame maps to (centre +- half the longest side)
    centre, half = mesh.bounds.mean(axis=0), (mesh.bounds[1] - mesh.bounds[0]).max() / 2
    assert np.all(np.abs(rig.joints - centre) <= half * 1.01)


def test_a_dropped_in_skin_checkpoint_weights_a_rig(settings):
    from services.pipeline.rigging import make_weights
    from services.skeleton.geometric import geometric_skeleton

    install(settings, "tiny_skin_depth1.pth", "puppeteer_skin_w_diverse_pose_depth1.pth")
    mesh = load_mesh(FISH)
    rig = geometric_skeleton(mesh, max_joints=12)
    weights, chosen = make_weights(mesh, rig, "official", settings=settings)
    assert (chosen.method, chosen.checkpoint_name) == ("official", "puppeteer_skin_w_diverse_pose_depth1.pth")
    assert weights.shape == (len(mesh.vertices), rig.num_joints) and np.all(weights >= 0)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
