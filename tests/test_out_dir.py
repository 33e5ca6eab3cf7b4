"""The output directory as a shared resource (issue 28, item 3): one process per ``--out`` (a
kernel lock a killed process cannot leave stuck), and a read-only or full disk gives one line
naming the path, a non-zero exit, and no complete-looking output.

The CLI checks run ``qftjax fuzzy-surface`` (the cheapest command with an ``--out``: a few
seconds, output replaced atomically); the lock itself is the same for every command
(:mod:`experiments.out_lock`, taken in :func:`experiments.cli.main`). A real full or read-only
disk is a small tmpfs in a private mount namespace (``unshare``), skipped where that is not
allowed; the in-process variants simulate the OS errors."""
from __future__ import annotations

import builtins
import errno
import io
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments.cli import build_parser, main
from experiments.out_lock import hold, lock_path
from qftjax.errors import QFTInputError
from _procs import wait_for

ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}
CLI = [sys.executable, "-m", "experiments.cli"]
SURFACE = ["fuzzy-surface", "--points", "5", "--out"]
SURFACE_FILES = {"config.json", *(f"fuzzy_{a}{s}" for a in "xyz" for s in (".json", "_surface.csv", "_surface.png"))}


def _last_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines, "no message"
    return lines[-1]


def _leftovers(parent: Path) -> list[str]:
    """What a command left in ``parent`` (the output, temporary directories, lock files)."""
    return sorted(p.name for p in parent.iterdir()) if parent.exists() else []


