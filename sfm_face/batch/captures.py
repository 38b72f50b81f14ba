"""The captures of a batch: read from a folder (one subfolder per animal) or a CSV, and their pipeline options.

A capture is what `sfm-face run` takes (the phones' videos, or one folder of photos) plus a name and
the options of `run` it is reconstructed with. Everything here is plain data (strings and dicts of
JSON values), so a capture travels to a Dask worker as it is; :func:`pipeline_config` builds its
:class:`~sfm_face.pipeline.PipelineConfig` from that data, the same way on the client (to check every
option before anything runs) and on the worker (to run it).

Two layouts (docs/batch.md):

- a folder: each subfolder is one capture, named by the subfolder; the videos directly in it
  (``*.mp4``, ``*.mov``, ...) are its phones, and a subfolder without videos is a folder of photos;
- a CSV file: a header ``id,path[,options...]``, then a line per capture; ``path`` is a folder
  (read as above) or the videos themselves separated by ``;``, relative to the CSV's folder; the
  option columns are options of `sfm-face run` (:data:`RUN_OPTIONS`), an empty cell keeps the default.
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sfm_face.config import config_from_dict
from sfm_face.errors import ConfigError, InputError
from sfm_face.pipeline import VIDEO_SUFFIXES, PipelineConfig

#: The options of `sfm-face run` a CSV column may set per capture (column name -> what it sets; docs/batch.md).
RUN_OPTIONS: dict[str, str] = {
    "until": "last stage to run: sparse, dense, mesh or texture",
    "mode": "videos: auto, static, rig or all (`run --mode`)",
    "mask_mode": "videos: auto, none, motion or file (`run --mask-mode`)",
    "mask_folder": "videos, mask_mode file: folder of phoneK/frame_NNNN.png.png (`run --mask-folder`)",
    "num_keyframes": "videos: synchronized instants to reconstruct from (`run -n`)",
    "octree_depth": "Poisson octree depth (`run --octree-depth`)",
    "rig_instants": "rig mode: at most this many instants (`run --rig-instants`)",
    "subject": "auto, all, masks:DIR or box:X0,Y0,Z0,X1,Y1,Z1 (`run --subject`)",
    "offsets": "videos: time offsets in seconds, comma-separated (`run --offsets`)",
    "cameras": "videos: calibration of the static phones for frame-exact sync (`run --cameras`)",
    "scale": "millimetres: board:..., distance:A,B,MM, known:MM or none (`run --scale`, docs/scale.md)",
    "scale_points": "known:MM: JSON file of the two points (`run --scale-points`)",
    "config": "JSON file of PipelineConfig sections for this capture, merged over the batch's --config",
}

#: Options whose value is a path (resolved against the CSV's folder).
_PATH_OPTIONS = frozenset({"mask_folder", "cameras", "config", "scale_points"})

#: Names a capture may not take: the batch's own files and folders in OUT (records.BatchFolder).
RESERVED_IDS = frozenset({"batch.csv", "index.html", "thumbs"})

#: A capture's id: it names a folder (OUT/<id>), a file (OUT/thumbs/<id>.png), a CSV cell and a Dask key.
_ID = re.compile(r"^[A-Za-z0-9](?:[A-Za-z0-9 ._+-]*[A-Za-z0-9_+-])?$")


@dataclass(frozen=True, kw_only=True)
class Capture:
    """One animal's capture, as plain data (it is sent to a Dask worker as it is)."""

    id: str  # its name: the workspace is OUT/<id>
    inputs: tuple[str, ...]  # absolute paths, what `sfm-face run` takes: the phones' videos, or one folder of photos
    options: dict[str, str] = field(default_factory=dict)  # run options (RUN_OPTIONS) given for it, paths made absolute
    source: str = ""  # where it was read, for messages: "captures.csv line 3" or the subfolder


def read_captures(path: str | Path, *, skip: str | Path | None = None) -> list[Capture]:
    """The captures of a folder (one subfolder each) or of a CSV file ``id,path[,options...]``.

    Args:
        path: the folder or the ``.csv`` file.
        skip: a folder left out of a folder's subfolders (the batch's OUT when it lies inside).

    Returns:
        The captures, in the folder's name order or the CSV's line order.

    Raises:
        InputError: no such path, no capture in it, a CSV without its ``id`` or ``path`` column, a row
            without id or path, an id used twice or unusable as a folder name.
        ConfigError: an option column that is not an option of `sfm-face run`.
    """
    path = Path(path).expanduser()
    if not path.exists():
        raise InputError(f"{path}: no such folder or CSV file; give a folder with one subfolder per animal, or a CSV id,path[,options...]")
    if path.is_dir():
        return _read_folder(path.absolute(), Path(skip).expanduser().absolute() if skip else None)
    if path.suffix.lower() == ".csv":
        return _read_csv(path.absolute())
    raise InputError(f"{path}: neither a folder nor a .csv file; give a folder with one subfolder per animal, or a CSV id,path[,options...]")


