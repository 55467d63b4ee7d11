"""Reader interface, reader registry and source auto-detection.

A reader streams :class:`~workbench.logs.schema.Episode` objects one at a time (frames hold image paths,
never pixels), so a full nuScenes trainval or a 100k-frame CARLA set never sits in memory as images.
Each reader declares an ``Options`` dataclass; a dataset spec's ``options:`` mapping (and ``key=value``
overrides on the command line) are loaded into it strictly.

The registry is the only list of readers: a reader is a class decorated with ``@register_reader`` in a module of
``workbench.logs``. Those modules are found by their source text and imported on the first lookup
(:func:`discover_readers`), so ``workbench.logs.schema`` and this module stay importable without the readers'
dependencies.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import pkgutil
import re
import sys
import threading
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

from workbench.config import from_dict
from workbench.errors import LogError
from workbench.logs.schema import Episode, Frame


@dataclass
class Problem:
    """One finding of ``inspect --check``: severity ``error`` or ``warning``, where it is and what is wrong."""

    severity: str
    message: str
    file: str | None = None
    record: str | int | None = None
    field: str | None = None

    def __str__(self) -> str:
        where = ":".join(str(p) for p in (self.file, self.record, self.field) if p is not None)
        return f"[{self.severity}] {where}: {self.message}" if where else f"[{self.severity}] {self.message}"

    @classmethod
    def from_error(cls, err: LogError, severity: str = "error") -> Problem:
        return cls(severity, err.reason, err.file, err.record, err.field)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class NoOptions:
    pass


class LogReader(ABC):
    """Base class of every source reader."""

    source: ClassVar[str]
    Options: ClassVar[type] = NoOptions
    #: True when :meth:`check` itself reports missing image files (naming its own file/record/field), so the
    #: generic frame check only reports images that exist but do not decode.
    reports_missing_images: ClassVar[bool] = False

    def __init__(self, input_path: str | Path, cameras: list[str] | None = None, options: Any = None):
        self.input_path = Path(input_path)
        self.cameras = list(cameras) if cameras else None  # None = all cameras the source has
        if options is None or isinstance(options, dict):
            options = from_dict(self.Options, options or {}, f"{self.source}.options")
        self.options = options
        if not self.input_path.exists():
            raise LogError("input path does not exist", file=str(self.input_path))

    @abstractmethod
    def iter_episodes(self) -> Iterator[Episode]:
        """Yield episodes in a deterministic order, each with its frames in time order."""

    def episode_ids(self) -> list[str]:
        """Ids of all episodes (cheap where the source allows; the default reads everything)."""
        return [e.episode_id for e in self.iter_episodes()]

    def iter_frames(self) -> Iterator[Frame]:
        for episode in self.iter_episodes():
            yield from episode.frames

    def check(self) -> list[Problem]:
        """Source-specific checks (e.g. broken references between tables). Generic frame checks live in
        ``workbench.logs.check``; a reader adds what only it can see."""
        return []

    def episode_file(self, episode: Episode) -> str:
        """The file that problems found in ``episode``'s frames are reported against (default: the input)."""
        return str(self.input_path)

    def summary_extras(self) -> dict[str, Any]:
        """Source-specific summary entries for ``inspect`` (e.g. frames with no CAN data)."""
        return {}

    @classmethod
    def detect(cls, path: Path) -> bool:
        """True when ``path`` looks like this source (used by ``workbench inspect PATH``)."""
        return False


#: source name -> reader class: every class of a ``workbench.logs`` module decorated with ``@register_reader``.
#: Filled on first use (:func:`discover_readers`); adding a reader is adding such a module.
READERS: dict[str, type[LogReader]] = {}
_discovered = False
_discovery_lock = threading.RLock()  # re-entrant: a reader module may look readers up while it loads
_DECORATOR = re.compile(r"^@(?:\w+\.)*register_reader\b", re.MULTILINE)
#: auto-detection tries these sources first, in this order (the most specific layouts and cheapest checks first:
#: a CARLA walk over a large tree is slow), then every other registered reader by name. Not a list of readers.
DETECT_FIRST = ("native", "drivelm", "lyft", "nuscenes", "carla")


def register_reader(cls: type[LogReader]) -> type[LogReader]:
    READERS[cls.source] = cls
    return cls


def _reader_modules() -> list[str]:
    """Names of the ``workbench.logs`` modules whose source declares a ``@register_reader`` class (read as text,
    so the other modules and the readers' heavy dependencies are not imported to find out)."""
    package = importlib.import_module(__package__)
    names = []
    for info in pkgutil.iter_modules(package.__path__, f"{__package__}."):
        if info.name in sys.modules:
            continue  # imported already: its readers are registered
        spec = importlib.util.find_spec(info.name)
        origin = Path(spec.origin) if spec and spec.origin else None
        if origin is None or origin.suffix != ".py":
            names.append(info.name)  # no source to read (compiled only): import it to see
            continue
        try:
            if _DECORATOR.search(origin.read_text(encoding="utf-8")):
                names.append(info.name)
        except (OSError, UnicodeDecodeError):
            names.append(info.name)
    return names


def discover_readers() -> dict[str, type[LogReader]]:
    """:data:`READERS`, after importing (once, on first use) every reader module of ``workbench.logs``."""
    global _discovered
    with _discovery_lock:
        if not _discovered:
            _discovered = True  # before importing, so a lookup made while a reader module loads does not recurse
            try:
                for name in _reader_modules():
                    importlib.import_module(name)
            except BaseException:
                _discovered = False
                raise
    return READERS


def get_reader_class(source: str) -> type[LogReader]:
    readers = discover_readers()
    if source not in readers:
        raise LogError(f"unknown source {source!r}; known: {sorted(readers)}")
    return readers[source]


def open_reader(source: str, input_path: str | Path, cameras: list[str] | None = None,
                options: Any = None) -> LogReader:
    return get_reader_class(source)(input_path, cameras=cameras, options=options)


def read_json_list(path: Path, what: str) -> list:
    """The JSON list in ``path``; LogError naming the file when it cannot be read or is not a list. ``what``
    names the content in the messages (``cannot read table: ...``, ``a table must be a JSON list, got dict``)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LogError(f"cannot read {what}: {e}", file=str(path)) from None
    if not isinstance(data, list):
        raise LogError(f"a {what} must be a JSON list, got {type(data).__name__}", file=str(path))
    return data


def detect_source(path: str | Path) -> str:
    """Guess the source type of a path; raises LogError naming the path when nothing matches."""
    readers = discover_readers()
    path = Path(path)
    if not path.exists():
        raise LogError("path does not exist", file=str(path))
    order = [n for n in DETECT_FIRST if n in readers] + sorted(set(readers) - set(DETECT_FIRST))
    for name in order:
        if readers[name].detect(path):
            return name
    if path.is_file() and path.suffix.lower() == ".json":
        try:
            json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise LogError(f"malformed JSON: {e}", file=str(path)) from None
    raise LogError(f"cannot tell the source type of this path (no reader recognises it; known: {order}); "
                   "pass --source", file=str(path))
