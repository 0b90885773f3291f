"""Client-supplied file names: made safe to store and to echo back in Content-Disposition (RFC 6266)."""
from __future__ import annotations

import re
import unicodedata
from urllib.parse import quote

MAX_FILENAME_BYTES = 255
_UNSAFE = re.compile(r'[\x00-\x1f\x7f"*:<>?|;\\/]')
# bidirectional controls reorder what a user sees ("invoice\u202egpj.exe" shows as "invoiceexe.jpg"): dropped
_BIDI = re.compile("[\u061c\u200e\u200f\u202a-\u202e\u2066-\u2069]")
_SPACES = re.compile(r"\s+")


def sanitize_filename(name: str, default: str = "file") -> str:
    """The last path component of ``name`` without control, bidirectional-control or shell/HTTP-special
    characters, at most 255 UTF-8 bytes (the extension is kept when shortening), never empty, never hidden (no
    leading dot)."""
    base = re.split(r"[/\\]", _BIDI.sub("", unicodedata.normalize("NFC", name)))[-1]
    base = _SPACES.sub(" ", _UNSAFE.sub("_", base)).strip(" .")
    if not base:
        return default
    stem, dot, ext = base.rpartition(".")
    if not dot or len(ext.encode()) > 16:
        stem, dot, ext = base, "", ""
    budget = MAX_FILENAME_BYTES - len((dot + ext).encode())
    stem = stem.encode()[:budget].decode(errors="ignore").rstrip(" .") or default
    return stem + dot + ext


def content_disposition(filename: str) -> str:
    """``attachment`` with an ASCII fallback name and the exact UTF-8 name as ``filename*`` (RFC 5987)."""
    safe = sanitize_filename(filename)
    ascii_name = safe.encode("ascii", "replace").decode().replace("?", "_")
    return f"attachment; filename=\"{ascii_name}\"; filename*=UTF-8''{quote(safe, safe='')}"
