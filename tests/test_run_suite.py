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


def test_suite_time_limit_from_the_environment(monkeypatch):
    monkeypatch.delenv("TTSA3R_SUITE_TIMEOUT_MIN", raising=False)
    assert run_suite.timeout_minutes() == run_suite.DEFAULT_TIMEOUT_MIN == 75.0
    monkeypatch.setenv("TTSA3R_SUITE_TIMEOUT_MIN", "0.5")
    assert run_suite.timeout_minutes() == 0.5
    for bad in ("0", "-3", "soon", "nan"):
        monkeypatch.setenv("TTSA3R_SUITE_TIMEOUT_MIN", bad)
        with pytest.raises(SystemExit, match="TTSA3R_SUITE_TIMEOUT_MIN"):
            run_suite.timeout_minutes()


def _hanging_module(tmp_path, ignore_sigint: bool) -> Path:
    mod = tmp_path / "test_hangs.py"
    mod.write_text(
        "import signal, time\n\n\n"
        "def test_quick():\n    pass\n\n\n"
        "def test_hangs():\n"
        + ("    signal.signal(signal.SIGINT, signal.SIG_IGN)\n" if ignore_sigint else "")
        + "    time.sleep(600)\n")
    return mod


def test_a_hung_shard_is_interrupted_and_reported(tmp_path, monkeypatch, capfd):
    """Past the suite's limit each running shard gets SIGINT: pytest's report of where it stood is printed, with
    the stacks faulthandler printed for a test past faulthandler_timeout, and the run fails with 124."""
    import time

    mod = _hanging_module(tmp_path, ignore_sigint=False)
    monkeypatch.setenv("TTSA3R_TEST_JOBS", "2")
    monkeypatch.setenv("TTSA3R_SUITE_TIMEOUT_MIN", str(6 / 60))
    start = time.monotonic()
    # outside tests/: no project conftest (each shard runs the whole module) and no project ini
    rc = run_suite.main([str(mod), "-p", "no:cacheprovider", "-o", "faulthandler_timeout=2"])
    took = time.monotonic() - start
    out = capfd.readouterr().out
    assert rc == run_suite.TIMED_OUT == 124
    assert took < 40, took  # not the test's 600 s
    for i in (0, 1):
        assert f"shard {i} still running after the suite's limit" in out
        assert f"shard {i}/2: exit 2" in out  # pytest's status for an interrupted session
    assert out.count("(stopped: the suite's time limit)") == 4  # each shard's header and summary entry
    assert out.count("KeyboardInterrupt") >= 2 and "test_hangs.py:9: KeyboardInterrupt" in out  # where each stood
    assert out.count("Timeout (0:00:02)!") >= 2 and "in test_hangs" in out  # faulthandler's stacks
    assert "-> exit 124" in out


def test_a_shard_deaf_to_sigint_is_killed(tmp_path, monkeypatch, capfd):
    import time

    mod = _hanging_module(tmp_path, ignore_sigint=True)
    monkeypatch.setenv("TTSA3R_TEST_JOBS", "2")
    monkeypatch.setenv("TTSA3R_SUITE_TIMEOUT_MIN", str(6 / 60))
    monkeypatch.setattr(run_suite, "GRACE_S", 3.0)
    start = time.monotonic()
    rc = run_suite.main([str(mod), "-p", "no:cacheprovider"])
    took = time.monotonic() - start
    out = capfd.readouterr().out
    assert rc == 124 and took < 40, (rc, took)
    assert out.count("exit -9") == 4, out  # SIGKILL: each shard's header and summary entry
