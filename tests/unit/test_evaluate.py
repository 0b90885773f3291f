"""The eval driver: GT discovery, scoring with failures counted, table, JSON and saved predictions."""
import json

import numpy as np
import pytest
import trimesh

from services.assets.rignet import read_rignet, write_rignet
from services.data.procedural import generate_creature
from services.eval.evaluate import Asset, evaluate, find_sources, format_table, main
from services.eval.frame import eval_frame
from services.eval.skin_metrics import filter_prediction
from services.rig.rig import Rig


@pytest.fixture(scope="module")
def assets():
    out = []
    for seed, plan in ((1, "biped"), (2, "fish"), (3, "quadruped")):
        mesh, rig = generate_creature(seed, plan)
        out.append(Asset(f"{plan}{seed}", mesh, rig))
    return out


def _gt_of(assets):
    by_vertices = {len(a.mesh.vertices): a.rig for a in assets}
    return lambda mesh: by_vertices[len(mesh.vertices)]


def bbox_diagonal(mesh):
    """A two-joint skeleton across the bounding box (a deterministic stand-in predictor for the CLI test)."""
    lo, hi = mesh.bounds
    return Rig([lo * 0.75 + hi * 0.25, lo * 0.25 + hi * 0.75], [-1, 0], ["a", "b"])


def test_perfect_skeletons_score_zero(assets):
    result = evaluate("skeleton", assets, _gt_of(assets))
    s = result["summary"]
    assert s["count"] == 3 and s["failed"] == 0
    assert [s[k] for k in ("cd_j2j", "cd_j2b", "cd_b2b")] == pytest.approx([0, 0, 0], abs=1e-12)
    assert s["joint_count_error"] == 0.0
    assert all(r["status"] == "ok" and r["time_s"] >= 0 for r in result["assets"])


def test_a_known_shift_gives_the_known_distance(assets):
    # 0.001 frame units along x: below half the merge tolerance, so every joint's nearest neighbour is its twin
    shift = 0.001
    gt = _gt_of(assets)

    def shifted(mesh):
        rig = gt(mesh)
        frame = eval_frame(mesh)[0]
        return Rig(rig.joints + [shift / frame.scale, 0, 0], rig.parents, rig.names)

    s = evaluate("skeleton", assets, shifted)["summary"]
    assert s["cd_j2j"] == pytest.approx(100 * shift, rel=1e-4)
    assert 0 < s["cd_b2b"] <= s["cd_j2j"] + 1e-9


def test_failed_generations_are_counted_and_listed_not_dropped(assets):
    gt = _gt_of(assets)

    def flaky(mesh):
        rig = gt(mesh)
        if rig is assets[0].rig:
            raise RuntimeError("bad token count")
        if rig is assets[1].rig:
            return None
        return rig

    result = evaluate("skeleton", assets, flaky)
    s = result["summary"]
    assert s["count"] == 3 and s["failed"] == 2
    assert s["cd_j2j"] == pytest.approx(0, abs=1e-12)  # the mean is over the one scored asset, reported next to the failure count
    statuses = [(r["name"], r["status"]) for r in result["assets"]]
    assert statuses == [("biped1", "failed"), ("fish2", "failed"), ("quadruped3", "ok")]
    assert "bad token count" in result["assets"][0]["error"]
    table = format_table(result["assets"], s, ("cd_j2j", "cd_j2b", "cd_b2b"))
    assert table.count("FAILED") == 2 and "3 assets, 2 failed" in table


