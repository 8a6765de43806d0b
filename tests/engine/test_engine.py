"""Engine behaviour on the toy DAG src -> double -> clip -> evaluate (in-process runs)."""

import numpy as np
import pytest
from helpers import TOY, counts, make_scene

from gscd.engine import REGISTRY, InputError, run_dag
from gscd.engine.runner import Engine
from gscd.engine.store import Store
from gscd.engine.workflow import load_pipeline, resolve_scene


@pytest.fixture
def scene(tmp_path):
    return make_scene(tmp_path / "scene_a")


@pytest.fixture
def counter(tmp_path, monkeypatch):
    path = tmp_path / "counter.txt"
    monkeypatch.setenv("GSCD_TOY_COUNTER", str(path))
    return path


def statuses(results):
    return {r.stage: r.status for r in results}


def run(scene, cache, **kw):
    return run_dag(str(scene), workflow=TOY, cache=str(cache), **kw)


@pytest.mark.parametrize("store", ["local", "memory"])
def test_identical_rerun_executes_nothing(scene, counter, tmp_path, store):
    cache = tmp_path / "cache" if store == "local" else f"memory://t-{tmp_path.name}"
    first = run(scene, cache)
    assert statuses(first) == {"src": "ran", "double": "ran", "clip": "ran", "evaluate": "ran"}
    second = run(scene, cache)
    assert set(statuses(second).values()) == {"hit"}
    assert [r.key for r in first] == [r.key for r in second]
    assert counts(counter) == {"src": 1, "double": 1, "clip": 1, "evaluate": 1}


def test_local_and_memory_stores_agree(scene, tmp_path):
    a = run(scene, tmp_path / "cache")
    b = run(scene, f"memory://agree-{tmp_path.name}")
    assert [r.key for r in a] == [r.key for r in b]


def test_param_change_reruns_stage_and_dependents_only(scene, counter, tmp_path):
    cache = tmp_path / "cache"
    run(scene, cache)
    res = run(scene, cache, sets=["double.factor=3"])
    assert statuses(res) == {"src": "hit", "double": "ran", "clip": "ran", "evaluate": "ran"}
    assert "param factor: 2 -> 3" in next(r.reason for r in res if r.stage == "double")
    store = Store(str(cache))
    ev = next(r for r in res if r.stage == "evaluate")
    from gscd.engine.artifacts import read_output

    assert read_output(store, ev.key, "summary", "json")["total"] == pytest.approx(3 * 20 * (1 + 2 + 3))


def test_early_cutoff_and_numeric_coercion(scene, counter, tmp_path):
    cache = tmp_path / "cache"
    base = run(scene, cache)
    # clip.high 500 > max value 12: clip reruns, its output is byte-identical, evaluate is a hit
    res = run(scene, cache, sets=["clip.high=500"])
    assert statuses(res) == {"src": "hit", "double": "hit", "clip": "ran", "evaluate": "hit"}
    assert res[-1].key == base[-1].key
    # 1000 (int) and the workflow's 1000.0 are the same param value -> same key
    assert set(statuses(run(scene, cache, sets=["clip.high=1000"])).values()) == {"hit"}
    assert counts(counter)["evaluate"] == 1


