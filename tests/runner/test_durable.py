"""DurableLog: records survive, a partial last line is skipped and cut, keys are never duplicated, kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import pytest

from workbench.errors import LogError
from workbench.runner.durable import DurableLog


def test_append_reread_and_dedupe(tmp_path):
    p = tmp_path / "log.jsonl"
    with DurableLog(p) as log:
        assert log.append({"id": "a", "v": 1}) and log.append({"id": "b", "v": 2})
        assert not log.append({"id": "a", "v": 3})  # same key: nothing written
    again = DurableLog(p)
    assert [r["v"] for r in again.records] == [1, 2] and len(p.read_text().splitlines()) == 2


def test_partial_last_line_is_skipped_then_cut(tmp_path):
    p = tmp_path / "log.jsonl"
    p.write_text('{"id": "a"}\n{"id": "b", "v"')  # a writer killed mid-line
    log = DurableLog(p)
    assert [r["id"] for r in log.records] == ["a"]
    log.append({"id": "c"})
    log.close()
    assert p.read_text() == '{"id": "a"}\n{"id":"c"}\n'


def test_a_corrupt_middle_line_is_an_error(tmp_path):
    p = tmp_path / "log.jsonl"
    p.write_text('{"id": "a"}\nnot json\n{"id": "b"}\n')
    with pytest.raises(LogError, match="line 2"):
        DurableLog(p)


APPENDER = textwrap.dedent("""
    import sys
    from workbench.runner.durable import DurableLog
    log = DurableLog(sys.argv[1])
    for i in range(int(sys.argv[2])):
        if log.append({"id": f"r{i}", "payload": "x" * 2000}):
            print(f"r{i}", flush=True)  # acknowledged: fsync-ed before this line is printed
""")


def test_kill_9_loses_and_duplicates_nothing(tmp_path):
    p = tmp_path / "log.jsonl"
    script = tmp_path / "appender.py"
    script.write_text(APPENDER)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    child = subprocess.Popen([sys.executable, str(script), str(p), "100000"], stdout=subprocess.PIPE, text=True, env=env)
    acked = []
    for line in child.stdout:
        acked.append(line.strip())
        if len(acked) == 200:
            break
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    ids = [r["id"] for r in DurableLog(p).records]
    assert set(acked) <= set(ids) and len(ids) == len(set(ids))
    assert ids == [f"r{i}" for i in range(len(ids))]  # in order, no gap
    # A restart redoes the same work: nothing is written twice, the log completes.
    subprocess.run([sys.executable, str(script), str(p), str(len(ids) + 50)], check=True, env=env,
                   stdout=subprocess.DEVNULL)
    final = [r["id"] for r in DurableLog(p).records]
    assert final == [f"r{i}" for i in range(len(ids) + 50)]
    assert len(p.read_text().splitlines()) == len(final)
