"""Multi-process behaviour: a SIGKILLed build, two concurrent runs, the dask executor."""

import json
import os
import signal
import subprocess
import time

import pytest
from helpers import REPO, SLEEPY, TOY, counts, gscd_cmd, make_scene, run_gscd, subprocess_env

from gscd.engine import run_dag
from gscd.engine.store import Store


def test_killed_build_publishes_nothing_and_next_run_completes(tmp_path):
    scene, cache = make_scene(tmp_path / "sc"), tmp_path / "cache"
    started, counter = tmp_path / "started", tmp_path / "counter"
    env = subprocess_env(GSCD_TOY_STARTED=started, GSCD_TOY_SLEEP=60, GSCD_TOY_COUNTER=counter)
    proc = subprocess.Popen(gscd_cmd("dag", "run", "--scene", scene, "--workflow", SLEEPY, "--cache", cache),
                            env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while not started.exists():
            assert proc.poll() is None and time.time() < deadline, "sleeper never started"
            time.sleep(0.05)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    store = Store(str(cache))
    assert [store.manifest(k)["stage"] for k in store.keys()] == ["src"]  # sleeper published nothing
    assert store.ref_get("sc", "sleeper") is None
    r = run_gscd("dag", "run", "--scene", scene, "--workflow", SLEEPY, "--cache", cache, "--report", tmp_path / "r.json",
                 env=subprocess_env(GSCD_TOY_SLEEP=0, GSCD_TOY_COUNTER=counter), timeout=60)
    assert r.returncode == 0, r.stderr
    assert [x["status"] for x in json.loads((tmp_path / "r.json").read_text())] == ["hit", "ran"]
    assert counts(counter) == {"src": 1, "sleeper": 2}


def test_two_concurrent_runs_build_each_stage_once(tmp_path):
    scene, cache, counter = make_scene(tmp_path / "sc"), tmp_path / "cache", tmp_path / "counter"
    env = subprocess_env(GSCD_TOY_SLEEP=1.0, GSCD_TOY_COUNTER=counter)
    procs = [subprocess.Popen(gscd_cmd("dag", "run", "--scene", scene, "--workflow", SLEEPY, "--cache", cache,
                                       "--report", tmp_path / f"r{i}.json"), env=env, cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE) for i in range(2)]
    for p in procs:
        assert p.wait(timeout=120) == 0, p.stderr.read()
    reports = [json.loads((tmp_path / f"r{i}.json").read_text()) for i in range(2)]
    assert [x["key"] for x in reports[0]] == [x["key"] for x in reports[1]]
    assert counts(counter) == {"src": 1, "sleeper": 1}
    assert len(Store(str(cache)).keys()) == 2


@pytest.mark.parametrize("store", ["local", "memory"])
def test_dask_executor_matches_local(tmp_path, store):
    scene = make_scene(tmp_path / "sc")
    local = run_dag(str(scene), workflow=TOY, cache=str(tmp_path / "local"))
    cache = str(tmp_path / "dask") if store == "local" else f"memory://dask-{tmp_path.name}"
    dasked = run_dag(str(scene), workflow=TOY, cache=cache, executor="dask", jobs=2)
    assert [(r.stage, r.status) for r in dasked] == [(r.stage, "ran") for r in local]
    assert [r.key for r in dasked] == [r.key for r in local]
    a, b = Store(str(tmp_path / "local")), Store(cache)
    for r in local:
        assert {o: v["digest"] for o, v in a.manifest(r.key)["outputs"].items()} == \
               {o: v["digest"] for o, v in b.manifest(r.key)["outputs"].items()}
    again = run_dag(str(scene), workflow=TOY, cache=cache, executor="dask")
    assert {r.status for r in again} == {"hit"}
