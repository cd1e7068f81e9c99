"""Two processes, one sweep directory: the second is refused in one line
naming the first, and a killed holder frees the directory (issue 12, item 9)."""

from __future__ import annotations

import contextlib
import io
import os
import signal
import subprocess
import sys

from fault_cases import SWEEP_TOML, record

from kdiff import cli
from kdiff.sweep import store

HOLD = """
import fcntl, os, sys
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
os.pwrite(fd, f"{os.getpid()}\\n".encode(), 0)
print("locked", flush=True)
sys.stdin.read()
"""


def sweep_cli(toml: str, out: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = cli.main(["sweep", toml, "--out", out, "--quiet"])
    return code, err.getvalue()


def test_a_sweep_into_a_directory_another_process_holds_is_refused(tmp_path):
    toml, out = tmp_path / "s.toml", tmp_path / "out"
    toml.write_text(SWEEP_TOML)
    out.mkdir()
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(out / store.LOCK_NAME)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    ok = False
    try:
        assert holder.stdout.readline().strip() == "locked"
        code, err = sweep_cli(str(toml), str(out))
        line = f"process {holder.pid} holds"
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert err.startswith("kdiff: error: ") and line in err, err
        assert not os.path.exists(out / "manifest.json")  # nothing was touched
        holder.send_signal(signal.SIGKILL)  # the kernel drops a dead holder's lock
        holder.wait()
        code, err = sweep_cli(str(toml), str(out))
        assert code == 0, err
        ok = True
    finally:
        holder.kill()
        holder.wait()
        record("lock", "sweep: a second process", ok)
