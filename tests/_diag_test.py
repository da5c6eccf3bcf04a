import os, signal, subprocess, sys, time
sys.path.insert(0, "tests")
from pathlib import Path
import test_up_signals as t

def test_diag(tmp_path):
    proc, port, run_dir = t._start_up(tmp_path)
    kids = t._services_of(port)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    left = t._wait_gone(port, 20.0)
    out = []
    for pid in left:
        try:
            out.append(Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode())
            out.append(Path(f"/proc/{pid}/status").read_text()[:400])
            out.append(subprocess.run([".venv/bin/py-spy", "dump", "--pid", str(pid), "--native"], capture_output=True, text=True).stdout)
        except Exception as e:
            out.append(repr(e))
        os.kill(pid, signal.SIGKILL)
    Path("/tmp/diag_out.txt").open("a").write("\n".join(out) + "\n=====\n")
    assert left == []
