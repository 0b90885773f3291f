"""eval --plots: per-asset bars and skeleton overlays are real, readable PNGs; failures are marked, not dropped."""
import json

import numpy as np
import pytest
from PIL import Image

from services.assets.rignet import write_rignet
from services.data.procedural import generate_creature
from services.eval.evaluate import Asset, evaluate, main
from services.eval.plots import plot_per_asset, plot_skeleton_overlays, worst_overlays
from services.rig.rig import Rig

RED = np.array([214, 39, 40])  # services.eval.plots.FAILED_COLOR / PRED_COLOR


@pytest.fixture(scope="module")
def assets():
    return [Asset(f"{plan}{seed}", *generate_creature(seed, plan)) for seed, plan in ((1, "biped"), (4, "serpent"))]


def bbox_diagonal(mesh):
    """A two-joint skeleton across the bounding box (the CLI test's predictor)."""
    lo, hi = mesh.bounds
    return Rig([lo * 0.75 + hi * 0.25, lo * 0.25 + hi * 0.75], [-1, 0], ["a", "b"])


def _pixels(path, width, heights):
    """The decoded RGB array of a PNG whose size is width x (heights[0]..heights[1]), checked not blank."""
    with Image.open(path) as im:
        assert im.format == "PNG"
        rgb = np.asarray(im.convert("RGB"), dtype=np.float64)
    h, w = rgb.shape[:2]
    assert w == width and heights[0] <= h <= heights[1], (w, h)
    assert rgb.std() > 20  # not one flat colour
    assert (rgb.min(axis=2) < 200).mean() > 0.01  # and more than a few dark pixels on the white page
    return rgb


def _has_red(rgb):
    return bool((np.abs(rgb - RED).max(axis=2) < 25).sum() > 20)


def test_cli_plots_write_bars_and_overlays(assets, tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for a in assets[1:]:  # the serpent: one asset keeps the CLI run short
        a.mesh.export(data / f"{a.name}.obj")
        write_rignet(a.rig, data / f"{a.name}_rig.txt")
    out, plots = tmp_path / "eval.json", tmp_path / "plots"
    rc = main(["skeleton", "--data", str(data), "--model", "tests.unit.test_eval_plots:bbox_diagonal",
               "--json", str(out), "--plots", str(plots)])
    assert rc == 0
    result = json.loads(out.read_text())  # the overlay arrays stay out of the JSON
    assert all("overlay" not in r for r in result["assets"]) and result["summary"]["failed"] == 0
    assert sorted(p.name for p in plots.iterdir()) == ["skeleton_cd_j2j.png", "skeleton_worst_overlays.png"]
    bars = _pixels(plots / "skeleton_cd_j2j.png", 800, (300, 600))
    assert not _has_red(bars)  # no failure, so no red FAILED tag
    overlays = _pixels(plots / "skeleton_worst_overlays.png", 960, (320, 320 + 120))  # one asset, one row
    assert _has_red(overlays)  # the predicted bones


def test_skin_plots_mark_failed_generations(assets, tmp_path):
    def first_fails(mesh, rig):
        if mesh is assets[0].mesh:
            raise RuntimeError("no weights")
        return np.eye(rig.num_joints)[np.zeros(len(mesh.vertices), int)]

    result = evaluate("skin", assets, first_fails, plots=tmp_path)
    assert result["summary"]["failed"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["skin_l1.png", "skin_precision_recall.png"]
    for name in ("skin_l1.png", "skin_precision_recall.png"):
        assert _has_red(_pixels(tmp_path / name, 800, (300, 600)))  # the failed asset's tag


def _overlay(name, cd, status="ok"):
    joints = np.array([[0.0, -0.3, 0.0], [0.0, 0.0, 0.0], [0.2, 0.3, 0.1]])
    o = {"name": name, "status": status, "cd_j2j": cd if status == "ok" else None, "gt_joints": joints,
         "gt_parents": np.array([-1, 0, 1]), "points": np.random.default_rng(0).uniform(-0.4, 0.4, (500, 3))}
    if status == "ok":
        o.update(pred_joints=joints + 0.05, pred_bones=np.array([[0, 1], [1, 2]]))
    return o


def test_overlays_draw_the_worst_k_scored_assets(tmp_path):
    overlays = [_overlay("a", 1.0), _overlay("b", 5.0), _overlay("c", 3.0), _overlay("d", None, "failed")]
    assert [o["name"] for o in worst_overlays(overlays, 2)] == ["b", "c"]
    assert [o["name"] for o in worst_overlays(overlays, 10)] == ["b", "c", "a"]  # the failed one is not drawn
    # one row per drawn asset
    two = _pixels(plot_skeleton_overlays(overlays, tmp_path / "two.png", worst_k=2), 960, (2 * 320, 2 * 320 + 120))
    assert _has_red(two)
    with Image.open(plot_skeleton_overlays([_overlay("d", None, "failed")], tmp_path / "none.png")) as im:
        assert im.size[0] == 960  # nothing scored: still a PNG that says so


def test_bars_grow_with_the_asset_count(tmp_path):
    records = [{"name": f"asset{i}", "status": "ok", "cd_j2j": float(i + 1)} for i in range(30)]
    result = {"summary": {"cd_j2j": 15.5, "count": 30, "failed": 0}, "assets": records}
    _pixels(plot_per_asset(result, "cd_j2j", tmp_path / "many.png"), 800, (700, 1200))
