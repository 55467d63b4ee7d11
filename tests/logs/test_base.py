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
