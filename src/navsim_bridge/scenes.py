"""Scene windows, tokens, scene filters and splits, as NAVSIM v1.1 defines them.

A scene is a window ``frames[i : i + num_frames]`` of one log, ``i = 0, frame_interval, 2 * frame_interval, ...``;
windows shorter than ``num_frames`` are dropped; with ``has_route`` a window whose current frame (index
``num_history_frames - 1``) has no ``roadblock_ids`` is dropped; the token is the current frame's token; the
``tokens`` filter keeps listed tokens only; loading stops once ``max_scenes`` scenes are collected. Tokens are
grouped per log by ``frames[0]["log_name"]`` (NAVSIM's ``get_tokens_list_per_log``).

Deviations, all louder than NAVSIM: a token that occurs twice in the selected logs raises (NAVSIM silently keeps
the later window); an unknown token raises :class:`UnknownTokenError` (NAVSIM asserts).

Splits are found, in this order: an explicit YAML path; ``<data_root>/splits/<name>.yaml`` (the project's own
files); NAVSIM's ``train_test_split/<name>.yaml`` + ``scene_filter/<filter>.yaml`` below ``NAVSIM_DEVKIT_ROOT``.
"""
from __future__ import annotations

import difflib
import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import yaml

from pdms.se2 import absolute_to_relative

from .agent_input import build_agent_input
from .logs import Frame, frames_ego_poses, list_log_files, load_log

SPLIT_KEYS = frozenset({"data_split", "defaults", "name", "scene_filter"})  # a split file's own keys
NAVSIM_SPLIT_SUBDIR = Path("navsim/planning/script/config/common/train_test_split")
INTERVAL_S = 0.5  # NAVSIM_INTERVAL_LENGTH: key frames are 0.5 s apart


class SplitError(ValueError):
    """A split name cannot be resolved or its YAML is malformed."""


class UnknownTokenError(KeyError):
    """A token is not among the loaded scenes."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else "unknown token"


class DuplicateTokenError(ValueError):
    """Two windows of the selected logs share a token."""


@dataclass(frozen=True)
class SceneFilter:
    """NAVSIM v1.1 ``SceneFilter`` (same fields, same defaults; ``frame_interval=None`` -> ``num_frames``)."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.num_history_frames < 1:
            raise SplitError("SceneFilter: num_history_frames must be >= 1")
        if self.num_future_frames < 0:
            raise SplitError("SceneFilter: num_future_frames must be >= 0")
        if self.frame_interval is not None and self.frame_interval < 1:
            raise SplitError("SceneFilter: frame_interval must be >= 1")
        for name in ("log_names", "tokens"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, tuple):
                object.__setattr__(self, name, tuple(str(v) for v in value))

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    @property
    def interval(self) -> int:
        return self.num_frames if self.frame_interval is None else self.frame_interval

    @classmethod
    def from_mapping(cls, data: dict[str, Any], source: str = "scene filter") -> "SceneFilter":
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known - {"_target_", "_convert_"}
        if unknown:
            raise SplitError(f"{source}: unknown scene-filter field(s) {sorted(unknown)}{_did_you_mean(unknown, known)}")
        kwargs = {k: v for k, v in data.items() if k in known}
        try:
            return cls(**kwargs)
        except TypeError as err:
            raise SplitError(f"{source}: {err}") from None


def _did_you_mean(unknown: set[str], known: set[str]) -> str:
    hints = [f"{u!r} -> {m[0]!r}" for u in sorted(unknown) for m in [difflib.get_close_matches(u, known, n=1)] if m]
    return f" (did you mean {', '.join(hints)}?)" if hints else f"; known: {', '.join(sorted(known))}"


def check_selection(scene_filter: SceneFilter, logs_found: Sequence[str], tokens_found: set[str],
                    log_dir: Path) -> None:
    """SplitError when the filter names logs or tokens that the log folder does not provide.

    NAVSIM keeps whatever matches, so a typo or a split for another data folder silently narrows the
    selection; the bridge refuses it. Tokens are checked only when ``max_scenes`` did not cut the loading.
    """
    if scene_filter.log_names is not None:
        absent = sorted(set(scene_filter.log_names) - set(logs_found))
        if absent:
            raise SplitError(f"{len(absent)} log(s) named by the split are not in {log_dir}: "
                             f"{', '.join(absent[:5])}{' ...' if len(absent) > 5 else ''}")
    if scene_filter.tokens is not None:
        absent = [t for t in dict.fromkeys(scene_filter.tokens) if t not in tokens_found]
        if absent:
            raise SplitError(f"{len(absent)} token(s) named by the split are not scenes of the logs in {log_dir} "
                             f"under its filter: {', '.join(absent[:5])}{' ...' if len(absent) > 5 else ''}")


