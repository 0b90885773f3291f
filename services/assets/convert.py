"""`puppeteer3d convert IN OUT`: between our rig formats — OBJ (+ RigNet rig.txt) or a skinned glTF in, a rigged
GLB or RigNet txt out."""
from __future__ import annotations

import os
from pathlib import Path

from services.assets.errors import AssetError
from services.assets.glb_writer import write_glb
from services.assets.gltf_reader import read_skinned
from services.assets.mesh_io import load_mesh, sniff_format
from services.assets.rignet import read_rignet, write_rignet


def convert(in_path: str | os.PathLike, out_path: str | os.PathLike, rig_txt: str | os.PathLike | None = None) -> None:
    """The rig comes from ``rig_txt`` (RigNet; vertex indices in the OBJ ``v`` order) or from the input's own skin.
    The output type follows ``out_path``'s suffix: ``.glb`` or ``.txt``."""
    out = Path(out_path)
    if out.suffix.lower() not in (".glb", ".txt"):
        raise AssetError("unsupported_format", f"cannot write {out.suffix or 'files without a suffix'}: use .glb or .txt")
    if rig_txt is not None:
        mesh = load_mesh(in_path, keep_vertex_order=True)
        rig = read_rignet(rig_txt, vertices=mesh.vertices)
    else:
        with open(in_path, "rb") as f:
            fmt = sniff_format(f.read(4096))
        if fmt not in ("glb", "gltf"):
            raise AssetError("glb_no_skin", f"{in_path} carries no rig: pass --rig rig.txt, or use `puppeteer3d rig`")
        asset = read_skinned(in_path, load_clips=False)
        mesh, rig = asset.mesh, asset.rig
    if out.suffix.lower() == ".txt":
        write_rignet(rig, out)
    else:
        write_glb(mesh, rig, out)
