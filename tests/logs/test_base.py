import pytest

from workbench.errors import LogError
from workbench.logs.base import read_json_list


def test_read_json_list_returns_the_list_and_names_the_file_otherwise(tmp_path):
    good = tmp_path / "ok.json"
    good.write_text('[{"token": "a"}, 2]')
    assert read_json_list(good, "table") == [{"token": "a"}, 2]
    for content, message in (('{"token": "a"}', "a table must be a JSON list, got dict"),
                             ("[1,", "cannot read table: "), (b"\xff\xfe", "cannot read table: ")):
        bad = tmp_path / "bad.json"
        bad.write_bytes(content if isinstance(content, bytes) else content.encode())
        with pytest.raises(LogError) as e:
            read_json_list(bad, "table")
        assert e.value.file == str(bad) and message in str(e.value)
    with pytest.raises(LogError) as e:
        read_json_list(tmp_path / "missing.json", "table")
    assert "cannot read table" in str(e.value)


FAKE_READER = '''
from workbench.logs.base import LogReader, register_reader


@register_reader
class FakeReader(LogReader):
    source = "zz-fake"

    def iter_episodes(self):
        return iter(())

    @classmethod
    def detect(cls, path):
        return (path / "FAKE").exists()
'''


def test_a_new_reader_module_is_found_by_name_without_editing_a_list(tmp_path, monkeypatch):
    import importlib
    import sys

    import workbench.logs
    from workbench.logs import base

    base.discover_readers()  # the real readers stay registered in base.READERS, which is restored afterwards
    monkeypatch.setattr(base, "READERS", dict(base.READERS))
    monkeypatch.setattr(base, "_discovered", False)
    monkeypatch.setattr(workbench.logs, "__path__", [*workbench.logs.__path__, str(tmp_path / "pkg")])
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "zz_fake_reader.py").write_text(FAKE_READER)
    # not a reader (no decorator in its text): never imported by discovery
    (tmp_path / "pkg" / "zz_not_a_reader.py").write_text("raise RuntimeError('imported a non-reader module')\n")
    importlib.invalidate_caches()
    try:
        cls = base.get_reader_class("zz-fake")
        assert cls.__module__ == "workbench.logs.zz_fake_reader" and cls.__name__ == "FakeReader"
        assert "workbench.logs.zz_not_a_reader" not in sys.modules
        (tmp_path / "log").mkdir()
        (tmp_path / "log" / "FAKE").write_text("")
        assert base.detect_source(tmp_path / "log") == "zz-fake"
        with pytest.raises(LogError) as e:
            base.get_reader_class("nope")
        assert "'zz-fake'" in str(e.value) and "'native'" in str(e.value)
    finally:
        sys.modules.pop("workbench.logs.zz_fake_reader", None)


def test_readers_are_exactly_the_register_reader_classes_of_workbench_logs():
    """In a fresh interpreter: importing the registry imports no reader, and discovery registers exactly the
    ``@register_reader`` classes found by grepping ``workbench/logs/*.py``."""
    import json
    import re
    import subprocess
    import sys
    from pathlib import Path

    logs = Path(__file__).resolve().parents[2] / "workbench" / "logs"
    decorated = re.compile(r"^@register_reader\s*\n(?:@.*\n)*class (\w+)", re.MULTILINE)
    expected = sorted([f"workbench.logs.{p.stem}", name] for p in logs.glob("*.py")
                      for name in decorated.findall(p.read_text()))
    assert len(expected) >= 5, expected
    code = ("import json, sys; import workbench.logs.base as b; "
            "before = sorted(m for m in sys.modules if m.startswith('workbench.logs.')); "
            "print(json.dumps([before, sorted([c.__module__, c.__name__] for c in b.discover_readers().values())]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    before, got = json.loads(res.stdout)
    assert before == ["workbench.logs.base", "workbench.logs.schema"]
    assert got == expected
    from workbench.logs.base import discover_readers  # in this process too (other tests may add their own)

    assert [[m, n] for m, n in expected if m.startswith("workbench.logs.")] == sorted(
        [c.__module__, c.__name__] for c in discover_readers().values() if c.__module__.startswith("workbench.logs."))