@dataclass(frozen=True)
class Split:
    """A named selection: which data folder and which scenes."""

    name: str
    data_split: str  # folder below navsim_logs/ and sensor_blobs/
    scene_filter: SceneFilter
    source: Path | None = None


@dataclass
class SceneWindow:
    """One scene: its frames (history + future) and the filter's frame counts. Scene-like accessors."""

    frames: list[Frame]
    num_history_frames: int = 4
    num_future_frames: int = 10

    @property
    def current_index(self) -> int:
        return self.num_history_frames - 1

    @property
    def current_frame(self) -> Frame:
        return self.frames[self.current_index]

    @property
    def token(self) -> str:
        return self.current_frame["token"]

    @property
    def log_name(self) -> str:
        return self.current_frame["log_name"]

    @property
    def map_name(self) -> str:
        return self.current_frame["map_location"]

    def get_future_trajectory(self, num_poses: int | None = None) -> np.ndarray:
        """Poses ``(num_poses, 3)`` of frames current+1 ... current+num_poses relative to the current rear axle
        (0.5 s apart; NAVSIM's ``Scene.get_future_trajectory``, float64). Default: all future frames."""
        n = self.num_future_frames if num_poses is None else num_poses
        start = self.current_index
        if start + n >= len(self.frames):
            raise ValueError(f"scene {self.token}: {n} future poses requested, {len(self.frames) - start - 1} available")
        poses = frames_ego_poses(self.frames[start : start + n + 1])
        return absolute_to_relative(poses[0], poses[1:])

    def get_history_trajectory(self) -> np.ndarray:
        """Poses ``(num_history_frames, 3)`` of the history frames relative to the current one (last = 0)."""
        poses = frames_ego_poses(self.frames[: self.num_history_frames])
        return absolute_to_relative(poses[-1], poses)

    def get_agent_input(self, sensor_blobs_path: Path | None, **kwargs: Any):
        """NAVSIM's evaluation-path agent input (see :func:`navsim_bridge.agent_input.build_agent_input`)."""
        return build_agent_input(self.frames, sensor_blobs_path, self.num_history_frames, **kwargs)


def split_windows(frames: Sequence[Frame], scene_filter: SceneFilter) -> Iterator[SceneWindow]:
    """Windows of one log that pass the length, route and token tests (``max_scenes`` is applied by callers)."""
    n = scene_filter.num_frames
    wanted = None if scene_filter.tokens is None else set(scene_filter.tokens)
    current = scene_filter.num_history_frames - 1
    for start in range(0, len(frames), scene_filter.interval):
        window = list(frames[start : start + n])
        if len(window) < n:
            continue
        if scene_filter.has_route and len(window[current]["roadblock_ids"]) == 0:
            continue
        if wanted is not None and window[current]["token"] not in wanted:
            continue
        yield SceneWindow(window, scene_filter.num_history_frames, scene_filter.num_future_frames)


