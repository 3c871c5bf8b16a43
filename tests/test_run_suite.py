"""The parallel suite runner (``tests/run_suite.py``, ``make test``): every module in exactly one shard, balanced,
and one exit status for all shards."""

from __future__ import annotations

from pathlib import Path

import pytest

import conftest
import run_suite


def test_every_module_lands_in_exactly_one_shard():
    modules = sorted(p.name for p in Path(__file__).parent.glob("test_*.py"))
    for n in (1, 2, 3):
        owner = conftest.shard_of_modules(modules, n)
        assert sorted(owner) == modules and set(owner.values()) <= set(range(n))
        load = [sum(conftest.MODULE_SECONDS.get(m, conftest._DEFAULT_SECONDS) for m in modules if owner[m] == i)
                for i in range(n)]
        # greedy largest-first: no shard exceeds the lightest by more than the largest module
        assert max(load) - min(load) <= max(conftest.MODULE_SECONDS.values()), load
    assert set(conftest.shard_of_modules(modules, 2).values()) == {0, 1}


def test_shard_spec_is_checked():
    assert conftest.parse_shard("1/2") == (1, 2)
    for bad in ("2/2", "x", "1/0", "-1/2"):
        with pytest.raises(pytest.UsageError, match="TTSA3R_TEST_SHARD"):
            conftest.parse_shard(bad)


def test_exit_status_of_the_shards():
    assert run_suite.combined_status([0, 0]) == 0
    assert run_suite.combined_status([0, 5]) == 0          # one shard had nothing selected
    assert run_suite.combined_status([5, 5]) == 5
    assert run_suite.combined_status([0, 1]) == 1          # a failure in any shard fails the run
    assert run_suite.combined_status([2, 1]) == 2


def test_jobs_from_the_environment(monkeypatch):
    monkeypatch.setenv("TTSA3R_TEST_JOBS", "3")
    assert run_suite.jobs() == 3
    monkeypatch.setenv("TTSA3R_TEST_JOBS", "zero")
    with pytest.raises(SystemExit, match="TTSA3R_TEST_JOBS"):
        run_suite.jobs()


def test_progress_reads_the_last_percentage(tmp_path):
    log = tmp_path / "shard0.log"
    assert run_suite.progress(log) == "0 tests done"
    log.write_text("..s.... [ 13%]\n....F.. [ 26%]\nsynthetic render 128x128: 2191 frames/min\n...")
    assert run_suite.progress(log) == "17 tests done (26%)"