def capture_inputs(folder: Path) -> tuple[str, ...]:
    """What `sfm-face run` gets for a capture folder: its videos (directly in it, sorted), else the folder itself (photos)."""
    videos = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES) if folder.is_dir() else []
    return tuple(str(p) for p in videos) if videos else (str(folder),)


def check_id(capture_id: str, where: str) -> str:
    """``capture_id`` when it can name a folder in OUT.

    Raises:
        InputError: naming ``where`` (the subfolder, or the CSV line).
    """
    if not _ID.match(capture_id) or capture_id in RESERVED_IDS:
        raise InputError(
            f"{where}: {capture_id!r} cannot name a capture (its workspace OUT/<id>); use letters, digits, spaces and . _ + - "
            f"(not at the ends), and none of {', '.join(sorted(RESERVED_IDS))}"
        )
    return capture_id


def _read_folder(root: Path, skip: Path | None) -> list[Capture]:
    subs = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and p.absolute() != skip)
    if not subs:
        raise InputError(f"{root}: holds no capture (no subfolder); give a folder with one subfolder per animal (its videos, or its photos), "
                         "or a CSV id,path[,options...]")
    seen: dict[str, str] = {}
    out = []
    for sub in subs:
        cid = check_id(sub.name, str(sub))
        _unique(cid, str(sub), seen)
        out.append(Capture(id=cid, inputs=capture_inputs(sub), source=str(sub)))
    return out


def _normalise_column(name: str) -> str:
    return name.strip().lower().replace("-", "_")


def _read_csv(path: Path) -> list[Capture]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: unreadable CSV ({exc}); save it as UTF-8 text") from None
    lines = [(n, row) for n, row in enumerate(csv.reader(text.splitlines()), start=1)
             if any(c.strip() for c in row) and not row[0].lstrip().startswith("#")]
    if not lines:
        raise InputError(f"{path}: holds no capture (the file is empty); the first line names the columns id,path[,options...], "
                         "then one line per capture")
    header_line, header_row = lines[0]
    header = [_normalise_column(c) for c in header_row]
    for column in ("id", "path"):
        if column not in header:
            raise InputError(f"{path}: no '{column}' column (line {header_line} names {', '.join(header)}); the first line names the "
                             "columns id,path[,options...]")
    for i, column in enumerate(header):
        if column in header[:i]:
            raise ConfigError(f"{path}: column '{column}' appears twice on line {header_line}; keep one")
        if column not in ("id", "path") and column not in RUN_OPTIONS:
            raise ConfigError(f"{path}: unknown option column '{column}'; the options of `sfm-face run` a column may set are "
                              f"{', '.join(RUN_OPTIONS)}")
    base = path.parent
    seen: dict[str, str] = {}
    out = []
    for n, row in lines[1:]:
        where = f"{path} line {n}"
        if len(row) > len(header):
            raise InputError(f"{where}: {len(row)} cells, but line {header_line} names {len(header)} columns; quote a cell that holds commas")
        cells = {c: (row[i].strip() if i < len(row) else "") for i, c in enumerate(header)}
        cid = cells.pop("id")
        where_path = cells.pop("path")
        if not cid:
            raise InputError(f"{where}: no id; give every capture a name (its workspace is OUT/<id>)")
        check_id(cid, where)
        _unique(cid, where, seen)
        if not where_path:
            raise InputError(f"{where}: no path for {cid!r}; give its folder (videos or photos) or its videos separated by ';'")
        parts = [_resolve(p.strip(), base) for p in where_path.split(";") if p.strip()]
        inputs = capture_inputs(parts[0]) if len(parts) == 1 and parts[0].is_dir() else tuple(str(p) for p in parts)
        options = {c: _option_value(c, v, base) for c, v in cells.items() if v}
        out.append(Capture(id=cid, inputs=inputs, options=options, source=where))
    if not out:
        raise InputError(f"{path}: holds no capture (only the header); add one line id,path per capture")
    return out


def _option_value(column: str, value: str, base: Path) -> str:
    """A CSV cell as the option's value: paths (and the folder of ``subject masks:DIR``) made absolute against ``base``."""
    if column in _PATH_OPTIONS:
        return str(_resolve(value, base))
    if column == "subject" and value.lower().startswith("masks:") and value[6:].strip():
        return f"masks:{_resolve(value[6:].strip(), base)}"
    return value


def _resolve(text: str, base: Path) -> Path:
    p = Path(text).expanduser()
    return Path(os.path.normpath(p if p.is_absolute() else (base / p).absolute()))


def _unique(cid: str, where: str, seen: dict[str, str]) -> None:
    """Refuse an id used before (case-insensitively: on macOS and Windows OUT/Cow1 and OUT/cow1 are one folder)."""
    key = cid.lower()
    if key in seen:
        raise InputError(f"{where}: the id {cid!r} is taken by {seen[key]}; ids name the workspaces OUT/<id>: make them unique")
    seen[key] = where


