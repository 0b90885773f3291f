"""The in-process commands a user runs without a server: rig, convert, inspect."""
import json
import subprocess
import sys

from services.assets.gltf_reader import read_skinned
from services.assets.gltf_validator import validate_glb

from tests.conftest import REPO


def cli(*args, check=True):
    return subprocess.run([sys.executable, "-m", "api.cli", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, check=check)


def test_rig_writes_a_valid_rigged_glb(tmp_path):
    out = tmp_path / "fish.glb"
    cli("rig", REPO / "examples" / "fish" / "fish.glb", "-o", out)
    report = validate_glb(out)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0
    asset = read_skinned(out, load_clips=False)
    assert asset.rig.num_joints >= 2 and asset.rig.weights.shape[0] == len(asset.mesh.vertices)


def test_convert_obj_and_rignet_txt_keeps_the_texture(tmp_path, fixtures_dir):
    out = tmp_path / "fish.glb"
    cli("convert", fixtures_dir / "fish" / "mesh.obj", out, "--rig", fixtures_dir / "fish" / "rig.txt")
    report = validate_glb(out)
    assert report["issues"]["numErrors"] == 0
    assert any(r.get("image") for r in report["info"]["resources"])
    rig = read_skinned(out, load_clips=False).rig
    txt = tmp_path / "back.txt"
    cli("convert", out, txt)
    assert sum(line.startswith("joints ") for line in txt.read_text().splitlines()) == rig.num_joints


def test_convert_refuses_a_mesh_without_rig(tmp_path):
    r = cli("convert", REPO / "examples" / "fish" / "fish.glb", tmp_path / "x.glb", check=False)
    assert r.returncode == 2 and "glb_no_skin" in r.stderr


def test_inspect_reports_joints_and_clips(fixtures_dir):
    glb = next((fixtures_dir / "quaternius").glob("*.glb"))
    report = json.loads(cli("inspect", glb).stdout)
    assert report["joints"] > 0 and "problems" in report


def test_eval_animation_scores_a_folder(tmp_path, fixtures_dir):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "Clownfish.glb").write_bytes((fixtures_dir / "quaternius" / "Clownfish.glb").read_bytes())
    out = tmp_path / "anim.json"
    cli("eval", "animation", "--data", tmp_path / "data", "--json", out, "--seconds", "1")
    result = json.loads(out.read_text())
    assert result["summary"]["count"] == 1 and set(result["summary"]) >= {"iou", "joint_error_pct", "jitter_ratio",
                                                                          "seconds_per_clip"}
    assert result["summary"]["iou"] > 0.8


def test_animate_with_a_depth_model_writes_the_glb_preview_and_report(tmp_path):
    rigged, out = tmp_path / "rigged.glb", tmp_path / "animated.glb"
    cli("rig", REPO / "examples" / "fish" / "fish.glb", "-o", rigged, "--skeleton", "geometric", "--skin", "geometric")
    depth = REPO / "tests" / "fixtures" / "depth" / "brightness.onnx"
    cli("animate", rigged, REPO / "examples" / "fish" / "input.mp4", "-o", out, "--fps", "5", "--max-seconds", "1",
        "--depth-model", depth)
    assert validate_glb(out)["info"]["animationCount"] == 1
    assert read_skinned(out, load_clips=False).extras == {"puppeteer3d": {"skeleton": {"method": "geometric"},
                                                                          "skin": {"method": "geometric"}}}
    report = json.loads(out.with_suffix(".report.json").read_text())
    assert report["frames"] == 5 and "depth" in report["loss_curves"] and report["timings"]["depth"] > 0
    assert out.with_suffix(".preview.mp4").stat().st_size > 0
    bad = cli("animate", rigged, REPO / "examples" / "fish" / "input.mp4", "-o", tmp_path / "x.glb",
              "--depth-model", tmp_path / "missing.onnx", check=False)
    assert bad.returncode != 0 and "missing.onnx: not a loadable ONNX model" in bad.stderr
    assert not (tmp_path / "x.glb").exists()
