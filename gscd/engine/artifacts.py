"""Writing, reading and summarising the five artifact kinds (array, arrays, table, json, dir).

Writers always write into a local build folder; readers read through the store's filesystem
(zarr's FsspecStore for non-local stores). zarr/pyarrow are imported lazily.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

from .hashing import to_jsonable

_ARRAY_KEY_RE = re.compile(r"^[A-Za-z0-9_.-]+$")
_ROW_CHUNK_BYTES = 4 << 20
_FRAME_MIN_BYTES = 16 << 10  # a 64 x 64 uint8 frame and up is chunked per frame


def artifact_relpath(name: str, kind: str) -> str:
    """Path of output ``name`` inside an entry folder."""
    return {"array": f"{name}.zarr", "arrays": f"{name}.zarr", "table": f"{name}.parquet",
            "json": f"{name}.json", "dir": name}[kind]


def _chunks(a) -> tuple[int, ...]:
    # Frame-like arrays (N, H, W[, C]) get one chunk per frame, as the contract says. Rows of a
    # few bytes (N,) / (N, K), or small per-item blocks such as (N, 16, 3) SH coefficients, would
    # make N tiny chunk files (30k files and 23 s to read a 3DGS model), so they get ~4 MB row
    # blocks instead.
    if a.ndim == 0:
        return ()
    row_bytes = max(1, a.itemsize * math.prod(a.shape[1:]))
    if a.ndim >= 3 and row_bytes >= _FRAME_MIN_BYTES:
        return (1, *a.shape[1:])
    return (max(1, min(a.shape[0], _ROW_CHUNK_BYTES // row_bytes)), *a.shape[1:])


def _write_zarr_array(group_or_store, name: str | None, a, where: str):
    import numpy as np
    import zarr
    from zarr.codecs import ZstdCodec

    a = np.asarray(a)
    if a.dtype == object or a.dtype.kind in "OUSV":
        raise TypeError(f"{where}: array dtype {a.dtype} cannot be stored; use a numeric/bool dtype")
    kw = dict(shape=a.shape, dtype=a.dtype, chunks=_chunks(a) or None, compressors=[ZstdCodec(level=3)],
              fill_value=0, write_data=True)
    if name is None:
        arr = zarr.create_array(group_or_store, **kw)
    else:
        arr = group_or_store.create_array(name, **kw)
    if a.size:
        arr[...] = a


def write_output(kind: str, value: Any, entry_dir: Path, name: str, meta: dict[str, str]) -> None:
    """Write one stage output into ``entry_dir`` (a local folder). ``meta``: gscd.* metadata."""
    where = f"output {name!r} ({kind})"
    path = entry_dir / artifact_relpath(name, kind)
    if kind == "array":
        import numpy as np
        import zarr

        if not isinstance(value, np.ndarray) and not hasattr(value, "__array__"):
            raise TypeError(f"{where}: expected a numpy array, got {type(value).__name__}")
        _write_zarr_array(zarr.storage.LocalStore(path), None, value, where)
    elif kind == "arrays":
        import zarr

        if not isinstance(value, dict):
            raise TypeError(f"{where}: expected dict[str, np.ndarray], got {type(value).__name__}")
        g = zarr.open_group(zarr.storage.LocalStore(path), mode="w")
        for k in sorted(value):
            if not isinstance(k, str) or not _ARRAY_KEY_RE.match(k):
                raise TypeError(f"{where}: array name {k!r} must match [A-Za-z0-9_.-]+")
            _write_zarr_array(g, k, value[k], f"{where}[{k!r}]")
    elif kind == "table":
        import pyarrow as pa
        import pyarrow.parquet as pq

        if isinstance(value, dict):
            value = pa.table(value)
        if not isinstance(value, pa.Table):
            raise TypeError(f"{where}: expected a pyarrow.Table or dict of columns, got {type(value).__name__}")
        md = dict(value.schema.metadata or {})
        md.update({k.encode(): v.encode() for k, v in meta.items()})
        pq.write_table(value.replace_schema_metadata(md), path, compression="zstd")
    elif kind == "json":
        try:
            text = json.dumps(to_jsonable(value), sort_keys=True, indent=1, allow_nan=True)
        except TypeError as e:
            raise TypeError(f"{where}: not JSON-serialisable: {e}") from None
        path.write_text(text + "\n")
    elif kind == "dir":
        if value is not None:
            raise TypeError(f"{where}: a dir output returns None after writing into ctx.out_dir({name!r})")
        if not path.is_dir():
            path.mkdir(parents=True)
    else:  # pragma: no cover - kinds are validated at declaration
        raise ValueError(kind)


class ArrayView:
    """Read-only, lazily loaded view of a stored Zarr array that behaves like a sequence of frames.

    ``len(a)``, ``a[i]`` / ``a[i:j]`` (numpy results), ``np.asarray(a)``, iteration over axis 0,
    ``.shape``, ``.dtype``, ``.ndim``, ``.chunks``; ``.zarr`` is the underlying ``zarr.Array``.
    """

    def __init__(self, arr):
        self.zarr = arr

    shape = property(lambda self: tuple(self.zarr.shape))
    dtype = property(lambda self: self.zarr.dtype)
    ndim = property(lambda self: len(self.zarr.shape))
    chunks = property(lambda self: tuple(self.zarr.chunks))

    def __len__(self) -> int:
        return self.zarr.shape[0] if self.zarr.shape else 0

    def __getitem__(self, idx):
        return self.zarr[idx]

    def __iter__(self):
        for i in range(len(self)):
            yield self.zarr[i]

    def __array__(self, dtype=None, copy=None):
        import numpy as np

        a = self.zarr[...]
        return np.asarray(a, dtype=dtype) if dtype is not None else np.asarray(a)

    def __repr__(self) -> str:
        return f"ArrayView(shape={self.shape}, dtype={self.dtype})"


def read_output(store, key: str, name: str, kind: str) -> Any:
    """What a downstream stage receives for ``key``'s output ``name``."""
    rel = f"{store.entry_path(key)}/{artifact_relpath(name, kind)}"
    if kind in ("array", "arrays"):
        import zarr

        zs = store.zarr_store(rel)
        if kind == "array":
            return ArrayView(zarr.open_array(zs, mode="r"))
        g = zarr.open_group(zs, mode="r")
        return {k: ArrayView(g[k]) for k in sorted(g.array_keys())}
    if kind == "table":
        import pyarrow as pa
        import pyarrow.parquet as pq

        # A local store reads by path: pyarrow reading through an fsspec file object left the
        # process aborting at exit now and then ("terminate called without an active exception",
        # rc 134, after `.to_pylist()`), its bytes copied into a buffer too.
        if store.local:
            return pq.read_table(rel)
        with store.fs.open(rel, "rb") as f:
            return pq.read_table(pa.BufferReader(f.read()))
    if kind == "json":
        with store.fs.open(rel, "r") as f:
            return json.load(f)
    if kind == "dir":
        return store.local_dir(rel, key, name)
    raise ValueError(kind)


