"""Articulation-XL / MagicArticulate npz records (method notes §6.1) to and from mesh arrays + :class:`Rig`.

A record is a dict with ``vertices`` (V, 3), ``faces`` (F, 3), ``normals`` (V, 3), ``joints`` (J, 3),
``bones`` (J-1, 2) (parent, child) indices, ``root_index``, ``uuid``, ``joint_names`` and the skin as a COO
matrix: ``skinning_weights_value`` / ``skinning_weights_rows`` / ``skinning_weights_cols`` /
``skinning_weights_shape`` (the upstream preprocessing script spells them ``rows``/``cols``; ``row``/``col``
are read too). The point cloud ``pc_w_norm`` is not produced here (it needs the marching-cubes mesh).
Upstream data sets store vertices and joints already scaled so that max |coord| = 0.5; records keep whatever
frame they are given.

Files: upstream keeps a list of records as one pickled object array (``np.savez_compressed(path, records)``,
key ``arr_0``), written by :func:`save_records` and only read with ``allow_pickle=True`` (trusted files only).
:func:`save_record` writes one record as plain arrays that load without pickle.
"""
from __future__ import annotations

import os
import zipfile

import numpy as np

from services.assets.errors import AssetError
from services.assets.rignet import complete_weights
from services.rig.rig import Rig, RigError


def to_record(vertices: np.ndarray, faces: np.ndarray, rig: Rig, uuid: str = "",
              normals: np.ndarray | None = None) -> dict:
    """The record of a mesh (vertices (V, 3), faces (F, 3), optional vertex normals (V, 3)) and its rig.

    ``rig.weights`` (V, J) is stored as COO over its non-zero entries; a rig without weights stores an empty one.
    """
    rig.validate(num_vertices=len(vertices))
    V, J = len(vertices), rig.num_joints
    if rig.weights is None:
        rows = cols = np.zeros(0, dtype=np.int32)
        values = np.zeros(0, dtype=np.float64)
    else:
        rows, cols = np.nonzero(rig.weights)
        values = rig.weights[rows, cols].astype(np.float64)
    return {
        "vertices": np.asarray(vertices, dtype=np.float64),
        "faces": np.asarray(faces, dtype=np.int64),
        "normals": np.zeros((0, 3)) if normals is None else np.asarray(normals, dtype=np.float64),
        "joints": rig.joints.astype(np.float64),
        "bones": rig.bones(),
        "root_index": 0,
        "uuid": str(uuid),
        "joint_names": list(rig.names),
        "skinning_weights_value": values,
        "skinning_weights_rows": rows.astype(np.int32),
        "skinning_weights_cols": cols.astype(np.int32),
        "skinning_weights_shape": (V, J),
    }


def _field(record: dict, *keys: str):
    for k in keys:
        if k in record:
            return record[k]
    raise AssetError("rig_invalid", f"record has no {keys[0]!r} field")