def test_skin_scores_gt_weights_perfectly_and_root_only_weights_worse(assets):
    # GT weights keep small influences that the evaluator's filter drops from any prediction (recall < 100 even
    # for the GT itself, as for real rigs); a GT already through the filter is recovered exactly
    clean = [Asset(a.name, a.mesh, Rig(a.rig.joints, a.rig.parents, a.rig.names,
                                       filter_prediction(a.rig.weights).astype(np.float32))) for a in assets]
    by_vertices = {len(a.mesh.vertices): a.rig.weights for a in clean}
    perfect = evaluate("skin", clean, lambda mesh, rig: by_vertices[len(mesh.vertices)])["summary"]
    assert perfect["precision"] == pytest.approx(100) and perfect["recall"] == pytest.approx(100)
    assert perfect["l1"] == pytest.approx(0, abs=1e-5) and perfect["deform_error"] == pytest.approx(0, abs=1e-5)
    gt_weights = {len(a.mesh.vertices): a.rig.weights for a in assets}
    raw = evaluate("skin", assets, lambda mesh, rig: gt_weights[len(mesh.vertices)])["summary"]
    assert raw["precision"] == pytest.approx(100) and 70 < raw["recall"] < 100
    root_only = lambda mesh, rig: np.eye(rig.num_joints)[np.zeros(len(mesh.vertices), int)]
    bad = evaluate("skin", assets, root_only)["summary"]
    assert bad["precision"] < 100 and bad["recall"] < 50 and bad["l1"] > 0.5 and bad["deform_error"] > 0
    wrong_shape = evaluate("skin", assets, lambda mesh, rig: np.ones((3, 3)))["summary"]
    assert wrong_shape["failed"] == 3 and wrong_shape["precision"] is None


def test_find_sources_pairs_meshes_with_their_rig_files(tmp_path):
    for rel in ("a/X.obj", "a/X_rig.txt", "b/Y_ori.obj", "b/Y_ori_rig.txt", "c/mesh.obj", "c/rig.txt",
                "d/Z.obj", "d/Z.txt", "e/W.glb", "f/lonely.obj", "f/notes.txt"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("")
    found = {s.name: (s.mesh.name, s.rig.name if s.rig else None) for s in find_sources(tmp_path)}
    assert found == {
        "a/X": ("X.obj", "X_rig.txt"), "b/Y_ori": ("Y_ori.obj", "Y_ori_rig.txt"), "c/mesh": ("mesh.obj", "rig.txt"),
        "d/Z": ("Z.obj", "Z.txt"), "e/W": ("W.glb", None),
    }


def test_cli_writes_json_table_and_rescorable_predictions(tmp_path, capsys):
    mesh, rig = generate_creature(4, "serpent")
    data = tmp_path / "data"
    data.mkdir()
    mesh.export(data / "snake.obj")
    write_rignet(rig, data / "snake_rig.txt")
    out, preds = tmp_path / "eval.json", tmp_path / "preds"
    rc = main(["skeleton", "--data", str(data), "--model", "tests.unit.test_evaluate:bbox_diagonal", "--json", str(out),
               "--save-predictions", str(preds)])
    assert rc == 0
    result = json.loads(out.read_text())
    assert set(result["summary"]) >= {"cd_j2j", "cd_j2b", "cd_b2b", "failed", "count"}
    assert result["summary"]["count"] == 1 and result["summary"]["cd_j2j"] > 1.0
    assert "snake" in capsys.readouterr().out
    saved = read_rignet(preds / "snake_rig.txt")
    assert np.allclose(saved.joints, bbox_diagonal(trimesh.load(data / "snake.obj")).joints, atol=1e-5)


def test_ground_truth_without_bones_is_reported_unscorable_not_failed(assets):
    mesh = assets[0].mesh
    centre = mesh.bounds.mean(axis=0)
    degenerate = Rig([centre, centre + 1e-6], [-1, 0], ["a", "b"])  # merges into one joint: no bone left
    result = evaluate("skeleton", [Asset("prop", mesh, degenerate), assets[0]], bbox_diagonal)
    s = result["summary"]
    assert s["count"] == 2 and s["failed"] == 0 and s["unscorable"] == 1
    assert [r["status"] for r in result["assets"]] == ["unscorable", "ok"]
    assert s["cd_j2j"] == result["assets"][1]["cd_j2j"]
