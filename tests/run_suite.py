"""Run the whole test suite as parallel pytest processes (``make test``): the suite is mostly XLA compiles, which
use about one core each, so on the 2-core CI machine two processes finish in less wall time than one.

    python tests/run_suite.py [pytest arguments]      # e.g. -m "not slow", -x, -k sweep

Each process runs whole test modules (``conftest.shard_of_modules``: module fixtures compile once) with its own
``--basetemp``; its output is printed when it ends (meanwhile a progress line every 2 minutes), then one line
per shard. The exit status is pytest's: 0 when every shard passed. ``TTSA3R_TEST_JOBS=N`` sets the number of
processes (default: 2, or 1 on a 1-core machine); 1 runs plain ``pytest``.

A hung test must not run into CI's own limit with nothing said: a shard still running after
``TTSA3R_SUITE_TIMEOUT_MIN`` minutes (default 75; CI allows 90) gets SIGINT, so pytest prints where it stood (the
interrupted test's traceback and its summary), then SIGKILL after ``GRACE_S``; its output is printed like any
other and the run fails (exit 124). Each single test that runs past ``faulthandler_timeout`` (pyproject.toml) has
the stacks of all its threads printed while it goes on. (``TTSA3R_TEST_JOBS=1``, plain pytest, has no limit.)
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HEARTBEAT_S = 120  # a line about the running shards this often
NO_TESTS = 5  # pytest's exit status when a shard collected nothing (e.g. every test of its modules deselected)
DEFAULT_TIMEOUT_MIN = 75.0  # CI gives the whole job 90 minutes
GRACE_S = 60.0  # after SIGINT, how long a shard may take to print its report before SIGKILL
TIMED_OUT = 124  # the run's exit status when a shard had to be stopped (as timeout(1))


def jobs() -> int:
    value = os.environ.get("TTSA3R_TEST_JOBS")
    if value:
        if not value.isdigit() or int(value) < 1:
            raise SystemExit(f"TTSA3R_TEST_JOBS must be a positive integer, got {value!r}")
        return int(value)
    return max(1, min(2, os.cpu_count() or 1))


def timeout_minutes() -> float:
    value = os.environ.get("TTSA3R_SUITE_TIMEOUT_MIN")
    if value is None or value == "":
        return DEFAULT_TIMEOUT_MIN
    try:
        minutes = float(value)
    except ValueError:
        minutes = -1.0
    if not minutes > 0:
        raise SystemExit(f"TTSA3R_SUITE_TIMEOUT_MIN must be a positive number of minutes, got {value!r}")
    return minutes


def combined_status(codes) -> int:
    """One exit status for the shards: the first failure's, else 0 when any shard ran tests, else NO_TESTS."""
    codes = list(codes)
    bad = [c for c in codes if c not in (0, NO_TESTS)]
    if bad:
        return bad[0]
    return 0 if 0 in codes else NO_TESTS


def progress(log_path: Path) -> str:
    """How far a shard is: the tests done so far (one character each on pytest ``-q``'s progress lines: ``.``,
    ``s``, ``F``, ``E``, ``x``, ``X``) and the last ``[ NN%]`` marker (printed at the end of each full line)."""
    text = log_path.read_text(errors="replace") if log_path.exists() else ""
    done = sum(len(re.sub(r"\s*\[\s*\d+%\]\s*$", "", line)) for line in text.splitlines()
               if re.fullmatch(r"[.sFExX]+(\s*\[\s*\d+%\])?\s*", line))
    marks = re.findall(r"\[\s*(\d+)%\]", text)
    return f"{done} tests done" + (f" ({marks[-1]}%)" if marks else "")


def main(argv) -> int:
    n = jobs()
    limit_s = 60.0 * timeout_minutes()
    base = [sys.executable, "-m", "pytest", "-q", *argv]
    if n == 1:
        return subprocess.call(base, cwd=ROOT)
    with tempfile.TemporaryDirectory(prefix="ttsa3r_suite_") as tmp:
        procs = []
        t0 = time.monotonic()
        for i in range(n):
            log = open(Path(tmp) / f"shard{i}.log", "w+")
            env = dict(os.environ, TTSA3R_TEST_SHARD=f"{i}/{n}")
            cmd = base + [f"--basetemp={Path(tmp) / f'tmp{i}'}"]
            procs.append((i, subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT), log))
        print(f"test suite: {n} pytest processes (TTSA3R_TEST_JOBS), whole modules each; output follows as each "
              f"ends", flush=True)
        codes, summary, stopped = {}, [], {}
        last_beat = time.monotonic()
        try:
            pending = list(procs)
            while pending:
                elapsed = time.monotonic() - t0
                for i, proc, _ in pending:
                    if proc.poll() is None and i not in stopped and elapsed >= limit_s:
                        print(f"[{elapsed / 60:.0f} min] shard {i} still running after the suite's limit of "
                              f"{limit_s / 60:g} min (TTSA3R_SUITE_TIMEOUT_MIN): interrupting it", flush=True)
                        proc.send_signal(signal.SIGINT)
                        stopped[i] = time.monotonic()
                    elif i in stopped and proc.poll() is None and time.monotonic() - stopped[i] >= GRACE_S:
                        proc.kill()
                if time.monotonic() - last_beat >= HEARTBEAT_S:  # so a quiet CI log shows the run is alive
                    last_beat = time.monotonic()
                    done = ", ".join(f"shard {i}: {progress(Path(log.name))}" for i, _, log in pending)
                    print(f"[{(last_beat - t0) / 60:.0f} min] running: {done}", flush=True)
                for entry in list(pending):
                    i, proc, log = entry
                    if proc.poll() is None:
                        continue
                    pending.remove(entry)
                    minutes = (time.monotonic() - t0) / 60
                    log.seek(0)
                    how = " (stopped: the suite's time limit)" if i in stopped else ""
                    print(f"\n========== shard {i}/{n}: exit {proc.returncode} after {minutes:.1f} min{how} "
                          f"==========", flush=True)
                    sys.stdout.write(log.read())
                    sys.stdout.flush()
                    log.close()
                    codes[i] = TIMED_OUT if i in stopped else proc.returncode
                    summary.append(f"shard {i}/{n}: exit {proc.returncode}, {minutes:.1f} min{how}")
                time.sleep(1.0)
        except KeyboardInterrupt:
            for _, proc, _ in procs:
                proc.terminate()
            for _, proc, _ in procs:
                proc.wait()
            print("\ntest suite: interrupted", flush=True)
            return 130
    status = combined_status(codes[i] for i in sorted(codes))
    print("\n" + "; ".join(summary) + f" -> exit {status}", flush=True)
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
