"""3DGS PLY import/export: bit-exact round trip, layout of the INRIA reference, bad files."""

import numpy as np
import pytest

from gscd.splat.model import Gaussians
from gscd.splat.ply import read_ply, write_ply


def _random_arrays(n=57, degree=3, seed=0):
    rng = np.random.default_rng(seed)
    k = (degree + 1) ** 2
    return {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32),
        "log_scales": rng.normal(-3, 1, size=(n, 3)).astype(np.float32),
        "logit_opacities": rng.normal(size=n).astype(np.float32),
        "sh": rng.normal(size=(n, k, 3)).astype(np.float32),
    }


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_round_trip_is_bit_exact(tmp_path, degree):
    arrays = _random_arrays(degree=degree)
    path = write_ply(tmp_path / "m.ply", arrays)
    back = read_ply(path)
    assert set(back) == set(arrays)
    for key, value in arrays.items():
        assert back[key].dtype == np.float32 and back[key].shape == value.shape, key
        assert back[key].tobytes() == value.tobytes(), key
    # and through the Gaussians dataclass
    g = Gaussians.from_arrays(back)
    assert g.sh_degree == degree
    for key, value in g.to_arrays().items():
        assert value.tobytes() == arrays[key].tobytes(), key


def test_layout_matches_inria_save_ply(tmp_path):
    """Header order and the channel-major f_rest layout of the INRIA ``save_ply``."""
    arrays = _random_arrays(n=4, degree=1)
    path = write_ply(tmp_path / "m.ply", arrays)
    raw = path.read_bytes()
    header, body = raw.split(b"end_header\n", 1)
    props = [line.split()[-1].decode() for line in header.splitlines() if line.startswith(b"property")]
    assert props == (
        ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
        + [f"f_rest_{i}" for i in range(9)]
        + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    )
    assert b"format binary_little_endian 1.0" in header and b"element vertex 4" in header
    table = np.frombuffer(body, "<f4").reshape(4, len(props))
    sh = arrays["sh"]
    # INRIA: features_rest (N, K-1, 3) -> transpose(1, 2) -> (N, 3, K-1) -> flatten
    np.testing.assert_array_equal(table[:, 9:18], sh[:, 1:, :].transpose(0, 2, 1).reshape(4, 9))
    np.testing.assert_array_equal(table[:, 6:9], sh[:, 0, :])
    np.testing.assert_array_equal(table[:, 18], arrays["logit_opacities"])
    np.testing.assert_array_equal(table[:, 22:26], arrays["quats"])
    np.testing.assert_array_equal(table[:, 3:6], 0)


def test_reads_foreign_order_double_and_ascii(tmp_path):
    """A file with shuffled property order, an extra property and float64 reads the same."""
    arrays = _random_arrays(n=5, degree=0)
    names = ["opacity", "x", "y", "z", "extra", "rot_0", "rot_1", "rot_2", "rot_3",
             "f_dc_0", "f_dc_1", "f_dc_2", "scale_0", "scale_1", "scale_2"]
    cols = {
        "x": arrays["means"][:, 0], "y": arrays["means"][:, 1], "z": arrays["means"][:, 2],
        "opacity": arrays["logit_opacities"], "extra": np.arange(5.0),
        **{f"rot_{i}": arrays["quats"][:, i] for i in range(4)},
        **{f"f_dc_{i}": arrays["sh"][:, 0, i] for i in range(3)},
        **{f"scale_{i}": arrays["log_scales"][:, i] for i in range(3)},
    }
    table = np.stack([cols[n].astype(np.float64) for n in names], 1)
    header = "ply\nformat {fmt} 1.0\ncomment made by a test\nelement vertex 5\n" + "".join(
        f"property double {n}\n" for n in names) + "end_header\n"
    (tmp_path / "b.ply").write_bytes(header.format(fmt="binary_big_endian").encode() + table.astype(">f8").tobytes())
    body = "\n".join(" ".join(repr(float(v)) for v in row) for row in table) + "\n"
    (tmp_path / "a.ply").write_text(header.format(fmt="ascii") + body)
    for name in ("a.ply", "b.ply"):
        back = read_ply(tmp_path / name)
        for key, value in arrays.items():
            np.testing.assert_array_equal(back[key], value, err_msg=f"{name}:{key}")


def test_bad_files_name_the_problem(tmp_path):
    (tmp_path / "x.ply").write_bytes(b"not a ply\n")
    with pytest.raises(ValueError, match="not a PLY"):
        read_ply(tmp_path / "x.ply")
    arrays = _random_arrays(n=3, degree=0)
    path = write_ply(tmp_path / "t.ply", arrays)
    data = path.read_bytes()
    path.write_bytes(data[:-7])
    with pytest.raises(ValueError, match="truncated"):
        read_ply(path)
    path.write_bytes(data.replace(b"property float opacity\n", b"property float opacitx\n"))
    with pytest.raises(ValueError, match="opacity"):
        read_ply(path)
    with pytest.raises(ValueError, match="not found"):
        read_ply(tmp_path / "missing.ply")