class SceneLoader:
    """All scenes of a log folder under a scene filter (NAVSIM's ``SceneLoader``, without sensors)."""

    def __init__(self, log_dir: Path, scene_filter: SceneFilter, sensor_blobs_path: Path | None = None):
        self.log_dir = Path(log_dir)
        self.scene_filter = scene_filter
        self.sensor_blobs_path = None if sensor_blobs_path is None else Path(sensor_blobs_path)
        self._scenes: dict[str, SceneWindow] = {}
        self._log_of: dict[str, str] = {}
        files = list_log_files(self.log_dir, scene_filter.log_names)
        for path in files:
            if self._full():
                break
            for window in split_windows(load_log(path), scene_filter):
                if window.token in self._scenes:
                    raise DuplicateTokenError(
                        f"token {window.token} occurs twice (logs {self._log_of[window.token]} and {path.stem})"
                    )
                self._scenes[window.token] = window
                self._log_of[window.token] = path.stem
                if self._full():
                    break
        if not self._full():
            check_selection(scene_filter, [p.stem for p in files], set(self._scenes), self.log_dir)

    @classmethod
    def for_split(cls, split: "Split", paths: Any) -> "SceneLoader":
        """Loader of a split's scenes with camera images from ``<data_root>/sensor_blobs/<data_split>``.

        ``paths``: a :class:`navsim_bridge.paths.DataPaths`.
        """
        return cls(paths.log_dir(split.data_split), split.scene_filter, paths.sensor_dir(split.data_split))

    @classmethod
    def for_split_name(cls, name: str, paths: Any, max_scenes: int | None = None,
                       sensors: bool = False) -> "SceneLoader":
        """Loader of the split called ``name`` (see :func:`load_split`), optionally capped at ``max_scenes``.

        ``sensors=False`` reads the logs only (no camera folder). Raises :class:`SplitError` when the split selects
        no scenes.
        """
        from dataclasses import replace

        split = load_split(name, paths.data_root, paths.devkit_root)
        scene_filter = split.scene_filter if max_scenes is None else replace(split.scene_filter, max_scenes=max_scenes)
        loader = cls(paths.log_dir(split.data_split), scene_filter,
                     paths.sensor_dir(split.data_split) if sensors else None)
        if not len(loader):
            raise SplitError(f"split {split.name!r} selects no scenes")
        return loader

    def _full(self) -> bool:
        cap = self.scene_filter.max_scenes
        return cap is not None and len(self._scenes) >= cap

    @property
    def tokens(self) -> list[str]:
        return list(self._scenes)

    def __len__(self) -> int:
        return len(self._scenes)

    def __contains__(self, token: object) -> bool:
        return token in self._scenes

    def get_scene(self, token: str) -> SceneWindow:
        try:
            return self._scenes[token]
        except KeyError:
            raise UnknownTokenError(f"unknown token {token!r} (not among the {len(self)} scenes of {self.log_dir})")

    def get_agent_input(self, token: str, **kwargs: Any):
        return self.get_scene(token).get_agent_input(self.sensor_blobs_path, **kwargs)

    def get_tokens_list_per_log(self) -> dict[str, list[str]]:
        """Tokens grouped by ``frames[0]["log_name"]``, in loading order."""
        groups: dict[str, list[str]] = {}
        for token, window in self._scenes.items():
            groups.setdefault(window.frames[0]["log_name"], []).append(token)
        return groups


@dataclass(frozen=True)
class LogScenes:
    """The scene tokens of one log under a filter (no frames kept)."""

    log_name: str
    path: Path
    map_name: str
    tokens: tuple[str, ...]


def index_scenes(log_dir: Path, scene_filter: SceneFilter) -> list[LogScenes]:
    """Token lists per log with exactly :class:`SceneLoader`'s selection, reading one log at a time.

    Unlike the loader it keeps no frames, so listing a large split needs the memory of one log only.
    """
    out: list[LogScenes] = []
    seen: dict[str, str] = {}
    count = 0
    cap = scene_filter.max_scenes
    files = list_log_files(Path(log_dir), scene_filter.log_names)
    for path in files:
        if cap is not None and count >= cap:
            break
        tokens: list[str] = []
        map_name = ""
        for window in split_windows(load_log(path), scene_filter):
            if window.token in seen:
                raise DuplicateTokenError(f"token {window.token} occurs twice (logs {seen[window.token]} and {path.stem})")
            seen[window.token] = path.stem
            tokens.append(window.token)
            map_name = window.map_name
            count += 1
            if cap is not None and count >= cap:
                break
        if tokens:
            out.append(LogScenes(tokens=tuple(tokens), log_name=path.stem, path=path, map_name=map_name))
    if cap is None or count < cap:
        check_selection(scene_filter, [p.stem for p in files], set(seen), Path(log_dir))
    return out


# --------------------------------------------------------------------------------------------------------------
# Splits


