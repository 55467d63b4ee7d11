"""Import and export of LeapAD memory banks (github.com/PJLab-ADG/LeapAD, ``memory/*.json`` + ``memory/*.npy``).

The layout (LeapAD's ``team_code/leapad_agent.py``, ``LIGHT_LLM`` mode):

* ``<name>.json``: a JSON list; record *i* is ``{"messages": [{"role": "user", "content": D},
  {"role": "assistant", "content": "## Reasoning\\n<R>\\n## Decision\\n<ACTION>"}]}``;
* ``<name>.npy``: float32 ``[N, E]``, row *i* the text embedding of record *i*'s scene summary (LeapAD uses
  OpenAI ``text-embedding-3-small``, E = 1536). Retrieval over imported rows needs queries embedded the same way.

D is built by ``aggregate_message``, character for character::

    "## Scene Description\\n The important object information from the front view: \\n" + FRONT + "\\n"
    + "The traffic light information from the far-sighted view: \\n" + FOCUS + "\\n"
    + "## Ego state\\n Your current speed is {speed} m/s. Your current steering value is {steer}.\\n"
    + zero or more "## Notice\\n …" blocks (turn, stop, cross, stop sign, in that order)

FRONT is ``"There are no important objects in the scene."`` or ``"### Important objects in the front view \\n"``
followed by one line per object, ``"-{ref}, the bounding box expressed in relative coordinates is (x1, y1, x2,
y2) = (a, b, c, d).\\n"`` (box in [0, 1] of the image, x right, y down) or ``"-{ref}. \\n"`` without a box.
FOCUS is ``"No need to refer to the information in the far-sighted view."``, ``"No traffic lights in the
far-sighted view."`` or ``"### Traffic lights in the far-sighted view \\n"`` + lines as above (any other text
is accepted as a free-text block, with no objects parsed from it). The speed is in
m/s and the steering value is CARLA's normalised steer in [-1, 1] (positive = right).

Import maps record *i* to an :class:`Experience` with ``description`` = D up to ``## Ego state`` and
``ego_text`` = the rest (so ``description + ego_text == D``), the parsed R and S, ``origin="import"``,
``token_index=i`` and ``extras["leapad"]`` holding what was parsed back: speed (m/s), steer, notices and the
objects (ref text, relative box, view, and where the ref text says so: category, distance in m, lane relation,
light state). :func:`leapad_objects` turns those into schema :class:`~workbench.logs.schema.Object` s.
Export writes the same layout; imported experiences come back byte for byte, others get a D built like
``aggregate_message`` (:func:`leapad_user_text`: our description verbatim as the front-view block, no
far-sighted view, speed and steer, a turn notice for LEFT/RIGHT commands).
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from workbench.agent.memory import Experience
from workbench.agent.prompts import parse_answer
from workbench.errors import LogError
from workbench.fileio import atomic_path, write_text_atomic
from workbench.logs.schema import EGO_STATE_DIM, NAV_COMMANDS, Object

SCENE_HEAD = "## Scene Description\n The important object information from the front view: \n"
FOCUS_HEAD = "The traffic light information from the far-sighted view: \n"
EGO_HEAD = "## Ego state\n"
NOTICE_HEAD = "## Notice\n"
FRONT_OBJECTS_HEAD = "### Important objects in the front view \n"
FOCUS_LIGHTS_HEAD = "### Traffic lights in the far-sighted view \n"
NO_OBJECTS = "There are no important objects in the scene."
NO_FOCUS = "No need to refer to the information in the far-sighted view."
NO_FOCUS_LIGHTS = "No traffic lights in the far-sighted view."
BOX_TEXT = ", the bounding box expressed in relative coordinates is (x1, y1, x2, y2) = "

#: LeapAD's notice blocks (LIGHT_LLM mode), key -> exact text, in the order ``aggregate_message`` adds them.
NOTICES: dict[str, str] = {
    "turn": "## Notice\n You are turning. You should drive at a low speed (< 3 m/s) to deal with emergencies and "
            "should not pay attention to any vehicles(>5m) and traffic lights since the traffic lights can't "
            "affect your action.\n",
    "stop": "## Notice\n You have stopped for a long time, maybe you shold check out the surroundings and move on "
            "to complete the road.\n",
    "cross": "## Notice\n You are approaching the traffic intersection, you should drive at a low speed (< 3 m/s) "
             "to deal with emergencies. You should pay more attention on the traffic lights. If there exist "
             "traffic light in both front view and far-sighted view, you should obey the rule of the traffic "
             "lights in the far-sighted view.\n",
    "stop sign": "## Notice\n There is a stop sign in the front, you should stop!",
}

_EGO = re.compile(r"## Ego state\n Your current speed is (?P<speed>[-+0-9.eE]+) m/s\. "
                  r"Your current steering value is (?P<steer>[-+0-9.eE]+?)\.\n")
_BOX = re.compile(re.escape(BOX_TEXT) + r"\((?P<box>[^)]*)\)\.$")

#: Words in a LeapAD object reference -> our category (first match wins; checked as whole words).
_CATEGORY_WORDS: tuple[tuple[str, str], ...] = (
    ("traffic light", "traffic_light"), ("stop sign", "stop_sign"), ("traffic sign", "traffic_sign"),
    ("pedestrian", "pedestrian"), ("person", "pedestrian"), ("man", "pedestrian"), ("woman", "pedestrian"),
    ("child", "pedestrian"), ("people", "pedestrian"), ("cyclist", "bicycle"), ("bicycle", "bicycle"),
    ("bike", "bicycle"), ("motorcycle", "motorcycle"), ("motorbike", "motorcycle"), ("scooter", "motorcycle"),
    ("bus", "bus"), ("truck", "truck"), ("lorry", "truck"), ("trailer", "trailer"),
    ("ambulance", "emergency_vehicle"), ("fire truck", "emergency_vehicle"), ("police", "emergency_vehicle"),
    ("cone", "traffic_cone"), ("barrier", "barrier"), ("barricade", "barrier"),
    ("car", "car"), ("sedan", "car"), ("suv", "car"), ("van", "car"), ("taxi", "car"), ("vehicle", "car"),
    ("jeep", "car"), ("hatchback", "car"), ("pickup", "car"),
)
_LANE_WORDS: tuple[tuple[str, str], ...] = (
    ("crossing", "crossing"), ("ego lane", "ego_lane"), ("same lane", "ego_lane"), ("left lane", "left_lane"),
    ("right lane", "right_lane"), ("opposite direction", "oncoming"), ("oncoming", "oncoming"),
    ("sidewalk", "off_road"), ("parked", "off_road"),
)


# ---------------------------------------------------------------------------------------------------------
# Parsing D
# ---------------------------------------------------------------------------------------------------------


def _words(text: str, table: tuple[tuple[str, str], ...]) -> str | None:
    low = text.lower()
    return next((v for k, v in table if re.search(rf"\b{re.escape(k)}\b", low)), None)


def parse_object_line(line: str, view: str) -> dict[str, Any]:
    """One ``-{ref}…`` line -> ``{"ref", "box", "view", "category", "distance_m", "lane_relation", "light"}``.

    ``box`` is the relative ``[x1, y1, x2, y2]`` in [0, 1] (or ``None``); the other fields are read from the
    free-text ref where it says so (``None`` otherwise; ``category`` falls back to ``"other"``).
    """
    text = line[1:] if line.startswith("-") else line
    box = None
    m = _BOX.search(text)
    if m:
        ref = text[:m.start()]
        try:
            box = [float(v) for v in m.group("box").split(",")]
        except ValueError:
            raise ValueError(f"bad box {m.group('box')!r}") from None
        if len(box) != 4:
            raise ValueError(f"box needs 4 values, got {len(box)}")
    else:
        ref = text.rstrip()
        ref = ref[:-1] if ref.endswith(".") else ref
    dist = re.search(r"(\d+(?:\.\d+)?)\s*m\b", ref)
    light = re.search(r"\b(red|green|yellow|amber)\b", ref.lower()) if "traffic light" in ref.lower() else None
    return {"ref": ref, "box": box, "view": view, "category": _words(ref, _CATEGORY_WORDS) or "other",
            "distance_m": float(dist.group(1)) if dist else None, "lane_relation": _words(ref, _LANE_WORDS),
            "light": None if light is None else light.group(1).replace("amber", "yellow")}


def _parse_view(text: str, head: str, empties: tuple[str, ...], view: str) -> list[dict[str, Any]]:
    if text in empties or not text.startswith(head):
        return []  # nothing, or free text (our own exported D): kept verbatim in front_view / focus_view
    return [parse_object_line(ln, view) for ln in text[len(head):].split("\n") if ln.startswith("-")]


def parse_leapad_user(text: str) -> dict[str, Any]:
    """Parse a LeapAD user turn D into ``{"front_view", "focus_view", "objects", "speed_mps", "steer",
    "notices", "ego_start"}`` (``ego_start``: index of ``## Ego state`` in ``text``). Raises ValueError."""
    if not text.startswith(SCENE_HEAD):
        raise ValueError(f"does not start with {SCENE_HEAD!r}")
    f = text.find(FOCUS_HEAD, len(SCENE_HEAD))
    if f < 0:
        raise ValueError(f"no {FOCUS_HEAD.strip()!r} line")
    e = text.find(EGO_HEAD, f)
    if e < 0:
        raise ValueError("no '## Ego state' section")
    front, focus = text[len(SCENE_HEAD):f], text[f + len(FOCUS_HEAD):e]
    if not front.endswith("\n") or not focus.endswith("\n"):
        raise ValueError("the front-view and far-sighted blocks must each end with a newline")
    front, focus = front[:-1], focus[:-1]
    m = _EGO.match(text, e)
    if not m:
        raise ValueError(f"ego state {text[e:e + 100]!r} is not 'Your current speed is X m/s. Your current "
                         f"steering value is Y.'")
    objects = _parse_view(front, FRONT_OBJECTS_HEAD, (NO_OBJECTS,), "front")
    objects += _parse_view(focus, FOCUS_LIGHTS_HEAD, (NO_FOCUS, NO_FOCUS_LIGHTS), "far-sighted")
    rest, notices = text[m.end():], []
    while rest:
        key = next((k for k, v in NOTICES.items() if rest.startswith(v)), None)
        if key is None:
            nxt = rest.find(NOTICE_HEAD, 1)
            block = rest if nxt < 0 else rest[:nxt]
            if not block.startswith(NOTICE_HEAD):
                raise ValueError(f"unexpected text after the ego state: {block[:80]!r}")
            notices.append(block)  # an unknown notice is kept verbatim
            rest = rest[len(block):]
        else:
            notices.append(key)
            rest = rest[len(NOTICES[key]):]
    return {"front_view": front, "focus_view": focus, "objects": objects, "speed_mps": float(m.group("speed")),
            "steer": float(m.group("steer")), "notices": notices, "ego_start": e}


def parse_leapad_answer(text: str) -> tuple[str, str]:
    """``"## Reasoning\\nR\\n## Decision\\nS"`` -> ``(R, S)`` with R verbatim (the prompts module's parser in
    its exact mode, so a re-export gives the same bytes); raises ValueError naming what is wrong."""
    p = parse_answer(text, exact=True)
    if p.decision is None:
        raise ValueError(p.error)
    return p.reasoning, p.decision


def _command(notices: list[str], steer: float) -> str | None:
    """LeapAD logs no navigation command; infer what D implies (documented guess, marked in extras)."""
    if "turn" in notices and steer != 0.0:
        return "RIGHT" if steer > 0 else "LEFT"  # CARLA steer: positive = right
    if "turn" in notices:
        return None
    if "cross" in notices:
        return "STRAIGHT"
    return "LANE_FOLLOW"


def leapad_objects(exp: Experience) -> list[Object]:
    """Schema objects for an imported experience (category, distance, lane relation, light state; no 3-D box)."""
    out = []
    for k, o in enumerate(exp.extras.get("leapad", {}).get("objects", [])):
        attrs = [f"traffic_light.{o['light']}"] if o.get("light") else []
        out.append(Object(track_id=f"{exp.id}/{k}", category=o["category"], attributes=attrs,
                          distance=o.get("distance_m"), lane_relation=o.get("lane_relation"),
                          source_category=o["ref"]))
    return out


# ---------------------------------------------------------------------------------------------------------
# Import
# ---------------------------------------------------------------------------------------------------------


def _load_json(path: Path) -> list:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LogError("no such file", file=path) from None
    except (ValueError, UnicodeDecodeError) as e:
        raise LogError(f"invalid JSON: {e}", file=path) from None
    if not isinstance(data, list):
        raise LogError(f"top level must be a list of records, got {type(data).__name__}", file=path)
    return data


def _load_tokens(path: Path, n: int, json_path: Path) -> np.ndarray:
    try:
        tokens = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise LogError("no such file", file=path) from None
    except (ValueError, OSError) as e:
        raise LogError(f"not a .npy array: {e}", file=path) from None
    if tokens.ndim != 2:
        raise LogError(f"embeddings must be 2-D [N, E], got shape {tokens.shape}", file=path, field="shape")
    if tokens.shape[0] != n:
        raise LogError(f"{tokens.shape[0]} embedding rows but {n} records in {json_path}; they must be "
                       "row-aligned", file=path, field="rows")
    if not np.issubdtype(tokens.dtype, np.floating):
        raise LogError(f"embeddings must be floats, got {tokens.dtype}", file=path, field="dtype")
    bad = np.flatnonzero(~np.isfinite(tokens).all(axis=1))
    if bad.size:
        raise LogError("non-finite embedding values", file=path, record=int(bad[0]), field="rows")
    return tokens.astype(np.float32, copy=False)


def resolve_leapad_paths(path: str | os.PathLike, npy_path: str | os.PathLike | None = None
                         ) -> tuple[Path, Path | None]:
    """``(json, npy)`` for a LeapAD memory file or a folder holding exactly one ``*.json``. Without an explicit
    ``npy_path`` the sibling ``<stem>.npy`` is used when it exists (else ``None``: texts only)."""
    path = Path(path)
    if path.is_dir():
        found = sorted(path.glob("*.json"))
        if len(found) != 1:
            raise LogError(f"expected exactly one LeapAD memory *.json in the folder, found {len(found)}", file=path)
        path = found[0]
    if npy_path is None:
        sibling = path.with_suffix(".npy")
        return path, sibling if sibling.exists() else None
    return path, Path(npy_path)


def import_leapad(json_path: str | os.PathLike, npy_path: str | os.PathLike | None = None, *,
                  id_prefix: str | None = None, split: str = "train") -> tuple[list[Experience], np.ndarray | None]:
    """Read a LeapAD memory bank: ``(experiences, embeddings)``; ``embeddings[i]`` belongs to experience ``i``
    (``token_index = i``). ``json_path`` may be the ``.json`` file or a folder holding one; ``npy_path``
    defaults to the sibling ``<stem>.npy``, and when there is none the texts alone are imported
    (``embeddings`` and every ``token_index`` are ``None``).

    Raises :class:`LogError` naming the file, record index and field for malformed input (not a list, wrong
    roles, missing ``## Decision``, unknown action, unparsable D, JSON/.npy row-count mismatch).
    """
    json_path, npy_path = resolve_leapad_paths(json_path, npy_path)
    records = _load_json(json_path)
    tokens = _load_tokens(npy_path, len(records), json_path) if npy_path is not None else None
    prefix = id_prefix if id_prefix is not None else f"leapad-{json_path.stem}"
    out: list[Experience] = []
    for i, rec in enumerate(records):
        msgs = rec.get("messages") if isinstance(rec, dict) else None
        if isinstance(msgs, str):  # LeapAD's chromadb metadata stores the messages JSON-encoded
            try:
                msgs = json.loads(msgs)
            except ValueError:
                raise LogError("'messages' is a string but not JSON", file=json_path, record=i,
                               field="messages") from None
        if not isinstance(msgs, list) or len(msgs) != 2:
            raise LogError("expected {'messages': [user, assistant]}", file=json_path, record=i, field="messages")
        for k, role in enumerate(("user", "assistant")):
            if not isinstance(msgs[k], dict) or msgs[k].get("role") != role:
                got = msgs[k].get("role") if isinstance(msgs[k], dict) else msgs[k]
                raise LogError(f"expected role {role!r}, got {got!r}", file=json_path, record=i,
                               field=f"messages[{k}].role")
            if not isinstance(msgs[k].get("content"), str):
                raise LogError("content must be a string", file=json_path, record=i, field=f"messages[{k}].content")
        user, answer = msgs[0]["content"], msgs[1]["content"]
        try:
            scene = parse_leapad_user(user)
        except ValueError as e:
            raise LogError(f"scene description: {e}", file=json_path, record=i, field="messages[0].content") from None
        try:
            reasoning, decision = parse_leapad_answer(answer)
        except ValueError as e:
            raise LogError(f"answer: {e}", file=json_path, record=i, field="messages[1].content") from None
        command = _command(scene["notices"], scene["steer"])
        ego_state = [0.0] * EGO_STATE_DIM
        if command is not None:
            ego_state[NAV_COMMANDS.index(command)] = 1.0
        ego_state[6], ego_state[8] = scene["speed_mps"], scene["speed_mps"]  # vx = speed, vy unknown (0)
        e = scene.pop("ego_start")
        leapad: dict[str, Any] = {"file": json_path.name, "index": i, "command_inferred": command, **scene}
        exp = Experience(
            id=f"{prefix}-{i:06d}", source_ref=None, description=user[:e], ego_text=user[e:],
            reasoning=reasoning, decision=decision, origin="import", split=split, ego_state=ego_state,
            token_index=i if tokens is not None else None,
            teacher={"name": "import", "format": "leapad", "file": json_path.name},
            extras={"leapad": leapad, "steer": scene["steer"]},
        )
        if exp.answer_text() != answer:  # keep the original bytes (e.g. a trailing newline) for export
            leapad["answer"] = answer
        out.append(exp)
    return out, tokens


# ---------------------------------------------------------------------------------------------------------
# Export
# ---------------------------------------------------------------------------------------------------------


def _num(x: float) -> str:
    """A number as LeapAD prints it (Python ``str`` of a float), rounded to 2 decimals, without ``-0.0``."""
    x = round(float(x), 2)
    return str(0.0 if x == 0 else x)


def leapad_user_text(exp: Experience) -> str:
    """The LeapAD user turn for ``exp``: verbatim for D already in LeapAD form (imported), otherwise built like
    ``aggregate_message`` from ``exp.description`` (as the front-view block), the speed (``ego_state[8]``, m/s),
    ``extras["steer"]`` (normalised [-1, 1], 0 when absent) and a turn notice when the command is LEFT/RIGHT."""
    if exp.description.startswith(SCENE_HEAD) and exp.ego_text.startswith(EGO_HEAD):
        return exp.description + exp.ego_text
    desc = exp.description.strip()
    front = desc if desc else NO_OBJECTS
    speed = exp.ego_state[8] if len(exp.ego_state) == EGO_STATE_DIM else 0.0
    steer = float(exp.extras.get("steer", 0.0))
    if not (math.isfinite(speed) and math.isfinite(steer)):
        raise LogError("speed/steer must be finite", record=exp.id, field="ego_state")
    text = (SCENE_HEAD + front + "\n" + FOCUS_HEAD + NO_FOCUS + "\n" + EGO_HEAD
            + f" Your current speed is {_num(speed)} m/s. Your current steering value is {_num(steer)}.\n")
    if len(exp.ego_state) == EGO_STATE_DIM and (exp.ego_state[0] or exp.ego_state[1]):  # LEFT / RIGHT
        text += NOTICES["turn"]
    return text


def leapad_answer_text(exp: Experience) -> str:
    return exp.extras.get("leapad", {}).get("answer") or exp.answer_text()




def export_leapad(experiences: list[Experience], tokens: np.ndarray | None, out_json: str | os.PathLike,
                  out_npy: str | os.PathLike, *, overwrite: bool = False) -> int:
    """Write ``experiences`` in LeapAD's layout: ``out_json`` (records) and ``out_npy`` (float32 rows,
    ``tokens[exp.token_index]``, row-aligned). Experiences whose teacher failed (``decision is None``) are
    skipped, since LeapAD cannot use them. Returns the number written. Refuses to replace existing files
    unless ``overwrite``; both files are written to temporary names first, then renamed.
    """
    out_json, out_npy = Path(out_json), Path(out_npy)
    for p in (out_json, out_npy):
        if p.exists() and not overwrite:
            raise LogError("exists; pass overwrite=True to replace it", file=p)
    if tokens is None:
        raise LogError("the LeapAD layout needs embeddings (tokens) row-aligned with the records", file=out_npy)
    tokens = np.asarray(tokens)
    if tokens.ndim != 2:
        raise LogError(f"tokens must be 2-D [N, E], got shape {tokens.shape}", file=out_npy, field="shape")
    records, rows = [], []
    for exp in experiences:
        if exp.decision is None:
            continue
        exp.validate()
        if exp.token_index is None or not 0 <= exp.token_index < len(tokens):
            raise LogError(f"token_index {exp.token_index!r} is not a row of tokens (N={len(tokens)})",
                           record=exp.id, field="token_index")
        records.append({"messages": [{"role": "user", "content": leapad_user_text(exp)},
                                     {"role": "assistant", "content": leapad_answer_text(exp)}]})
        rows.append(exp.token_index)
    emb = tokens[rows].astype(np.float32) if rows else np.zeros((0, tokens.shape[1]), np.float32)
    out_json.parent.mkdir(parents=True, exist_ok=True)
    out_npy.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out_json, json.dumps(records, indent=1))
    with atomic_path(out_npy) as tmp, open(tmp, "wb") as f:  # np.save on a path would append ".npy" to the temp name
        np.save(f, emb)
    return len(records)
