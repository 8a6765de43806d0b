"""Canonical JSON, blake3 digests, and the memoised content hash of scene folders."""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path
from typing import Any

import blake3

KEY_SCHEMA = 1
"""Bump when the key recipe changes (every key changes with it)."""

KEY_LEN = 32
"""Hex characters kept of a blake3 digest (128 bits)."""


def to_jsonable(obj: Any) -> Any:
    """numpy scalars/arrays, tuples, Paths -> plain JSON values (without importing numpy)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):
        return to_jsonable(obj.tolist())
    if hasattr(obj, "item") and hasattr(obj, "dtype"):
        return obj.item()
    return obj


def canonical_json(obj: Any) -> str:
    return json.dumps(to_jsonable(obj), sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=True)


def digest_bytes(data: bytes) -> str:
    return blake3.blake3(data).hexdigest()[:KEY_LEN]


def digest_json(obj: Any) -> str:
    return digest_bytes(canonical_json(obj).encode())


def digest_file(path: Path) -> str:
    h = blake3.blake3()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 22):
            h.update(chunk)
    return h.hexdigest()[:KEY_LEN]


def digest_files(files: dict[str, str]) -> str:
    """Digest of a set of files given as {relative path: file digest}."""
    return digest_json(sorted(files.items()))


class FileIndex:
    """Memo of file digests keyed on (path, size, mtime_ns, inode), in a sqlite file."""

    def __init__(self, db_path: Path | None):
        self._conn = None
        if db_path is not None:
            try:
                db_path.parent.mkdir(parents=True, exist_ok=True)
                self._conn = sqlite3.connect(str(db_path), timeout=30, check_same_thread=False)
                self._conn.execute("CREATE TABLE IF NOT EXISTS files (path TEXT PRIMARY KEY, size INT, mtime INT, "
                                   "inode INT, digest TEXT)")
                self._conn.commit()
            except sqlite3.Error:
                self._conn = None  # a read-only store still works, just without the memo

    def digest(self, path: Path) -> str:
        st = path.stat()
        sig = (st.st_size, st.st_mtime_ns, st.st_ino)
        key = str(path)
        if self._conn is not None:
            row = self._conn.execute("SELECT size, mtime, inode, digest FROM files WHERE path=?", (key,)).fetchone()
            if row is not None and tuple(row[:3]) == sig:
                return row[3]
        d = digest_file(path)
        if self._conn is not None:
            try:
                self._conn.execute("INSERT OR REPLACE INTO files VALUES (?,?,?,?,?)", (key, *sig, d))
                self._conn.commit()
            except sqlite3.Error:
                pass
        return d

    def folder_digest(self, root: Path) -> str:
        """Content digest of every file under ``root`` (names relative to root, hidden files included)."""
        root = root.resolve()
        files = {}
        for dirpath, dirnames, filenames in os.walk(root):
            dirnames.sort()
            for fn in filenames:
                p = Path(dirpath) / fn
                files[p.relative_to(root).as_posix()] = self.digest(p)
        return digest_files(files)
