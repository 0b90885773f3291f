"""Zip archives for upload tests: named entries, optionally a symbolic-link entry."""
from __future__ import annotations

import io
import stat
import zipfile


def zip_bytes(entries: dict[str, bytes], symlink: str | None = None) -> bytes:
    """A deflated zip of ``entries`` (name -> bytes); ``symlink`` adds an entry of that name marked as a link."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
        if symlink:
            info = zipfile.ZipInfo(symlink)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()
