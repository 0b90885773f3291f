"""Zip uploads of a model with its materials: unpacked safely, read with the materials they carry."""
import io

import numpy as np
import pytest
from PIL import Image

from services.assets.archive import unpacked_model
from services.assets.errors import AssetError
from tests.helpers_zip import zip_bytes

CUBE_OBJ = ("mtllib cube.mtl\nusemtl skin\n" + "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1))
            + "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
            + "f 1/1 2/2 4/3\nf 1/1 4/3 3/4\nf 5/1 7/2 8/3\nf 5/1 8/3 6/4\nf 1/1 5/2 6/3\nf 1/1 6/3 2/4\n"
            + "f 3/1 4/2 8/3\nf 3/1 8/3 7/4\nf 1/1 3/2 7/3\nf 1/1 7/3 5/4\nf 2/1 6/2 8/3\nf 2/1 8/3 4/4\n")
CUBE_MTL = "newmtl skin\nKd 1 1 1\nmap_Kd textures/skin.png\n"


def png(rgb=(200, 40, 30)) -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", (8, 8), rgb).save(buf, format="PNG")
    return buf.getvalue()


def make_zip(path, entries: dict[str, bytes], symlink: str | None = None) -> None:
    path.write_bytes(zip_bytes(entries, symlink))


def textured_cube_zip(tmp_path):
    path = tmp_path / "cube.zip"
    make_zip(path, {"model/cube.obj": CUBE_OBJ.encode(), "model/cube.mtl": CUBE_MTL.encode(),
                    "model/textures/skin.png": png(), "__MACOSX/model/._cube.obj": b"junk"})
    return path


def test_the_model_is_unpacked_with_its_resources_and_cleaned_up(tmp_path):
    with unpacked_model(textured_cube_zip(tmp_path)) as model:
        assert model.name == "cube.obj" and (model.parent / "textures" / "skin.png").is_file()
        folder = model.parent.parent
    assert not folder.exists()


@pytest.mark.parametrize("entries, symlink, words", [
    ({"../evil.obj": CUBE_OBJ.encode()}, None, "outside the archive"),
    ({"/abs/cube.obj": CUBE_OBJ.encode()}, None, "outside the archive"),
    ({"a.obj": CUBE_OBJ.encode(), "b.stl": b"solid x\nendsolid x\n"}, None, "exactly one model"),
    ({"readme.txt": b"no model here"}, None, "exactly one model"),
    ({"cube.obj": CUBE_OBJ.encode()}, "textures/link.png", "symbolic link"),
    ({"cube.obj": CUBE_OBJ.encode(), "bomb.png": bytes(64 << 20)}, None, "decompression bomb"),
])
def test_unsafe_or_ambiguous_archives_are_refused(tmp_path, entries, symlink, words):
    path = tmp_path / "bad.zip"
    make_zip(path, entries, symlink)
    with pytest.raises(AssetError) as err:
        with unpacked_model(path):
            pass
    assert err.value.code == "archive_invalid" and words in str(err.value)


def test_a_truncated_archive_is_refused(tmp_path):
    path = textured_cube_zip(tmp_path)
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(AssetError) as err:
        with unpacked_model(path):
            pass
    assert err.value.code == "archive_invalid"


def test_the_unpacked_size_is_bounded(tmp_path):
    path = tmp_path / "big.zip"
    make_zip(path, {"cube.obj": CUBE_OBJ.encode(), "noise.bin": np.random.default_rng(0).bytes(1 << 20)})
    with pytest.raises(AssetError, match="unpacks to"):
        with unpacked_model(path, max_bytes=1 << 19):
            pass


def test_a_zipped_obj_is_read_with_its_material_and_texture(tmp_path):
    from services.assets.mesh_io import load_mesh, sniff_format

    data = textured_cube_zip(tmp_path).read_bytes()
    assert sniff_format(data) == "zip"
    mesh = load_mesh(data, file_type="zip", max_faces=100)
    assert len(mesh.faces) == 12 and mesh.metadata["archive"]
    image = mesh.visual.material.image
    assert image is not None and image.convert("RGB").getpixel((0, 0)) == (200, 40, 30)
    with pytest.raises(AssetError) as err:
        load_mesh(data, max_faces=5)  # the limits apply to the model inside
    assert err.value.code == "mesh_too_large"
