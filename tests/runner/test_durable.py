"""DurableLog: records survive, a partial last line is skipped and cut, keys are never duplicated, kill -9."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from workbench.errors import LogError
from workbench.fileio import InUseError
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


def test_a_second_writer_is_refused_and_nothing_is_cut(tmp_path):
    # Two runs sharing a log: the second fails at once, naming the holder; what the first wrote stays.
    p = tmp_path / "shared.jsonl"
    first = DurableLog(p, lock=True)
    first.append({"id": "a"})
    with pytest.raises(InUseError, match=rf"shared.jsonl is in use by PID {os.getpid()}"):
        DurableLog(p, lock=True)
    reader = DurableLog(p)  # reading needs no lock
    assert [r["id"] for r in reader.records] == ["a"]
    first.append({"id": "b"})
    first.close()
    reader.append({"id": "c"})  # a reader turning writer re-reads under the lock: b is kept, not cut
    reader.close()
    assert [r["id"] for r in DurableLog(p).records] == ["a", "b", "c"]


def test_the_lock_dies_with_its_process(tmp_path):
    p = tmp_path / "log.jsonl"
    code = ("import os, sys; from workbench.runner.durable import DurableLog; "
            "log = DurableLog(sys.argv[1], lock=True); log.append({'id': 'x'}); os.kill(os.getpid(), 9)")
    proc = subprocess.run([sys.executable, "-c", code, str(p)], cwd=Path(__file__).resolve().parents[2])
    assert proc.returncode == -9
    log = DurableLog(p, lock=True)  # a killed holder never wedges the next run
    assert [r["id"] for r in log.records] == ["x"] and log.append({"id": "y"})
    log.close()
