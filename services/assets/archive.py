"""Mesh archives: one .zip holding a model and the files it refers to (OBJ + MTL + textures, glTF + .bin + images),
because a single OBJ or glTF upload cannot carry its materials. Unpacked into a private temporary folder after
checks against zip bombs and path tricks; the model is then read from there like any file next to its resources."""
from __future__ import annotations

import io
import shutil
import stat
import tempfile
import zipfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path, PurePosixPath

from services.assets.errors import AssetError

ZIP_MAGIC = b"PK\x03\x04"
MODEL_SUFFIXES = (".glb", ".gltf", ".obj", ".ply", ".stl")
MAX_MEMBERS = 512
MAX_UNPACKED_BYTES = 1 << 30  # declared sizes; zipfile stops each member at its declared size (CRC-checked)
MAX_RATIO = 200  # a member expanding more than this is a bomb, not a texture


def _model_members(infos: list[zipfile.ZipInfo]) -> list[zipfile.ZipInfo]:
    return [i for i in infos if PurePosixPath(i.filename).suffix.lower() in MODEL_SUFFIXES]


def _checked(zf: zipfile.ZipFile, max_bytes: int) -> list[zipfile.ZipInfo]:
    """The members worth unpacking (no folders, no macOS resource forks), after the safety checks."""
    infos = zf.infolist()
    if len(infos) > MAX_MEMBERS:
        raise AssetError("archive_invalid", f"the archive has {len(infos)} entries; at most {MAX_MEMBERS}")
    keep, total = [], 0
    for info in infos:
        name = PurePosixPath(info.filename.replace("\\", "/"))
        if info.is_dir() or name.parts[:1] == ("__MACOSX",) or name.name.startswith("._"):
            continue
        if name.is_absolute() or ".." in name.parts or ":" in info.filename:
            raise AssetError("archive_invalid", f"archive entry {info.filename!r} points outside the archive")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise AssetError("archive_invalid", f"archive entry {info.filename!r} is a symbolic link")
        if info.flag_bits & 0x1:
            raise AssetError("archive_invalid", f"archive entry {info.filename!r} is encrypted")
        if info.file_size > MAX_RATIO * max(info.compress_size, 1024):
            raise AssetError("archive_invalid", f"archive entry {info.filename!r} expands {info.file_size} bytes from "
                                                f"{info.compress_size}: refused as a decompression bomb")
        total += info.file_size
        keep.append(info)
    if total > max_bytes:
        raise AssetError("archive_invalid", f"the archive unpacks to {total} bytes; at most {max_bytes}")
    return keep


@contextmanager
def unpacked_model(source: str | Path | bytes, max_bytes: int = MAX_UNPACKED_BYTES) -> Iterator[Path]:
    """The path of the one model file (.glb/.gltf/.obj/.ply/.stl) of the zip at ``source`` (a path or the bytes),
    unpacked with its siblings into a temporary folder that is removed afterwards. Raises AssetError
    ``archive_invalid`` for an unsafe or broken archive and for none or several model files."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(source) if isinstance(source, bytes) else source)
    except (zipfile.BadZipFile, OSError) as exc:
        raise AssetError("archive_invalid", f"not a readable zip archive: {exc}") from None
    with zf, tempfile.TemporaryDirectory(prefix="p3d-archive-") as tmp:
        members = _checked(zf, max_bytes)
        models = _model_members(members)
        if len(models) != 1:
            found = ", ".join(m.filename for m in models[:5]) or "none"
            raise AssetError("archive_invalid", f"the archive must hold exactly one model file "
                                                f"({', '.join(MODEL_SUFFIXES)}); found {found}")
        root = Path(tmp)
        try:
            for info in members:
                target = root.joinpath(*PurePosixPath(info.filename.replace("\\", "/")).parts)
                target.parent.mkdir(parents=True, exist_ok=True)
                with zf.open(info) as src, open(target, "wb") as dst:
                    shutil.copyfileobj(src, dst, 1 << 20)
        except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, RuntimeError, OSError, EOFError) as exc:
            raise AssetError("archive_invalid", f"the archive cannot be unpacked: {exc}") from None
        yield root.joinpath(*PurePosixPath(models[0].filename.replace("\\", "/")).parts)
