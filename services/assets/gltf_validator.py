"""Run the Khronos glTF-Validator (npm ``gltf-validator``) on GLB/glTF assets through node.

The node side is ``services/assets/node/validate.mjs``; install it once with ``npm ci`` in that folder. A report is
the validator's own JSON object: ``report["issues"]`` holds ``numErrors``, ``numWarnings``, ``numInfos``,
``numHints`` and ``messages`` (each with ``code``, ``message``, ``severity`` 0 error .. 3 hint, ``pointer``).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Iterable

NODE_DIR = Path(__file__).resolve().with_name("node")
SCRIPT = NODE_DIR / "validate.mjs"
PACKAGE = NODE_DIR / "node_modules" / "gltf-validator" / "package.json"

# Codes about skins, joints, weights and animation that must not appear at any severity. Most are errors already;
# the warnings among them are the ones the validator would otherwise let through.
SKINNING_CODES = frozenset(
    {
        "ACCESSOR_WEIGHTS_NON_NORMALIZED",
        "ACCESSOR_WEIGHTS_NEGATIVE",
        "ACCESSOR_JOINTS_INDEX_OOB",
        "ACCESSOR_JOINTS_INDEX_DUPLICATE",
        "ACCESSOR_JOINTS_USED_ZERO_WEIGHT",
        "NODE_SKINNED_MESH_NON_ROOT",
        "NODE_SKINNED_MESH_LOCAL_TRANSFORMS",
        "NODE_SKINNED_MESH_WITHOUT_SKIN",
        "NODE_SKIN_WITH_NON_SKINNED_MESH",
        "NODE_SKIN_NO_SCENE",
        "MESH_PRIMITIVE_JOINTS_WEIGHTS_MISMATCH",
        "MESH_PRIMITIVE_ATTRIBUTES_ACCESSOR_INVALID_FORMAT",
        "MESH_PRIMITIVE_POSITION_ACCESSOR_WITHOUT_BOUNDS",
        "INVALID_IBM_ACCESSOR_COUNT",
        "SKIN_IBM_INVALID_FORMAT",
        "ACCESSOR_INVALID_IBM",
        "SKIN_NO_COMMON_ROOT",
        "SKIN_SKELETON_INVALID",
        "ANIMATION_CHANNEL_TARGET_NODE_SKIN",
        "ANIMATION_SAMPLER_INPUT_ACCESSOR_WITHOUT_BOUNDS",
        "ACCESSOR_ANIMATION_INPUT_NON_INCREASING",
        "ACCESSOR_ANIMATION_INPUT_NEGATIVE",
        "ACCESSOR_ANIMATION_SAMPLER_OUTPUT_NON_NORMALIZED_QUATERNION",
        "ANIMATION_DUPLICATE_TARGETS",
        "ROTATION_NON_UNIT",
    }
)


class ValidatorUnavailable(RuntimeError):
    """node or the gltf-validator package is missing; the message says how to install it."""


class GltfValidationError(AssertionError):
    """A report with errors or forbidden codes; the message lists them."""


def _node() -> str:
    node = os.environ.get("PUPPETEER3D_NODE") or shutil.which("node")
    if not node:
        raise ValidatorUnavailable("node is not on PATH (set PUPPETEER3D_NODE or install Node.js >= 18)")
    if not PACKAGE.is_file():
        raise ValidatorUnavailable(f"the gltf-validator npm package is missing: run `npm ci` in {NODE_DIR}")
    return node


def validate_many(items: Iterable[str | os.PathLike | bytes], timeout: float = 300.0) -> list[dict]:
    """Validate several assets (paths, or GLB/glTF bytes) with one node process; returns one report per item."""
    items = list(items)
    if not items:
        return []
    node = _node()
    with tempfile.TemporaryDirectory(prefix="gltf-validate-") as tmp:
        paths = []
        for i, item in enumerate(items):
            if isinstance(item, (bytes, bytearray, memoryview)):
                p = Path(tmp) / f"asset{i}.glb"
                p.write_bytes(bytes(item))
                paths.append(str(p))
            else:
                paths.append(os.fspath(item))
        proc = subprocess.run(
            [node, str(SCRIPT), *paths], capture_output=True, text=True, timeout=timeout, cwd=NODE_DIR
        )
    if proc.returncode != 0:
        raise RuntimeError(f"glTF-Validator exited {proc.returncode}: {proc.stderr.strip()}")
    reports = json.loads(proc.stdout)
    if len(reports) != len(items):
        raise RuntimeError(f"glTF-Validator returned {len(reports)} reports for {len(items)} assets")
    return reports


def validate_glb(path_or_bytes: str | os.PathLike | bytes, timeout: float = 120.0) -> dict:
    """Validate one asset (a path, or GLB/glTF bytes) and return the validator's report."""
    return validate_many([path_or_bytes], timeout=timeout)[0]


def summary(report: dict) -> dict:
    """{'errors', 'warnings', 'infos', 'hints': counts, 'codes': sorted distinct message codes}."""
    issues = report["issues"]
    return {
        "errors": issues["numErrors"],
        "warnings": issues["numWarnings"],
        "infos": issues["numInfos"],
        "hints": issues["numHints"],
        "codes": sorted({m["code"] for m in issues["messages"]}),
    }


def assert_valid(
    report: dict, forbid_warnings: Iterable[str] = SKINNING_CODES, max_warnings: int | None = None
) -> None:
    """Raise :class:`GltfValidationError` if the report has errors, any message whose code is in
    ``forbid_warnings`` (whatever its severity), or more than ``max_warnings`` warnings (None: no limit)."""
    forbid = set(forbid_warnings)
    issues = report["issues"]
    too_many = max_warnings is not None and issues["numWarnings"] > max_warnings
    shown = [
        m for m in issues["messages"] if m["severity"] == 0 or m["code"] in forbid or (too_many and m["severity"] == 1)
    ]
    if shown or issues["numErrors"]:
        lines = [f"{m['code']} at {m.get('pointer', '?')}: {m['message']}" for m in shown[:20]]
        raise GltfValidationError(
            f"{report.get('uri', 'asset')}: {issues['numErrors']} errors, {issues['numWarnings']} warnings"
            + (f" (at most {max_warnings} allowed)" if too_many else "")
            + "".join(f"\n  {line}" for line in lines)
        )