def read_config_file(path: str | Path) -> dict[str, Any]:
    """A JSON object of PipelineConfig sections (``{"mesh": {"octree_depth": 8}}``), checked against PipelineConfig.

    Raises:
        ConfigError: no such file, not JSON, not an object, an unknown section or option.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file; give a JSON object of PipelineConfig sections (docs/batch.md)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: unreadable config file ({exc}); give a JSON object of PipelineConfig sections") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg}); fix the file") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object of PipelineConfig sections, e.g. {{\"mesh\": {{\"octree_depth\": 8}}}}")
    config_from_dict(PipelineConfig, data, where=str(path))
    return data


def merge_config(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` merged over it, section by section (a new dict; neither argument changes)."""
    out = copy.deepcopy(dict(base))
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_config(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def capture_config_data(capture: Capture, base: Mapping[str, Any]) -> dict[str, Any]:
    """The PipelineConfig sections of ``capture``: the batch's (``base``) with its own ``config`` file merged over them."""
    own = capture.options.get("config")
    if not own:
        return copy.deepcopy(dict(base))
    try:
        return merge_config(base, read_config_file(own))
    except ConfigError as exc:
        raise ConfigError(f"{capture.source}: {exc}") from None


def pipeline_config(options: Mapping[str, str], data: Mapping[str, Any] | None = None, *, where: str = "options") -> PipelineConfig:
    """The PipelineConfig `sfm-face run` would build with these options.

    ``data`` (PipelineConfig sections, e.g. from `batch --config`) gives the base; each option given
    in ``options`` (:data:`RUN_OPTIONS`, values as text) is then applied as `run_cmd` applies its
    option of the same name. With neither, this is ``PipelineConfig()``, `sfm-face run`'s default.

    Raises:
        ConfigError: an unknown option or a bad value, named with ``where`` (the CSV line).
    """
    from sfm_face import pipeline
    from sfm_face.capture.config import MaskConfig, MaskMode, SyncMethod
    from sfm_face.subject import parse_subject

    try:
        unknown = sorted(set(options) - set(RUN_OPTIONS))
        if unknown:
            raise ConfigError(f"unknown option {unknown[0]!r}; accepted: {', '.join(RUN_OPTIONS)}")
        cfg = config_from_dict(PipelineConfig, dict(data), where="config") if data else PipelineConfig()
        get = {k: v for k, v in options.items() if k != "config" and str(v).strip()}
        changes: dict[str, Any] = {}
        if "subject" in get:
            changes["subject"] = parse_subject(get["subject"])
        if "until" in get:
            try:
                changes["until"] = pipeline.Stage(get["until"])
            except ValueError:
                raise ConfigError(f"until {get['until']!r}: choose sparse, dense, mesh or texture") from None
        if "mode" in get:
            try:
                changes["video_mode"] = pipeline.VideoMode(get["mode"])
            except ValueError:
                raise ConfigError(f"mode {get['mode']!r}: choose auto, static, rig or all") from None
        mask_mode = get.get("mask_mode", "auto")
        if mask_mode != "auto":
            try:
                changes["masks"] = MaskConfig(mode=MaskMode(mask_mode), folder=get.get("mask_folder") or None)
            except ValueError:
                raise ConfigError(f"mask_mode {mask_mode!r}: use auto, none, motion or file") from None
        sync = cfg.sync
        if "offsets" in get:
            try:
                offsets = tuple(float(x) for x in get["offsets"].replace(" ", "").split(",") if x)
            except ValueError:
                raise ConfigError(f"offsets {get['offsets']!r}: give comma-separated seconds, one per video, e.g. 0,0.42,-1.3") from None
            sync = dataclasses.replace(sync, method=SyncMethod.MANUAL, offsets_s=offsets)
        if "cameras" in get:
            sync = dataclasses.replace(sync, cameras=get["cameras"])
        if sync is not cfg.sync:
            changes["sync"] = sync
        if "num_keyframes" in get:
            changes["keyframes"] = dataclasses.replace(cfg.keyframes, num_keyframes=_whole(get, "num_keyframes"))
        if "octree_depth" in get:
            changes["mesh"] = dataclasses.replace(cfg.mesh, octree_depth=_whole(get, "octree_depth"))
        if "rig_instants" in get:
            changes["rig_max_instants"] = _whole(get, "rig_instants")
        if "scale" in get or "scale_points" in get:
            from sfm_face.scale import parse_scale

            changes["scale"] = dataclasses.replace(
                cfg.scale, spec=parse_scale(get["scale"]) if "scale" in get else cfg.scale.spec,
                points=str(Path(get["scale_points"]).absolute()) if "scale_points" in get else cfg.scale.points)
        cfg = dataclasses.replace(cfg, **changes) if changes else cfg
        pipeline.check_config(cfg)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return cfg


def _whole(options: Mapping[str, str], name: str) -> int:
    try:
        return int(options[name])
    except ValueError:
        raise ConfigError(f"{name} {options[name]!r}: give a whole number") from None
