"""Import and export of the standard 3DGS PLY layout (the INRIA reference code's ``save_ply``,
read by common splat viewers), with numpy only.

One ``vertex`` element, binary little endian, float32 properties in this order:
``x y z nx ny nz f_dc_0..2 f_rest_0..(3(K-1)-1) opacity scale_0..2 rot_0..3`` where
- ``f_dc_c`` = ``sh[:, 0, c]``; ``f_rest`` is channel-major: ``f_rest_{c(K-1)+j}`` = ``sh[:, 1+j, c]``
  (INRIA stores features_rest transposed to (N, 3, K-1) before flattening);
- ``opacity`` is the logit, ``scale_*`` the log scales, ``rot_*`` the quaternion w, x, y, z;
- normals are written as zeros and ignored on read.

Reading accepts any property order, extra properties, ascii / big endian files and float64 or
integer property types; the SH degree is inferred from the number of ``f_rest_*`` properties.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from gscd.splat.model import ARRAY_KEYS, sh_degree_from_bases

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _property_names(k: int) -> list[str]:
    rest = [f"f_rest_{i}" for i in range(3 * (k - 1))]
    return (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + rest
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )


def arrays_to_vertex_table(arrays) -> tuple[list[str], np.ndarray]:
    """`model` arrays -> (property names, (N, P) float32 table in the 3DGS PLY order)."""
    missing = [k for k in ARRAY_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"model arrays: missing key(s) {missing}; expected {list(ARRAY_KEYS)}")
    means = np.asarray(arrays["means"], np.float32)
    n = means.shape[0]
    sh = np.asarray(arrays["sh"], np.float32)
    if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3:
        raise ValueError(f"model arrays: sh must be ({n}, K, 3), got {sh.shape}")
    k = sh.shape[1]
    sh_degree_from_bases(k)
    cols = [
        means.reshape(n, 3),
        np.zeros((n, 3), np.float32),
        sh[:, 0, :],
        np.ascontiguousarray(sh[:, 1:, :].transpose(0, 2, 1)).reshape(n, 3 * (k - 1)),
        np.asarray(arrays["logit_opacities"], np.float32).reshape(n, 1),
        np.asarray(arrays["log_scales"], np.float32).reshape(n, 3),
        np.asarray(arrays["quats"], np.float32).reshape(n, 4),
    ]
    return _property_names(k), np.concatenate(cols, axis=1)


def write_ply(path, arrays) -> Path:
    """Write `model` arrays (``means (N,3)``, ``quats (N,4)`` wxyz, ``log_scales (N,3)``,
    ``logit_opacities (N,)``, ``sh (N,K,3)``) as a binary little-endian 3DGS PLY. Returns the path."""
    names, table = arrays_to_vertex_table(arrays)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {table.shape[0]}"]
    header += [f"property float {name}" for name in names]
    header += ["end_header"]
    path = Path(path)
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(table.astype("<f4", copy=False).tobytes())
    return path


def _parse_header(f, path) -> tuple[str, list[tuple[str, int, list[tuple[str, str]]]]]:
    first = f.readline()
    if first.strip() != b"ply":
        raise ValueError(f"{path}: not a PLY file (first line {first[:20]!r}, expected 'ply')")
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    while True:
        line = f.readline()
        if not line:
            raise ValueError(f"{path}: PLY header has no 'end_header'")
        words = line.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property before any element")
            if words[1] == "list":
                raise ValueError(f"{path}: PLY list property '{words[-1]}' is not supported in a 3DGS file")
            if words[1] not in _PLY_TYPES:
                raise ValueError(f"{path}: PLY property type '{words[1]}' unknown")
            elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise ValueError(f"{path}: PLY format {fmt!r} unknown")
    return fmt, elements


def read_ply(path) -> dict[str, np.ndarray]:
    """Read a 3DGS PLY into `model` arrays (float32). Raises ValueError naming the file and the
    missing/invalid property."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: PLY file not found")
    with open(path, "rb") as f:
        fmt, elements = _parse_header(f, path)
        if not elements or elements[0][0] != "vertex":
            raise ValueError(f"{path}: expected the first PLY element to be 'vertex'")
        _, n, props = elements[0]
        endian = ">" if fmt == "binary_big_endian" else "<"
        dtype = np.dtype([(name, endian + t) for name, t in props])
        if fmt == "ascii":
            data = np.loadtxt(f, dtype=np.float64, max_rows=n, ndmin=2)
            if data.shape != (n, len(props)):
                raise ValueError(f"{path}: ascii PLY has {data.shape} values, expected ({n}, {len(props)})")
            table = {name: data[:, i] for i, (name, _) in enumerate(props)}
        else:
            buf = f.read(n * dtype.itemsize)
            if len(buf) != n * dtype.itemsize:
                raise ValueError(f"{path}: truncated PLY body ({len(buf)} of {n * dtype.itemsize} bytes)")
            rec = np.frombuffer(buf, dtype=dtype, count=n)
            table = {name: rec[name] for name, _ in props}
    return vertex_table_to_arrays(table, str(path))


def vertex_table_to_arrays(table: dict[str, np.ndarray], what: str = "PLY") -> dict[str, np.ndarray]:
    """Per-property columns (name -> (N,)) -> `model` arrays; inverse of `arrays_to_vertex_table`."""
    def cols(names):
        missing = [c for c in names if c not in table]
        if missing:
            raise ValueError(f"{what}: missing 3DGS vertex propert{'y' if len(missing) == 1 else 'ies'} {missing}")
        return np.stack([np.asarray(table[c], np.float32) for c in names], axis=1)

    n_rest = sum(1 for c in table if re.fullmatch(r"f_rest_\d+", c))
    if n_rest % 3:
        raise ValueError(f"{what}: {n_rest} f_rest_* properties is not a multiple of 3")
    k = n_rest // 3 + 1
    sh_degree_from_bases(k)
    dc = cols(["f_dc_0", "f_dc_1", "f_dc_2"])
    if n_rest:
        rest = cols([f"f_rest_{i}" for i in range(n_rest)]).reshape(-1, 3, k - 1).transpose(0, 2, 1)
    else:
        rest = np.zeros((dc.shape[0], 0, 3), np.float32)
    arrays = {
        "means": cols(["x", "y", "z"]),
        "quats": cols(["rot_0", "rot_1", "rot_2", "rot_3"]),
        "log_scales": cols(["scale_0", "scale_1", "scale_2"]),
        "logit_opacities": cols(["opacity"])[:, 0],
        "sh": np.concatenate([dc[:, None, :], rest], axis=1),
    }
    return {key: np.ascontiguousarray(v, dtype=np.float32) for key, v in arrays.items()}