def from_record(record: dict, fill_unskinned: bool = False) -> tuple[np.ndarray, np.ndarray, Rig]:
    """Return (vertices (V, 3) float64, faces (F, 3) int64, validated Rig with weights (V, J) or None).

    A child listed by several bones keeps the first parent. Vertices with no skin entry are an error unless
    ``fill_unskinned``, which binds each to its nearest joint (see :func:`~services.assets.rignet.complete_weights`).
    Joint names default to ``joint{i}``.
    """
    try:
        vertices = np.asarray(_field(record, "vertices"), dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(_field(record, "faces"), dtype=np.int64).reshape(-1, 3)
        joints = np.asarray(_field(record, "joints"), dtype=np.float64).reshape(-1, 3)
        bones = np.asarray(record.get("bones", np.zeros((0, 2))), dtype=np.int64).reshape(-1, 2)
        root = int(record.get("root_index", 0))
        names = [str(n) for n in record.get("joint_names", [])] or [f"joint{i}" for i in range(len(joints))]
        values = np.asarray(_field(record, "skinning_weights_value"), dtype=np.float64).reshape(-1)
        rows = np.asarray(_field(record, "skinning_weights_rows", "skinning_weights_row"), dtype=np.int64).reshape(-1)
        cols = np.asarray(_field(record, "skinning_weights_cols", "skinning_weights_col"), dtype=np.int64).reshape(-1)
        shape = tuple(int(s) for s in np.asarray(_field(record, "skinning_weights_shape")).reshape(-1))
    except (TypeError, ValueError) as e:
        raise AssetError("rig_invalid", f"record field has the wrong type or shape: {e}") from None

    J = len(joints)
    if len(names) != J:
        raise AssetError("rig_invalid", f"record has {len(names)} joint names for {J} joints")
    if not 0 <= root < J:
        raise AssetError("rig_invalid", f"root_index {root} is outside 0..{J - 1}")
    if len(bones) and (bones.min() < 0 or bones.max() >= J):
        raise AssetError("rig_invalid", f"bones reference joints outside 0..{J - 1}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise AssetError("rig_invalid", f"faces reference vertices outside 0..{len(vertices) - 1}")
    parents = np.full(J, -1, dtype=np.int64)
    for p, c in bones:
        if parents[c] < 0 and c != root:  # first occurrence wins
            parents[c] = p

    weights = None
    if len(values):
        if shape != (len(vertices), J):
            raise AssetError("rig_invalid", f"skin shape {shape} does not match {len(vertices)} vertices x {J} joints")
        if not (len(rows) == len(cols) == len(values)):
            raise AssetError("rig_invalid", "skin COO arrays have different lengths")
        if rows.min() < 0 or rows.max() >= shape[0] or cols.min() < 0 or cols.max() >= J:
            raise AssetError("rig_invalid", "skin COO indices are outside the matrix shape")
        W = np.zeros(shape, dtype=np.float64)
        np.add.at(W, (rows, cols), values)
        weights = complete_weights(W, joints, vertices, fill_unskinned)
    try:
        rig = Rig.from_unordered(joints, parents, names, weights, root=root).validate(num_vertices=len(vertices))
    except RigError as e:
        raise AssetError("rig_invalid", f"record rig is invalid: {e}") from None
    return vertices, faces, rig


def save_records(path: str | os.PathLike, records: list[dict]) -> None:
    """Write ``records`` in the upstream layout: one pickled object array under ``arr_0``."""
    array = np.empty(len(records), dtype=object)
    array[:] = records
    np.savez_compressed(path, array)


def save_record(path: str | os.PathLike, record: dict) -> None:
    """Write one record as plain arrays (one npz key per field), readable without pickle."""
    np.savez_compressed(path, **{k: np.asarray(v) for k, v in record.items()})


def load_records(path: str | os.PathLike, allow_pickle: bool = False) -> list[dict]:
    """Read the records of a file written by :func:`save_records` (needs ``allow_pickle=True``: pickle runs
    code, so only for trusted files) or by :func:`save_record` (one record, no pickle)."""
    try:
        if not zipfile.is_zipfile(path):
            raise AssetError("rig_invalid", f"{os.fspath(path)!r} is not an npz (zip) file")
        with np.load(path, allow_pickle=allow_pickle) as data:
            if list(data.keys()) == ["arr_0"]:
                return [dict(r) for r in data["arr_0"]]
            record = {k: data[k] for k in data.keys()}
    except ValueError as e:
        if "allow_pickle" in str(e):
            raise AssetError("unsupported_format", f"{os.fspath(path)!r} holds pickled records; pass allow_pickle=True"
                                                   " only if the file is trusted") from None
        raise AssetError("rig_invalid", f"{os.fspath(path)!r} is not a readable npz: {e}") from None
    except (OSError, zipfile.BadZipFile, EOFError) as e:
        raise AssetError("rig_invalid", f"{os.fspath(path)!r} is not a readable npz: {e}") from None
    for k in ("uuid", "root_index"):
        if k in record:
            record[k] = record[k].item()
    if "joint_names" in record:
        record["joint_names"] = [str(n) for n in record["joint_names"]]
    return [record]
