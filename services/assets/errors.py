"""The one error type raised for bad asset input (meshes, glTF files, rig files).

``AssetError.code`` is a stable machine-readable string from :data:`CODES` (the API maps it to a problem type);
the message names the problem in words. Parsers catch their libraries' low-level exceptions and re-raise them
as ``AssetError`` so that no ``IndexError``/``struct.error``/``KeyError`` leaks to callers.
"""
from __future__ import annotations

CODES = {
    "unsupported_format": "the content is not a mesh/rig format we read",
    "format_mismatch": "the declared file type disagrees with the content",
    "mesh_unreadable": "the parser could not read the mesh",
    "mesh_empty": "no bytes, no vertices or no faces",
    "mesh_non_finite": "vertex positions contain NaN or Inf",
    "mesh_bad_faces": "faces reference vertices that do not exist",
    "mesh_degenerate": "the geometry has zero extent",
    "mesh_too_large": "more vertices or faces than the caller allows",
    "glb_corrupt": "broken GLB container, JSON chunk or node tree",
    "glb_index_out_of_range": "an index or byte range in the glTF points outside its target",
    "glb_unsupported": "a glTF feature we do not read",
    "glb_no_skin": "the glTF file has no skinned mesh",
    "rig_invalid": "a rig file or rig record that breaks the format or the Rig invariants",
    "archive_invalid": "a zip upload that is unsafe, broken, or does not hold exactly one model file",
}


class AssetError(ValueError):
    """Bad asset input. ``code`` is one of :data:`CODES`; ``str(err)`` is the human-readable message."""

    def __init__(self, code: str, message: str) -> None:
        if code not in CODES:
            raise ValueError(f"unknown AssetError code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message

    def __reduce__(self):  # keep code and message through pickling (Celery results, multiprocessing)
        return (type(self), (self.code, self.message))
