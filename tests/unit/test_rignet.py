"""RigNet text rigs and Articulation-XL npz records: round trips, policies, and every malformed input."""
from __future__ import annotations

import numpy as np
import pytest

from services.assets import articulation_npz as npz
from services.assets.errors import AssetError
from services.assets.mesh_io import load_mesh
from services.assets.rignet import format_rignet, parse_rignet, read_rignet, rignet_names, write_rignet
from services.rig.rig import Rig

SMALL = """joints root 0 0 0
joints a 1 0 0
joints b 0 1 0
root root
hier root a
hier root b
skin 0 root 1
skin 1 a 2 b 2
skin 2 b 0.5
"""


def assert_same_rig(a: Rig, b: Rig, atol: float = 1e-6) -> None:
    assert a.names == b.names
    np.testing.assert_array_equal(a.parents, b.parents)
    np.testing.assert_allclose(a.joints, b.joints, atol=atol)
    np.testing.assert_allclose(a.weights, b.weights, atol=atol)


def test_fish_round_trip(fixtures_dir, tmp_path):
    rig = read_rignet(fixtures_dir / "fish" / "rig.txt")
    assert rig.num_joints == 29 and rig.weights.shape == (1146, 29)
    assert rig.names[0] == "joint9"  # the file's root comes first, parents before children
    np.testing.assert_allclose(rig.weights.sum(axis=1), 1.0, atol=1e-6)
    write_rignet(rig, tmp_path / "rig.txt")
    assert_same_rig(read_rignet(tmp_path / "rig.txt"), rig)


def test_small_rig_parses_and_renormalises():
    rig = parse_rignet(SMALL)
    assert rig.names == ["root", "a", "b"] and rig.parents.tolist() == [-1, 0, 0]
    np.testing.assert_allclose(rig.weights, [[1, 0, 0], [0, 0.5, 0.5], [0, 0, 1]])
    assert parse_rignet(SMALL.encode()).names == rig.names


def test_rig_without_skin_lines_has_no_weights():
    rig = parse_rignet("joints r 0 0 0\njoints c 0 1 0\nroot r\nhier r c\n")
    assert rig.weights is None and rig.num_joints == 2


def test_first_hier_line_wins():
    text = SMALL.replace("hier root b\n", "hier root b\nhier a b\n")
    assert parse_rignet(text).parents.tolist() == [-1, 0, 0]


def test_unskinned_vertices_error_or_nearest_joint():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.9, 0.1, 0]], dtype=float)
    with pytest.raises(AssetError) as err:
        parse_rignet(SMALL, vertices=vertices)
    assert err.value.code == "rig_invalid" and "no skin weights" in str(err.value)
    rig = parse_rignet(SMALL, vertices=vertices, fill_unskinned=True)
    np.testing.assert_allclose(rig.weights[3], [0, 1, 0])  # nearest joint is "a"


def test_names_with_whitespace_are_made_writable():
    assert rignet_names(["left arm", "left_arm", " x "]) == ["left_arm", "left_arm_2", "x"]
    rig = Rig(np.eye(3), [-1, 0, 0], ["my root", "left arm", "left_arm"], np.full((2, 3), 1 / 3))
    back = parse_rignet(format_rignet(rig))
    assert back.names == ["my_root", "left_arm", "left_arm_2"]


@pytest.mark.parametrize("text, needle", [
    ("", "no 'joints'"),
    ("joints a 0 0 0\n", "no 'root'"),
    ("joints a 0 0\nroot a\n", "line 1"),
    ("joints a 0 0 x\nroot a\n", "line 1"),
    ("joints a 0 0 0\njoints a 1 0 0\nroot a\n", "defined twice"),
    ("joints a 0 0 0\nroot b\n", "not a declared joint"),
    ("joints a 0 0 0\njoints b 0 0 0\nroot a\n", "no 'hier' parent"),
    ("joints a 0 0 0\njoints b 0 0 0\nroot a\nhier a c\n", "unknown joint 'c'"),
    ("joints a 0 0 0\njoints b 0 0 0\nroot b\nhier a b\n", "has a parent"),
    ("joints a 0 0 0\njoints b 1 0 0\njoints c 2 0 0\nroot a\nhier c b\nhier b c\n", "not connected"),
    ("joints a nan 0 0\nroot a\n", "NaN"),
    ("joints a 0 0 0\nroot a\nskin 0 a\n", "line 3"),
    ("joints a 0 0 0\nroot a\nskin 0 a 1\nskin 0 a 1\n", "two skin lines"),
    ("joints a 0 0 0\nroot a\nskin 0 z 1\n", "unknown joint 'z'"),
    ("joints a 0 0 0\nroot a\nskin 0 a -1\n", "non-negative"),
    ("joints a 0 0 0\nroot a\nskin -1 a 1\n", "negative vertex"),
    ("joints a 0 0 0\nroot a\nbones a a\n", "unknown line type"),
])
def test_malformed_rigs_raise_rig_invalid(text, needle):
    with pytest.raises(AssetError) as err:
        parse_rignet(text)
    assert err.value.code == "rig_invalid"
    assert needle in str(err.value)