def yaml_error_line(err: yaml.YAMLError) -> str:
    """A PyYAML error in one line: the problem and where (PyYAML's own text spans several lines)."""
    problem = getattr(err, "problem", None) or getattr(err, "context", None) or str(err)
    mark = getattr(err, "problem_mark", None) or getattr(err, "context_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return " ".join(f"{problem}{where}".split())


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise SplitError(f"split file {path} is not valid YAML: {yaml_error_line(err)}") from None
    if not isinstance(data, dict):
        raise SplitError(f"split file {path} must hold a mapping")
    return data


def _filter_from_defaults(data: dict[str, Any], path: Path) -> SceneFilter | None:
    """NAVSIM form: ``defaults: [{scene_filter: NAME}]`` -> ``scene_filter/NAME.yaml`` next to the file."""
    for entry in data.get("defaults") or []:
        if isinstance(entry, dict) and "scene_filter" in entry:
            filter_path = path.parent / "scene_filter" / f"{entry['scene_filter']}.yaml"
            if not filter_path.is_file():
                raise SplitError(f"split {path}: scene filter file {filter_path} does not exist")
            return SceneFilter.from_mapping(_read_yaml(filter_path), str(filter_path))
    return None


def parse_split_file(path: Path, name: str | None = None) -> Split:
    """Read a split YAML in either form.

    Project form: ``data_split: <folder>`` plus a ``scene_filter:`` mapping of SceneFilter fields (or those
    fields at the top level). NAVSIM form: ``data_split`` plus ``defaults: [{scene_filter: <name>}]``.
    """
    path = Path(path)
    data = _read_yaml(path)
    split_name = name or str(data.get("name") or path.stem)
    data_split = data.get("data_split")
    if not isinstance(data_split, str) or not data_split:
        raise SplitError(f"split file {path}: missing 'data_split' (the folder below navsim_logs/)")
    known = SPLIT_KEYS | {f.name for f in fields(SceneFilter)} | {"_target_", "_convert_"}
    unknown = set(data) - known
    if unknown:
        raise SplitError(f"split file {path}: unknown key(s) {sorted(unknown)}{_did_you_mean(unknown, known)}")
    scene_filter = _filter_from_defaults(data, path)
    if scene_filter is None:
        nested = data.get("scene_filter")
        if isinstance(nested, dict):
            scene_filter = SceneFilter.from_mapping(nested, str(path))
        else:
            top = {k: v for k, v in data.items() if k not in SPLIT_KEYS}
            scene_filter = SceneFilter.from_mapping(top, str(path))
    return Split(name=split_name, data_split=data_split, scene_filter=scene_filter, source=path)


def split_search_paths(name: str, data_root: Path | None, devkit_root: Path | None) -> list[Path]:
    candidates: list[Path] = []
    if data_root is not None:
        candidates.append(Path(data_root) / "splits" / f"{name}.yaml")
    devkit = devkit_root if devkit_root is not None else os.environ.get("NAVSIM_DEVKIT_ROOT")
    if devkit:
        candidates.append(Path(devkit) / NAVSIM_SPLIT_SUBDIR / f"{name}.yaml")
    return candidates


def load_split(
    name_or_path: str | Path, data_root: Path | None = None, devkit_root: Path | None = None
) -> Split:
    """Resolve a split by YAML path or by name (project splits first, then NAVSIM's).

    A ``data_root`` that is given but is not a directory is reported as such (before any split look-up).
    """
    if data_root is not None and not Path(data_root).is_dir():
        what = "does not exist" if not Path(data_root).exists() else "is not a directory"
        raise SplitError(f"data root {data_root} {what} (--data-root or $OPENSCENE_DATA_ROOT)")
    as_path = Path(name_or_path)
    if as_path.suffix in (".yaml", ".yml"):
        if not as_path.is_file():
            raise SplitError(f"split file {as_path} does not exist")
        return parse_split_file(as_path)
    candidates = split_search_paths(str(name_or_path), data_root, devkit_root)
    for candidate in candidates:
        if candidate.is_file():
            return parse_split_file(candidate, str(name_or_path))
    looked = ", ".join(str(c) for c in candidates) or "nowhere (no data root, NAVSIM_DEVKIT_ROOT unset)"
    raise SplitError(f"unknown split {str(name_or_path)!r}: looked in {looked}")