def test_version_bump_reruns(scene, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    run(scene, cache)
    import toystages  # noqa: F401 - registered by the first run

    monkeypatch.setattr(REGISTRY["double"], "version", "2")
    res = run(scene, cache)
    assert statuses(res)["double"] == "ran" and "version 1 -> 2" in res[1].reason
    assert statuses(res)["src"] == "hit"


def test_env_fact_enters_key(scene, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    run(scene, cache)
    monkeypatch.setenv("GSCD_TOY_FACT", "b")
    res = run(scene, cache)
    assert statuses(res)["src"] == "ran" and "env toy_fact: a -> b" in res[0].reason


def test_scene_content_change_reruns(scene, tmp_path):
    cache = tmp_path / "cache"
    run(scene, cache)
    (scene / "values.txt").write_text("1\n2\n4\n")
    assert statuses(run(scene, cache))["src"] == "ran"


def test_code_drift_warning_and_strict_code(scene, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    run(scene, cache)
    monkeypatch.setattr(REGISTRY["clip"], "_fingerprint", "0" * 32)
    pl = load_pipeline(TOY, resolve_scene(str(scene)))
    rows = {r[0]: r for r in Engine(pl, Store(str(cache)), quiet=True).status()}
    assert rows["clip"][1] == "cached" and "code changed" in rows["clip"][2]
    assert rows["src"][2] == ""
    res = run(scene, cache, strict_code=True)
    assert set(statuses(res).values()) == {"ran"}


def test_stage_failure_caches_nothing(scene, tmp_path):
    cache = tmp_path / "cache"
    res = run(scene, cache, sets=["clip.mode=fail"])
    assert statuses(res) == {"src": "ran", "double": "ran", "clip": "failed", "evaluate": "skipped"}
    assert "RuntimeError: clip asked to fail" in res[2].reason and not res[2].input_error
    assert len(Store(str(cache)).keys()) == 2


def test_until_only_and_force(scene, counter, tmp_path):
    cache = tmp_path / "cache"
    res = run(scene, cache, until="double")
    assert statuses(res) == {"src": "ran", "double": "ran", "clip": "skipped", "evaluate": "skipped"}
    res = run(scene, cache, only="clip")
    assert statuses(res) == {"src": "hit", "double": "hit", "clip": "ran", "evaluate": "skipped"}
    res = run(scene, cache, force=["double"])
    assert statuses(res) == {"src": "hit", "double": "ran", "clip": "hit", "evaluate": "ran"}
    assert counts(counter)["double"] == 2


def test_parallel_jobs_same_keys(scene, tmp_path):
    a = run(scene, tmp_path / "c1")
    b = run(scene, tmp_path / "c2", jobs=3)
    assert [r.key for r in a] == [r.key for r in b]


def test_synth_scene_feeds_scene_inputs(tmp_path, monkeypatch):
    wf_dir = tmp_path / "wf"
    (wf_dir / "scenes").mkdir(parents=True)
    (wf_dir / "scenes" / "fake.toml").write_text("[synth]\nn = 4\n\n[params.double]\nfactor = 5\n")
    wf = wf_dir / "cd.toml"
    wf.write_text(TOY.read_text() + '\n[stages.synth]\nmodule = "toystages"\n')
    monkeypatch.setenv("GSCD_WORKFLOWS", str(wf_dir))
    cache = tmp_path / "cache"
    res = run_dag("fake", cache=str(cache), sets=["clip.high=7"])
    st = statuses(res)
    assert st["synth"] == "ran" and st["evaluate"] == "ran"
    from gscd.engine.artifacts import read_output

    arr = np.asarray(read_output(Store(str(cache)), res[[r.stage for r in res].index("clip")].key, "out", "array"))
    assert arr.shape == (4, 4, 5) and arr.max() == 7 and arr.min() == 5  # values 1..4, x5, clipped at 7
    res2 = run_dag("fake", cache=str(cache), sets=["synth.n=5"])
    assert statuses(res2)["src"] == "ran"


def test_bad_input_raises_and_writes_nothing(scene, tmp_path):
    cache = tmp_path / "cache"
    for kw, msg in [(dict(sets=["nope.x=1"]), "unknown stage 'nope'"),
                    (dict(sets=["double.nope=1"]), "unknown param 'nope'"),
                    (dict(sets=["double.factor=abc"]), "double.factor: expected an int"),
                    (dict(sets=["double.factor=2.5"]), "double.factor: expected an int"),
                    (dict(until="nope"), "--until nope: unknown stage")]:
        with pytest.raises(InputError, match=msg.replace(".", r"\.")):
            run(scene, cache, **kw)
    assert not cache.exists() or Store(str(cache)).keys() == []


def test_file_param_content_enters_key(scene, counter, tmp_path):
    """A FilePath param is keyed by the file's content: editing the file reruns, touching it does not."""
    cache = tmp_path / "cache"
    extra = tmp_path / "extra.txt"
    extra.write_text("a\nb\n")
    first = run(scene, cache, sets=[f"src.extra={extra}"])
    assert statuses(first)["src"] == "ran"
    import os

    os.utime(extra, ns=(1, 1))  # new mtime, same bytes: still a hit
    assert statuses(run(scene, cache, sets=[f"src.extra={extra}"]))["src"] == "hit"
    extra.write_text("a\nb\nc\n")
    res = run(scene, cache, sets=[f"src.extra={extra}"])
    assert statuses(res)["src"] == "ran" and "file extra content changed" in res[0].reason
    # relative paths resolve against the scene folder
    (scene / "rel.txt").write_text("x\n")
    assert statuses(run(scene, cache, sets=["src.extra=rel.txt"]))["src"] == "ran"


def test_optional_stage_runs_only_with_enable(scene, tmp_path):
    """`[workflow] optional` stages stay out of the DAG unless enabled (`--with`); their params and
    tables wait until then, and a `--set` for a disabled one says how to enable it."""
    wf = tmp_path / "opt.toml"
    wf.write_text(TOY.read_text().replace('stages = ["evaluate", "clip", "double", "src"]',
                                          'stages = ["evaluate", "clip", "src"]\noptional = ["double"]')
                  .replace('[stages.clip]\nmodule = "toystages"', '[stages.clip]\nmodule = "toystages"\n'
                           'inputs = { x = "src.arr" }'))
    cache = tmp_path / "cache"
    res = run_dag(str(scene), workflow=wf, cache=str(cache))
    assert "double" not in statuses(res)
    with pytest.raises(InputError, match="--with double"):
        run_dag(str(scene), workflow=wf, cache=str(cache), sets=["double.factor=3"])
    res = run_dag(str(scene), workflow=wf, cache=str(cache), enable=["double"], sets=["double.factor=3"])
    assert statuses(res)["double"] == "ran" and statuses(res)["clip"] == "hit"
    with pytest.raises(InputError, match="not an optional stage"):
        run_dag(str(scene), workflow=wf, cache=str(cache), enable=["nope"])


def test_params_info_takes_inherited_field_docs_from_the_base_that_declares_them():
    from stages.render_post import RenderPostParams
    from stages.render_pre import RenderPreParams
    from gscd.engine.spec import params_info

    base = {p.name: p.doc for p in params_info(RenderPostParams)}
    sub = {p.name: p.doc for p in params_info(RenderPreParams)}
    assert sub == base and sub["depth_max_scale"].startswith("Expected depth from the Gaussians")