def test_skin_index_beyond_mesh_and_bad_bytes(tmp_path):
    with pytest.raises(AssetError, match="mesh has 2 vertices"):
        parse_rignet(SMALL, vertices=np.zeros((2, 3)))
    with pytest.raises(AssetError) as err:
        parse_rignet(b"\xff\xfe joints")
    assert err.value.code == "rig_invalid"
    with pytest.raises(AssetError) as err:
        read_rignet(tmp_path / "missing.txt")
    assert err.value.code == "rig_invalid"


# ---------------------------------------------------------------------------------------------- npz records


def test_npz_record_round_trip_both_layouts(fixtures_dir, tmp_path):
    mesh = load_mesh(fixtures_dir / "fish" / "mesh.obj", keep_vertex_order=True)
    rig = read_rignet(fixtures_dir / "fish" / "rig.txt", vertices=mesh.vertices)
    record = npz.to_record(mesh.vertices, mesh.faces, rig, uuid="fish", normals=mesh.vertex_normals)
    assert record["skinning_weights_shape"] == (1146, 29)
    assert record["bones"].shape == (28, 2) and record["root_index"] == 0

    npz.save_records(tmp_path / "list.npz", [record, record])
    with pytest.raises(AssetError) as err:
        npz.load_records(tmp_path / "list.npz")
    assert err.value.code == "unsupported_format" and "allow_pickle" in str(err.value)
    records = npz.load_records(tmp_path / "list.npz", allow_pickle=True)
    assert len(records) == 2 and records[1]["uuid"] == "fish"

    npz.save_record(tmp_path / "one.npz", record)
    (plain,) = npz.load_records(tmp_path / "one.npz")
    assert plain["uuid"] == "fish" and plain["joint_names"] == rig.names
    for rec in (records[0], plain):
        vertices, faces, back = npz.from_record(rec)
        np.testing.assert_allclose(vertices, mesh.vertices)
        np.testing.assert_array_equal(faces, mesh.faces)
        assert_same_rig(back, rig)


def test_articulation_xl_sample(shared_dir):
    base = shared_dir / "data" / "demo" / "articulation_xl_sample" / "0a59c5ffa4a1476bac6d540b79947f31"
    mesh = load_mesh(base.with_suffix(".obj"), keep_vertex_order=True)
    rig = read_rignet(base.with_suffix(".txt"), vertices=mesh.vertices)
    assert rig.num_joints == 52 and rig.weights.shape == (len(mesh.vertices), 52)
    vertices, faces, back = npz.from_record(npz.to_record(mesh.vertices, mesh.faces, rig))
    assert_same_rig(back, rig)
    assert back.names[0] == "mixamorig_Hips_01"


def test_upstream_record_spelling_and_unskinned_policy():
    record = {
        "vertices": np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], float), "faces": np.array([[0, 1, 2]]),
        "joints": np.array([[1, 0, 0], [0, 0, 0]], float), "bones": np.array([[1, 0]]), "root_index": 1,
        "skinning_weights_value": np.array([1.0, 3.0]), "skinning_weights_row": np.array([0, 1]),
        "skinning_weights_col": np.array([1, 0]), "skinning_weights_shape": (3, 2),
    }
    with pytest.raises(AssetError, match="no skin weights"):
        npz.from_record(record)
    _, _, rig = npz.from_record(record, fill_unskinned=True)
    assert rig.names == ["joint1", "joint0"]  # the root comes first
    np.testing.assert_allclose(rig.weights, [[1, 0], [0, 1], [0, 1]])


@pytest.mark.parametrize("change, needle", [
    ({"root_index": 5}, "root_index"),
    ({"bones": np.array([[0, 7]])}, "bones reference"),
    ({"faces": np.array([[0, 1, 9]])}, "faces reference"),
    ({"skinning_weights_shape": (4, 2)}, "skin shape"),
    ({"skinning_weights_rows": np.array([0, 5])}, "outside the matrix"),
    ({"skinning_weights_value": np.array([1.0, np.nan])}, "finite"),
    ({"joint_names": ["a"]}, "joint names"),
    ({"vertices": "nope"}, "wrong type"),
])
def test_bad_records_raise_rig_invalid(change, needle):
    record = {
        "vertices": np.zeros((2, 3)), "faces": np.zeros((0, 3)), "joints": np.array([[0, 0, 0], [0, 1, 0]], float),
        "bones": np.array([[0, 1]]), "root_index": 0, "skinning_weights_value": np.array([1.0, 1.0]),
        "skinning_weights_rows": np.array([0, 1]), "skinning_weights_cols": np.array([0, 1]),
        "skinning_weights_shape": (2, 2),
    }
    record.update(change)
    with pytest.raises(AssetError) as err:
        npz.from_record(record)
    assert err.value.code == "rig_invalid" and needle in str(err.value)


def test_unreadable_npz(tmp_path):
    (tmp_path / "x.npz").write_bytes(b"not a zip")
    with pytest.raises(AssetError) as err:
        npz.load_records(tmp_path / "x.npz")
    assert err.value.code == "rig_invalid"
