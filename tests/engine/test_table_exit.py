"""Reading a table artifact must not leave the process aborting at exit."""

import subprocess
import sys

import pyarrow as pa
from helpers import subprocess_env

from gscd.engine.artifacts import write_output
from gscd.engine.store import Store

READ = """
import sys
from gscd.engine.artifacts import read_output
from gscd.engine.store import Store
rows = read_output(Store(sys.argv[1]), "k" * 32, "objects", "table").to_pylist()
assert len(rows) == 3, rows
"""


def test_reading_a_table_then_exiting_returns_zero(tmp_path):
    # pyarrow reading through an fsspec file object aborted at exit in about one run of four
    # ("terminate called without an active exception", rc 134) after `.to_pylist()`.
    store = Store(str(tmp_path / "cache"))
    entry = tmp_path / "cache" / store.entry_path("k" * 32)
    entry.mkdir(parents=True)
    table = pa.table({"id": [0, 1, 2], "class": ["moved", "removed", "inserted"], "dT": [[1.0] * 16] * 3})
    write_output("table", table, entry, "objects", {"gscd.stage": "t", "gscd.output": "objects"})
    codes = [subprocess.run([sys.executable, "-c", READ, str(tmp_path / "cache")], env=subprocess_env(),
                            capture_output=True, text=True) for _ in range(16)]
    assert all(c.returncode == 0 for c in codes), [(c.returncode, c.stderr[-300:]) for c in codes]
