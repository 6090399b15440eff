"""The benchmark stages' side-by-side processes end with the stage (benchmarks/_procs.py).

A stage killed while it trained used to leave its trainers running, and they took the cores
of the next measurement."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")  # a zombie has ended (its parent, init, may not reap it)


def _wait(cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.1)
    return cond()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_a_killed_stage_leaves_no_child_running(tmp_path, sig):
    """Two sleepers started side by side; the stage is killed (SIGTERM: its handler ends them;
    SIGKILL: no handler runs, the kernel ends them): neither outlives it by more than seconds."""
    script = tmp_path / "stage.py"
    script.write_text(textwrap.dedent(f"""
        import os, sys, time
        sys.path.insert(0, {str(BENCH)!r})
        from _procs import run_side_by_side

        def sleeper(path):
            with open(path + ".tmp", "w") as f:
                f.write(str(os.getpid()))
            os.replace(path + ".tmp", path)
            time.sleep(120)

        if __name__ == "__main__":
            run_side_by_side([(sleeper, (sys.argv[1],)), (sleeper, (sys.argv[2],))])
    """))
    files = [tmp_path / "a.pid", tmp_path / "b.pid"]
    stage = subprocess.Popen([sys.executable, str(script), *map(str, files)])
    try:
        assert _wait(lambda: all(f.exists() for f in files), 60), "the children did not start"
        pids = [int(f.read_text()) for f in files]
        assert all(_alive(p) for p in pids)
        stage.send_signal(sig)
        stage.wait(30)
        assert _wait(lambda: not any(_alive(p) for p in pids), 15), "a child outlived the stage"
    finally:
        if stage.poll() is None:
            stage.kill()
        for f in files:
            if f.exists():
                try:
                    os.kill(int(f.read_text()), signal.SIGKILL)
                except ProcessLookupError:
                    pass


def test_exit_codes_come_back_in_order(tmp_path):
    script = tmp_path / "codes.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(BENCH)!r})
        from _procs import run_side_by_side

        def ok():
            pass

        def fail(code):
            sys.exit(code)

        if __name__ == "__main__":
            print(run_side_by_side([(fail, (3,)), (ok, ())]))
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[3, 0]"
