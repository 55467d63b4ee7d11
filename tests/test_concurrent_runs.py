"""A second run into an output another live run is writing is refused at once, and the first run's result is a
clean run's. The holder is a child process paused inside its work (first episode / first shard item); the
second run starts then, in this process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time

from workbench.builders.contrastive import ContrastiveConfig, build_contrastive
from workbench.config import load_config
from workbench.logs.spec import adhoc_spec
from workbench.sim.recorder import CollectConfig, collect
from workbench.testing.camera_logs import make_synthetic_log

HOLD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import {module} as mod
    real, ready, first = mod.{cls}.{meth}, Path(sys.argv[1]), [True]
    def slow(self, *a, **k):
        if first:
            first.clear(); ready.touch(); time.sleep(8)  # the second run starts while this one holds its output
        return real(self, *a, **k)
    mod.{cls}.{meth} = slow
    {call}
""")


def _hold(tmp_path, code: str) -> subprocess.Popen:
    ready = tmp_path / "ready"
    child = subprocess.Popen([sys.executable, "-c", code, str(ready)], env={**os.environ},
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not ready.exists():
        assert child.poll() is None, child.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    return child


def _second(run) -> str:
    try:
        run()
        return "exit 0"
    except Exception as e:  # noqa: BLE001 (the test records what happened)
        return f"{type(e).__name__}: {e}"


def test_two_contrastive_builds_into_one_folder(tmp_path):
    logs = make_synthetic_log(tmp_path / "logs", 4, 20, width=64, height=48) or tmp_path / "logs"
    spec = adhoc_spec("native", str(logs))
    clean = tmp_path / "clean"
    build_contrastive([spec], clean, ContrastiveConfig(stride=1), progress=False)
    out = tmp_path / "x"
    child = _hold(tmp_path, HOLD.format(
        module="workbench.builders.contrastive_records", cls="ContrastiveProcessor", meth="__call__",
        call=(f"from workbench.builders.contrastive import ContrastiveConfig, build_contrastive\n"
              f"from workbench.logs.spec import adhoc_spec\n"
              f"build_contrastive([adhoc_spec('native', {str(logs)!r})], {str(out)!r}, ContrastiveConfig(stride=1),"
              f" progress=False)")))
    second = _second(lambda: build_contrastive([spec], out, ContrastiveConfig(stride=2), progress=False))
    child.communicate(timeout=300)
    manifest = json.loads((out / "manifest.json").read_text()) if (out / "manifest.json").exists() else {}
    rows = {s: (out / f).read_bytes().count(b"\n") if (out / f).exists() else None
            for s, f in manifest.get("splits", {}).items()}
    clean_rows = {s: (clean / f).read_bytes().count(b"\n")
                  for s, f in json.loads((clean / "manifest.json").read_text())["splits"].items()}
    assert "is in use by PID" in second, f"second build into the held folder: {second}"
    assert child.returncode == 0 and rows == clean_rows


def test_two_collections_into_one_folder(tmp_path):
    out = tmp_path / "sim"
    child = _hold(tmp_path, HOLD.format(
        module="workbench.sim.workers", cls="WorkerState", meth="run",
        call=(f"from workbench.config import load_config\n"
              f"from workbench.sim.recorder import CollectConfig, collect\n"
              f"collect(load_config(CollectConfig, None, ['episodes=2', 'sim.steps=3']), {str(out)!r}, "
              f"progress=False)")))
    second = _second(lambda: collect(load_config(CollectConfig, None, ["episodes=2", "sim.steps=3"]), out,
                                     progress=False))
    child_out = child.communicate(timeout=300)
    assert "is in use by PID" in second, f"second collection into the held folder: {second}"
    assert child.returncode == 0, child_out[1][-2000:]
