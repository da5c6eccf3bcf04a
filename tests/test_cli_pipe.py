"""A reader that leaves early (`keyservo … | head`) ends a command quietly: no traceback, exit 141 (SIGPIPE's)."""

from __future__ import annotations

import subprocess
import sys

from keyservo.rig.pipeline import REPO_ROOT, child_env


def test_a_closed_pipe_ends_the_command_without_a_traceback():
    proc = subprocess.Popen([sys.executable, "-m", "keyservo.cli", "figures", "show", "runtime_parity"],
                            cwd=REPO_ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()                                  # the reader is gone before the first line is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 141, err
    assert "Traceback" not in err and "BrokenPipeError" not in err
