"""Shared test setup: one torch/BLAS thread (2-core machine shared by many), toy stage path."""

import os
import sys
from pathlib import Path

os.environ.setdefault("GSCD_TORCH_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")  # read by torch/BLAS at import: keep every test single-threaded

ENGINE_TESTS = Path(__file__).parent / "engine"
if str(ENGINE_TESTS) not in sys.path:
    sys.path.insert(0, str(ENGINE_TESTS))  # the toy stage module `toystages`


def pytest_configure(config):
    from gscd.runtime import configure_threads

    configure_threads()  # only sets torch threads when torch is already imported


def pytest_collection_finish(session):
    from gscd.runtime import configure_threads

    configure_threads()  # test modules imported during collection may have loaded torch