# ------------------------------------------------------------------------------- the lock
def test_second_process_refused_while_the_first_holds_out_then_accepted_after_sigkill(tmp_path):
    out = tmp_path / "runs" / "surface"
    lock = lock_path(out)
    # the first process locks --out and is held there by the test hook (before any work)
    first = subprocess.Popen([*CLI, *SURFACE, str(out)], env={**ENV, "QFTJAX_TEST_PAUSE_HOLDING_OUT": "60"},
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        held = wait_for(lambda: lock.is_file() and lock.read_text().strip() == str(first.pid)
                         or first.poll() is not None, 120)
        assert held and first.poll() is None, "the first process did not take the lock"
        t0 = time.monotonic()
        second = subprocess.run([*CLI, *SURFACE, str(out)], env=ENV, capture_output=True, text=True, timeout=120)
        waited = time.monotonic() - t0
        assert second.returncode == 2, second.stderr[-2000:]
        last = _last_line(second.stderr)
        assert "Traceback" not in second.stderr
        assert last.startswith(f"qftjax fuzzy-surface: error: --out: got '{out}'; "), last
        assert f"PID {first.pid}" in last and str(lock) in last, last
        assert waited < 60, f"refused only after {waited:.0f} s (it must not wait for the lock)"
        assert not out.exists() and first.poll() is None
    finally:
        first.send_signal(signal.SIGKILL)
        first.communicate(timeout=60)
    assert first.returncode == -signal.SIGKILL
    # the kernel released the lock with the killed process: a new run is accepted and completes
    third = subprocess.run([*CLI, *SURFACE, str(out)], env=ENV, capture_output=True, text=True, timeout=300)
    assert third.returncode == 0, third.stderr[-2000:]
    assert {p.name for p in out.iterdir()} == SURFACE_FILES
    assert not lock.exists(), "the lock file outlived its process"
    assert _leftovers(out.parent) == ["surface"]


def test_lock_helper_refuses_a_second_holder_and_cleans_up(tmp_path):
    out = tmp_path / "a" / "b" / "out"
    with hold(out) as path:
        assert path == lock_path(out) and path.read_text() == f"{os.getpid()}\n"
        with pytest.raises(QFTInputError) as e:
            with hold(str(tmp_path / "a" / "b" / "." / "out")):      # the same directory, spelt differently
                pass
        assert e.value.field == "--out" and f"PID {os.getpid()}" in e.value.allowed
        with hold(tmp_path / "a" / "b" / "other"):                    # another directory: its own lock
            pass
    assert not (tmp_path / "a").exists(), "the parents made for the lock file were left behind"
    with hold(out):                                                   # released: taken again
        pass


def test_lock_held_by_a_killed_process_is_not_stuck(tmp_path):
    out = tmp_path / "out"
    code = ("import sys, time; from experiments.out_lock import hold\n"
            f"with hold({str(out)!r}):\n    print('held', flush=True); time.sleep(60)\n")
    p = subprocess.Popen([sys.executable, "-c", code], env=ENV, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(QFTInputError) as e:
            with hold(out):
                pass
        assert f"PID {p.pid}" in e.value.allowed
    finally:
        p.kill()
        p.wait(timeout=30)
    assert lock_path(out).exists()            # SIGKILL: no clean-up ran, the file stays, unlocked
    with hold(out) as path:
        assert path.read_text() == f"{os.getpid()}\n"


def test_every_command_with_out_locks_it_but_bench():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    with_out = {name for name, p in sub.choices.items() if any(a.dest == "out" for a in p._actions)}
    assert {"design", "tune", "certify", "run", "sweep", "simulate", "retune", "fuzzy-surface"} <= with_out
    for name in with_out:
        assert sub.choices[name].get_default("_lock_out") is (name != "bench"), name


# ----------------------------------------------------------------------- read-only, full disk
def _simulate_os_error(monkeypatch, root: Path, err: int, quota: int | None = None):
    """OS errors ``err`` for writes under ``root``: every create (``quota`` None: a read-only
    location), or once more than ``quota`` bytes were written (a disk that fills up; the error
    comes from write() and names no file, as the kernel's does)."""
    root = str(root)
    under = lambda p: os.path.abspath(os.fspath(p)).startswith(root + os.sep)  # noqa: E731
    writing = lambda mode: any(c in mode for c in "wax+")  # noqa: E731
    real_open, real_os_open, real_mkdir = builtins.open, os.open, os.mkdir
    written = [0]

    class Full:
        def __init__(self, f):
            self._f = f

        def write(self, data):
            written[0] += len(data)
            if written[0] > quota:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self._f.write(data)

        def __getattr__(self, name):
            return getattr(self._f, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._f.close()

        def __iter__(self):
            return iter(self._f)

    def fake_open(file, mode="r", *args, **kwargs):
        if isinstance(file, int) or not under(file) or not writing(mode):
            return real_open(file, mode, *args, **kwargs)
        if quota is None:
            raise OSError(err, os.strerror(err), os.fspath(file))
        return Full(real_open(file, mode, *args, **kwargs))

    def fake_os_open(path, flags, *args, **kwargs):
        if quota is None and under(path) and flags & (os.O_CREAT | os.O_WRONLY | os.O_RDWR):
            raise OSError(err, os.strerror(err), os.fspath(path))
        return real_os_open(path, flags, *args, **kwargs)

    def fake_mkdir(path, *args, **kwargs):
        if quota is None and under(path):
            raise OSError(err, os.strerror(err), os.fspath(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    monkeypatch.setattr(os, "open", fake_os_open)
    monkeypatch.setattr(os, "mkdir", fake_mkdir)
    return written


def test_read_only_location_refused_at_once(tmp_path, monkeypatch, capsys):
    root = tmp_path / "ro"
    root.mkdir()
    out = root / "runs" / "surface"
    _simulate_os_error(monkeypatch, root, errno.EROFS)
    assert main([*SURFACE, str(out)]) == 2
    monkeypatch.undo()
    last = _last_line(capsys.readouterr().err)
    assert last.startswith(f"qftjax fuzzy-surface: error: --out: got '{out}'; a writable output location "
                           "(Read-only file system: "), last
    assert str(root) in last
    assert _leftovers(root) == []


def test_full_disk_during_the_run_exits_4_and_leaves_nothing_complete(tmp_path, monkeypatch, capsys):
    root = tmp_path / "disk"
    root.mkdir()
    out = root / "surface"
    written = _simulate_os_error(monkeypatch, root, errno.ENOSPC, quota=20_000)
    rc = main([*SURFACE, str(out)])
    monkeypatch.undo()
    assert written[0] > 20_000, "the simulated disk never filled"
    assert rc == 4
    last = _last_line(capsys.readouterr().err)
    assert last.startswith(f"qftjax fuzzy-surface: error: cannot write --out {out}: No space left on device; "
                           "it was not completed"), last
    assert _leftovers(root) == [], "a partial output, a temporary directory or the lock file was left"


def test_an_earlier_complete_output_survives_a_full_disk(tmp_path, monkeypatch, capsys):
    out = tmp_path / "disk" / "surface"
    assert main([*SURFACE, str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    _simulate_os_error(monkeypatch, tmp_path / "disk", errno.ENOSPC, quota=20_000)
    assert main([*SURFACE, str(out)]) == 4
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _leftovers(out.parent) == ["surface"]
    capsys.readouterr()


def _private_tmpfs_works(d: Path) -> bool:
    if shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o size=64k tmpfs {d}"],
                       capture_output=True, timeout=30)
    return r.returncode == 0


def _in_tmpfs(d: Path, options: str, argv: list[str]) -> subprocess.CompletedProcess:
    """Run the CLI with a fresh tmpfs (``options``) mounted on ``d`` in a private mount
    namespace; afterwards ``ls -A`` of ``d`` (still inside) goes to stdout."""
    cmd = " ".join(map(_q, [*CLI, *argv]))
    script = (f"mount -t tmpfs -o {options} tmpfs {_q(str(d))} || exit 99; {cmd}; rc=$?; "
              f"ls -A {_q(str(d))}; exit $rc")
    return subprocess.run(["unshare", "-rm", "sh", "-c", script], env=ENV, capture_output=True, text=True,
                          timeout=300)


def _q(s: str) -> str:
    return "'" + s.replace("'", "'\\''") + "'"


def test_real_full_disk_small_tmpfs(tmp_path):
    d = tmp_path / "mnt"
    d.mkdir()
    if not _private_tmpfs_works(d):
        pytest.skip("no private tmpfs here (unshare -rm not allowed)")
    out = d / "surface"
    r = _in_tmpfs(d, "size=64k", ["fuzzy-surface", "--points", "41", "--out", str(out)])
    assert r.returncode == 4, r.stderr[-2000:]
    last = _last_line(r.stderr)
    assert "Traceback" not in r.stderr
    assert last.startswith("qftjax fuzzy-surface: error: cannot write ") and "No space left on device" in last, last
    assert str(out) in last and "was not completed" in last
    assert r.stdout.split() == [], f"left on the full disk: {r.stdout.split()}"


def test_real_read_only_location(tmp_path):
    d = tmp_path / "mnt"
    d.mkdir()
    out = d / "surface"
    if os.geteuid() != 0:                        # permissions bind a normal user
        d.chmod(0o555)
        try:
            r = subprocess.run([*CLI, *SURFACE, str(out)], env=ENV, capture_output=True, text=True, timeout=300)
            listing = os.listdir(d)
        finally:
            d.chmod(0o755)
        reason = "Permission denied"
    else:                                        # root ignores them: a read-only tmpfs
        if not _private_tmpfs_works(d):
            pytest.skip("root, and no private tmpfs here (unshare -rm not allowed)")
        r = _in_tmpfs(d, "ro,size=64k", [*SURFACE, str(out)])
        listing = r.stdout.split()
        reason = "Read-only file system"
    assert r.returncode == 2, r.stderr[-2000:]
    last = _last_line(r.stderr)
    assert last.startswith(f"qftjax fuzzy-surface: error: --out: got '{out}'; a writable output location "
                           f"({reason}: "), last
    assert listing == []
