"""The content-addressed artifact store on an fsspec URL.

Layout under the root (see docs/engine.md):
  entries/<key>/manifest.json + one path per output   (immutable; manifest written last)
  tmp/<key>.<uuid>/          builds in progress (local stores); never read
  locks/<key>.lock           per-key build locks (filelock; the OS frees them when a process dies)
  refs/<scene>/<stage>.json  {"key": current, "history": [{"key", "time"}, ...]}: GC roots
  quarantine/<key>.<time>/   entries that failed `gscd cache verify`
  index/files.sqlite         memo of scene file digests (local stores only)
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Iterator

import fsspec

from .hashing import FileIndex, digest_file
from .spec import InputError

_MEM_LOCKS: dict[tuple[str, str], threading.Lock] = {}
_MEM_LOCKS_GUARD = threading.Lock()


def default_cache_url() -> str:
    env = os.environ.get("GSCD_CACHE")
    if env:
        return env
    import gscd

    repo = Path(gscd.__file__).resolve().parents[1]
    if (repo / "pyproject.toml").exists() and (repo / "cache").is_dir() and Path.cwd().resolve().is_relative_to(repo):
        return str(repo / "cache")
    return str(Path("cache").resolve())


class Store:
    def __init__(self, url: str):
        self.url = url
        self.fs, path = fsspec.core.url_to_fs(url)
        self.local = "file" in (self.fs.protocol if isinstance(self.fs.protocol, tuple) else (self.fs.protocol,))
        self.root = str(Path(path).resolve()) if self.local else path.rstrip("/")
        self._manifests: dict[str, dict] = {}
        self._index: FileIndex | None = None
        self._dir_cache: dict[str, Path] = {}
        self._local_tmp: Path | None = None

    # ---------------------------------------------------------------- paths
    def p(self, *parts: str) -> str:
        return "/".join([self.root, *parts])

    def entry_path(self, key: str) -> str:
        return self.p("entries", key)

    def check_writable(self) -> None:
        """Raise InputError when the store root cannot be created or written."""
        probe = self.p("tmp", f".probe-{uuid.uuid4().hex}")
        try:
            self.fs.makedirs(self.p("tmp"), exist_ok=True)
            with self.fs.open(probe, "wb") as f:
                f.write(b"ok")
            self.fs.rm(probe)
        except (OSError, PermissionError, NotImplementedError) as e:
            raise InputError(f"cache {self.url}: store is not writable ({type(e).__name__}: {e}); "
                             "pass a writable --cache or GSCD_CACHE") from None

    @property
    def file_index(self) -> FileIndex:
        if self._index is None:
            self._index = FileIndex(Path(self.p("index", "files.sqlite")) if self.local else None)
        return self._index

    # ---------------------------------------------------------------- entries
    def manifest(self, key: str) -> dict | None:
        if key in self._manifests:
            return self._manifests[key]
        path = f"{self.entry_path(key)}/manifest.json"
        try:
            if self.local:
                with open(path, "rb") as f:
                    m = json.loads(f.read())
            else:
                with self.fs.open(path, "rb") as f:
                    m = json.loads(f.read())
        except (FileNotFoundError, OSError, ValueError):
            return None
        self._manifests[key] = m
        return m

    def has(self, key: str) -> bool:
        return self.manifest(key) is not None

    def keys(self) -> list[str]:
        try:
            return sorted(Path(p).name for p in self.fs.ls(self.p("entries"), detail=False))
        except FileNotFoundError:
            return []

    @contextlib.contextmanager
    def lock(self, name: str) -> Iterator[None]:
        """Exclusive per-name lock: a filelock for local stores, an in-process lock otherwise."""
        if self.local:
            from filelock import FileLock

            Path(self.p("locks")).mkdir(parents=True, exist_ok=True)
            with FileLock(self.p("locks", f"{name}.lock")):
                yield
        else:
            with _MEM_LOCKS_GUARD:
                lk = _MEM_LOCKS.setdefault((self.url, name), threading.Lock())
            with lk:
                yield

    def new_build_dir(self, key: str) -> Path:
        """A fresh local folder to build an entry in (inside the store for local stores, so the
        publishing rename is atomic on the same filesystem)."""
        if self.local:
            d = Path(self.p("tmp", f"{key}.{uuid.uuid4().hex[:8]}"))
            d.mkdir(parents=True)
            return d
        return Path(tempfile.mkdtemp(prefix=f"gscd-build-{key[:8]}-"))

    def publish(self, build_dir: Path, key: str, replace: bool = False) -> None:
        """Move a finished build (manifest already inside) into entries/<key>."""
        dest = self.entry_path(key)
        self._manifests.pop(key, None)
        if self.local:
            Path(self.p("entries")).mkdir(parents=True, exist_ok=True)
            if replace and Path(dest).exists():
                trash = self.p("tmp", f"{key}.old.{uuid.uuid4().hex[:8]}")
                os.rename(dest, trash)
                shutil.rmtree(trash, ignore_errors=True)
            os.rename(build_dir, dest)
        else:
            staging = self.p("tmp", f"{key}.{uuid.uuid4().hex[:8]}")
            self.fs.put(str(build_dir), staging, recursive=True)
            if replace and self.fs.exists(dest):
                self.fs.rm(dest, recursive=True)
            self.fs.mv(staging, dest, recursive=True)
            shutil.rmtree(build_dir, ignore_errors=True)

    def delete(self, key: str) -> None:
        self._manifests.pop(key, None)
        self.fs.rm(self.entry_path(key), recursive=True)

    def quarantine(self, key: str) -> str:
        self._manifests.pop(key, None)
        dest = self.p("quarantine", f"{key}.{time.strftime('%Y%m%d-%H%M%S')}")
        self.fs.makedirs(self.p("quarantine"), exist_ok=True)
        self.fs.mv(self.entry_path(key), dest, recursive=True)
        return dest

    def file_digests(self, key: str) -> dict[str, str]:
        """Re-hash every file of an entry except the manifest: {relative path: digest}."""
        base = self.entry_path(key)
        out = {}
        if self.local:
            for p in Path(base).rglob("*"):
                if p.is_file():
                    out[p.relative_to(base).as_posix()] = digest_file(p)
        else:
            import blake3

            b = base.strip("/")
            for p in self.fs.find(base):
                rel = p.strip("/")[len(b) + 1:]
                with self.fs.open(p, "rb") as f:
                    out[rel] = blake3.blake3(f.read()).hexdigest()[:32]
        out.pop("manifest.json", None)
        return out

    # ---------------------------------------------------------------- reading helpers
    def zarr_store(self, path: str):
        import zarr

        if self.local:
            return zarr.storage.LocalStore(path, read_only=True)
        return zarr.storage.FsspecStore.from_url(f"{self.fs.protocol[0] if isinstance(self.fs.protocol, tuple) else self.fs.protocol}://{path.lstrip('/')}", read_only=True)

    def local_dir(self, path: str, key: str, name: str) -> Path:
        """A local folder with a dir output's files (the entry itself for local stores)."""
        if self.local:
            return Path(path)
        cache_key = f"{key}/{name}"
        if cache_key not in self._dir_cache:
            if self._local_tmp is None:
                self._local_tmp = Path(tempfile.mkdtemp(prefix="gscd-dirs-"))
            dest = self._local_tmp / key / name
            dest.parent.mkdir(parents=True, exist_ok=True)
            self.fs.get(path, str(dest), recursive=True)
            dest.mkdir(exist_ok=True)
            self._dir_cache[cache_key] = dest
        return self._dir_cache[cache_key]

    # ---------------------------------------------------------------- refs
    def ref_path(self, scene: str, stage: str) -> str:
        return self.p("refs", scene, f"{stage}.json")

    def ref_get(self, scene: str, stage: str) -> dict | None:
        try:
            with self.fs.open(self.ref_path(scene, stage), "rb") as f:
                return json.loads(f.read())
        except (FileNotFoundError, OSError, ValueError):
            return None

    def ref_set(self, scene: str, stage: str, key: str) -> None:
        with self.lock(f"ref-{scene}-{stage}"):
            doc = self.ref_get(scene, stage) or {"key": None, "history": []}
            if doc["key"] == key:
                return
            doc["key"] = key
            doc["history"] = [h for h in doc["history"] if h["key"] != key] + [{"key": key, "time": time.time()}]
            path = self.ref_path(scene, stage)
            self.fs.makedirs(self.p("refs", scene), exist_ok=True)
            data = json.dumps(doc, indent=1).encode()
            if self.local:
                tmp = f"{path}.{uuid.uuid4().hex[:8]}"
                Path(tmp).write_bytes(data)
                os.replace(tmp, path)
            else:
                with self.fs.open(path, "wb") as f:
                    f.write(data)

    def refs(self) -> list[tuple[str, str, dict]]:
        out = []
        try:
            scenes = self.fs.ls(self.p("refs"), detail=False)
        except FileNotFoundError:
            return out
        for sp in sorted(scenes):
            scene = Path(sp).name
            for rp in sorted(self.fs.ls(sp, detail=False)):
                if rp.endswith(".json"):
                    stage = Path(rp).name[:-5]
                    doc = self.ref_get(scene, stage)
                    if doc:
                        out.append((scene, stage, doc))
        return out

    def stale_tmp(self, older_than_s: float = 3600) -> list[str]:
        """Leftover build folders (killed builds) older than ``older_than_s``."""
        try:
            items = self.fs.ls(self.p("tmp"), detail=True)
        except FileNotFoundError:
            return []
        now = time.time()
        out = []
        for it in items:
            mtime = it.get("mtime") or it.get("created") or now
            if hasattr(mtime, "timestamp"):
                mtime = mtime.timestamp()
            if now - float(mtime) > older_than_s:
                out.append(it["name"])
        return out