def summarize(store, key: str, name: str, kind: str) -> str:
    """One line describing an artifact: shapes/dtypes, rows/columns, sizes."""
    try:
        v = read_output(store, key, name, kind)
    except Exception as e:  # a summary never fails the command
        return f"unreadable ({type(e).__name__}: {e})"
    if kind == "array":
        return f"array shape={tuple(v.shape)} dtype={v.dtype} chunks={tuple(v.chunks)}"
    if kind == "arrays":
        return "arrays " + ", ".join(f"{k}: {tuple(a.shape)} {a.dtype}" for k, a in v.items())
    if kind == "table":
        md = {k.decode(): val.decode()[:40] for k, val in (v.schema.metadata or {}).items() if k.startswith(b"gscd.")}
        return f"table rows={v.num_rows} columns=[{', '.join(f'{f.name}:{f.type}' for f in v.schema)}] meta={md}"
    if kind == "json":
        text = json.dumps(v)
        head = list(v)[:8] if isinstance(v, dict) else f"list[{len(v)}]" if isinstance(v, list) else type(v).__name__
        return f"json {len(text)} bytes, keys={head}"
    if kind == "dir":
        files = [p for p in Path(v).rglob("*") if p.is_file()]
        return f"dir {len(files)} files, {sum(p.stat().st_size for p in files)} bytes"
    return kind
