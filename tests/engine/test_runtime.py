import pytest

from gscd.runtime import available_cores, torch_threads


def test_torch_threads_reads_the_environment(monkeypatch):
    monkeypatch.setenv("GSCD_TORCH_THREADS", "3")
    assert torch_threads() == 3
    monkeypatch.setenv("GSCD_TORCH_THREADS", "auto")
    assert torch_threads() == min(8, available_cores())
    monkeypatch.delenv("GSCD_TORCH_THREADS")
    assert torch_threads() == 1  # the default: reproducible training


@pytest.mark.parametrize("raw", ["0", "-2", "two", "1.5"])
def test_torch_threads_rejects_bad_values(monkeypatch, raw):
    monkeypatch.setenv("GSCD_TORCH_THREADS", raw)
    with pytest.raises(ValueError, match="GSCD_TORCH_THREADS"):
        torch_threads()


def test_tune_allocator_runs_once_and_can_be_switched_off(monkeypatch):
    import sys

    from gscd import runtime

    monkeypatch.setattr(runtime, "_allocator_tuned", None)
    monkeypatch.setenv("GSCD_MALLOC_TUNE", "0")
    assert runtime.tune_allocator() is False
    monkeypatch.setattr(runtime, "_allocator_tuned", None)
    monkeypatch.setenv("GSCD_MALLOC_TUNE", "1")
    tuned = runtime.tune_allocator()
    if sys.platform.startswith("linux"):
        import platform

        assert tuned is (platform.libc_ver()[0] == "glibc")
    monkeypatch.setenv("GSCD_MALLOC_TUNE", "0")
    assert runtime.tune_allocator() is tuned  # decided once per process
