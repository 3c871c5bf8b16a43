"""Headless-browser screenshots of a served page (the viewer's tests, the README figures): Chromium with software
WebGL, a fresh profile and no network beyond the page, stopped whatever it does."""

from __future__ import annotations

import time
from pathlib import Path

__all__ = ["find_chromium", "screenshot", "png_complete", "run_browser"]


def find_chromium() -> str | None:
    """Path of a Chromium/Chrome executable on PATH (Debian's ``chromium`` first), or None."""
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def png_complete(path: Path) -> bool:
    """True when ``path`` holds a whole, decodable image (Chromium may still be writing it)."""
    from PIL import Image

    try:
        if path.stat().st_size == 0:
            return False
        with Image.open(path) as img:
            img.load()
        return True
    except (OSError, SyntaxError, ValueError):
        return False


def run_browser(cmd: list[str], png: Path, *, deadline_s: float, settle_s: float) -> tuple[int | None, str]:
    """Run ``cmd`` (headless Chromium writing ``png``) in its own process group; return (its exit code, or None
    when it had to be killed; the last lines of its stderr). Chromium with ``--virtual-time-budget`` on a page with
    an open websocket (the viewer's) sometimes writes the screenshot and then never exits: once a whole image has
    sat there for ``settle_s`` it counts as taken. Whatever of the group still runs at the end (the browser after
    ``deadline_s``, or its helper processes) is killed, so nothing is left behind."""
    import os
    import signal
    import subprocess
    import tempfile

    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
        )
        start, written_at = time.monotonic(), None
        try:
            while proc.poll() is None and time.monotonic() - start < deadline_s:
                if written_at is None and png_complete(png):
                    written_at = time.monotonic()
                if written_at is not None and time.monotonic() - written_at >= settle_s:
                    break
                time.sleep(0.1)
        finally:
            killed = proc.poll() is None
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            proc.wait()
        err.seek(0)
        tail = " ".join(err.read().decode("utf-8", "replace").strip().splitlines()[-3:])
    return (None if killed else proc.returncode), tail


def screenshot(
    url: str,
    path,
    *,
    size: tuple[int, int] = (1280, 800),
    wait_ms: int = 8000,
    browser: str | None = None,
    timeout: float = 30.0,
    blank_retries: int = 2,
    settle_s: float = 3.0,
) -> Path:
    """Open ``url`` in headless Chromium (software WebGL, no network beyond ``url``, a fresh profile) and save a
    PNG screenshot of ``size`` (width, height) to ``path`` after ``wait_ms`` of (virtual) time.

    A page that has not painted yet (every pixel the same colour: a busy machine can take longer than ``wait_ms``
    to load the viewer's scripts) is taken again, up to ``blank_retries`` times, each time waiting twice as long;
    the last image is kept whatever it shows. A browser that writes its image but does not exit is stopped
    ``settle_s`` after the image is whole; one that writes nothing within ``timeout`` seconds (plus the wait) is
    killed and tried again, on the same budget of attempts (Chromium 156 on the live viewer: 1 of 65 runs here hung
    without an image, the retry took 3 s; a normal shot takes 2.5-11 s). RuntimeError when no browser is found or
    no attempt wrote an image (``path`` is then left as it was)."""
    import tempfile

    from PIL import Image

    browser = browser or find_chromium()
    if browser is None:
        raise RuntimeError("no Chromium executable found (Debian: apt-get install chromium)")
    path = Path(path).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    failures, taken = [], False
    for attempt in range(int(blank_retries) + 1):
        wait = int(wait_ms) * 2**attempt
        # each attempt writes beside ``path`` and is moved there only once whole, so a failed attempt neither
        # leaves a partial file nor removes the image of an earlier (blank) one
        shot = path.with_name(f".{path.stem}.attempt{attempt}{path.suffix}")
        shot.unlink(missing_ok=True)
        with tempfile.TemporaryDirectory(prefix="ttsa3r-chromium-") as profile:
            cmd = [
                browser,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--enable-unsafe-swiftshader",
                "--disable-quic",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--hide-scrollbars",
                f"--user-data-dir={profile}",
                f"--window-size={int(size[0])},{int(size[1])}",
                f"--virtual-time-budget={wait}",
                f"--screenshot={shot}",
                url,
            ]
            deadline = float(timeout) + wait / 1000.0
            rc, tail = run_browser(cmd, shot, deadline_s=deadline, settle_s=float(settle_s))
        if not png_complete(shot):
            reason = f"exit {rc}" if rc is not None else f"no image after {deadline:.0f} s, killed"
            failures.append(f"attempt {attempt + 1}: {reason}: {tail}")
            shot.unlink(missing_ok=True)
            continue
        shot.replace(path)
        taken = True
        with Image.open(path) as img:
            blank = all(lo == hi for lo, hi in img.convert("RGB").getextrema())
        if not blank:
            break
    if not taken:
        raise RuntimeError(f"{browser} wrote no screenshot of {url}; " + " | ".join(failures))
    return path
