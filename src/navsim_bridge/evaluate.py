"""`pdms-eval`: run an agent on a split, score every scene with `pdms`, write NAVSIM's result CSV.

Pipeline (per log, in one process, a pool of worker processes, or Ray actors):

    split -> scene windows of the log -> AgentInput (sensors the agent asks for) ──► agent (batched) ──► (B, 8, 3)
                                     └─► scoring cache (pdms.Scene; built first where missing) ──► pdms.score ──► row

Outputs in `--out` (default `<exp_root or .>/pdms_eval/<agent>-<split>`):

    scores.csv         NAVSIM v1.1's result CSV (index column, token, valid, 7 metrics, `average` row last)
    trajectories.csv   the agent's poses per token (long form; `pdms-score` can rescore it)
    failures.csv       token, log, stage, error of every token that could not be scored (valid=False rows)
    summary.json       means of NC, DAC, TTC, C, EP, PDMS and counts
    run.json           what produced the folder (agent, checkpoint, split); a resume must match it
    bev/*.png          BEV pictures (with --plots / --plot-token)

Resuming: rows are kept in memory and the CSVs are rewritten atomically (temporary file + `os.replace`) every
few seconds and at the end, the side files (trajectories, failures) before `scores.csv`. A restarted run keeps
the rows of `scores.csv` that are whole and have their side-file entry (`read_resume_state`) and scores the
rest, so a kill at any moment loses no finished token and scores none twice. Failed tokens stay failed (their
rows are kept) - delete the folder to retry.

The agent is imported by name only inside the process that runs it (see `agent_registry`), so this module
needs neither torch nor the model package.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from pdms.csv_io import invalid_row, read_results_csv, read_trajectories, write_trajectories
from pdms.parallel import IncrementalResults, mean_metrics, result_rows

from .cache import store as cache_store
from .agent_registry import AgentSpec
from .paths import DataPaths, resolve_paths
from .scenes import SceneLoader, Split, load_split

SUMMARY_COLUMNS = (  # (short name, result column)
    ("NC", "no_at_fault_collisions"),
    ("DAC", "drivable_area_compliance"),
    ("TTC", "time_to_collision_within_bound"),
    ("C", "comfort"),
    ("EP", "ego_progress"),
    ("PDMS", "score"),
)
CAMERA_ATTRS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")


class EvaluationError(ValueError):
    """The evaluation cannot start or continue (bad split, out folder of another run, ...)."""


@dataclass(frozen=True)
class EvalConfig:
    split: str = "navtest"  # split name (project or NAVSIM scene filter) or a split YAML
    agent: str = "constant_velocity"  # short name, entry point or 'module:Class'
    checkpoint: str | None = None  # passed to the agent as checkpoint_path
    agent_kwargs: Mapping[str, Any] = field(default_factory=dict)  # further constructor arguments
    device: str | None = None  # passed to agents that take a `device` argument ("cpu", "cuda", "cuda:1")
    data_root: str | None = None  # OPENSCENE_DATA_ROOT
    maps_root: str | None = None  # NUPLAN_MAPS_ROOT
    exp_root: str | None = None  # NAVSIM_EXP_ROOT
    cache_dir: str | None = None  # scoring caches; default <exp_root>/metric_cache/<split>
    out: str | None = None  # output folder; default <exp_root or .>/pdms_eval/<agent>-<split>
    workers: int = 1  # local processes (1 = this process)
    ray_address: str | None = None  # Ray cluster address or "auto"; overrides `workers`
    ray_timeout_s: float = 60.0  # [s] to reach the Ray head node before giving up with an error
    gpus: tuple[str, ...] = ()  # local workers: worker k sees only GPU gpus[k % len] (CUDA_VISIBLE_DEVICES)
    gpus_per_worker: float = 0.0  # Ray: GPUs reserved per actor (Ray then sets each actor's CUDA_VISIBLE_DEVICES)
    batch_size: int = 16  # scenes per agent call
    max_scenes: int | None = None  # evaluate at most this many scenes (first ones of the split)
    build_missing_caches: bool = True  # build absent scoring caches before evaluating
    plots: int = 0  # BEV pictures of the K best and K worst tokens
    plot_tokens: tuple[str, ...] = ()  # BEV pictures of these tokens
    flush_interval_s: float = 5.0  # [s] between rewrites of the CSVs
    progress: bool | None = None  # tqdm bar (None = when stderr is a terminal)

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise EvaluationError(f"workers must be >= 1, got {self.workers}")
        if self.batch_size < 1:
            raise EvaluationError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.plots < 0:
            raise EvaluationError(f"plots must be >= 0, got {self.plots}")
        if not self.ray_timeout_s > 0 or not math.isfinite(self.ray_timeout_s):
            raise EvaluationError(f"ray timeout must be a positive number of seconds, got {self.ray_timeout_s}")
        if self.max_scenes is not None and self.max_scenes < 1:
            raise EvaluationError(f"max_scenes must be >= 1, got {self.max_scenes}")


@dataclass(frozen=True)
class LogTask:
    """The unit of parallel work: some tokens of one log."""

    log_name: str
    tokens: tuple[str, ...]


@dataclass
class TaskResult:
    log_name: str
    rows: list[dict]  # NAVSIM result rows
    trajectories: dict[str, np.ndarray]  # token -> (8, 3)
    failures: list[dict]  # {"token", "log_name", "stage", "error"}
    seconds: float


@dataclass
class EvalResult:
    out_dir: Path
    csv_path: Path
    rows: list[dict]
    summary: dict[str, Any]
    plots: list[Path]
    skipped: int  # tokens found done in an earlier run


@dataclass
class PrivilegedScene:
    """What a privileged agent (`requires_scene=True`) gets under `pdms-eval`: the scene window's accessors plus
    the scoring cache as its interchange dict (`scenario`)."""

    window: Any
    scenario: Mapping[str, Any]

    def get_future_trajectory(self, num_poses: int | None = None) -> np.ndarray:
        return self.window.get_future_trajectory(num_poses)

    def __getattr__(self, name: str) -> Any:  # token, frames, log_name, ... of the window
        return getattr(self.window, name)


# ------------------------------------------------------------------------------------------------ scoring caches


def cached_scenario(cached: Mapping[str, Any], token: str, cache_dir: Path) -> dict:
    """The interchange dict of `token` from its log's cache (token -> dict or encoded JSON line)."""
    if token not in cached:
        raise KeyError(f"token {token} has no scoring cache in {cache_dir}")
    value = cached[token]
    return json.loads(value) if isinstance(value, str) else value


def scoring_scene_from_cache(cached: Mapping[str, Any], token: str, cache_dir: Path) -> Any:
    """The `pdms.Scene` of `token` from its log's cache."""
    from pdms import scene_from_dict

    return scene_from_dict(cached_scenario(cached, token, cache_dir))


def missing_caches(cache_dir: Path, per_log: Mapping[str, Sequence[str]], strict: bool = False) -> list[str]:
    """Tokens of `per_log` without a scoring cache in `cache_dir`.

    `strict`: an unreadable cache file (corrupt, truncated, a directory) raises CacheStoreError naming it;
    otherwise its tokens count as missing (building rewrites the file).
    """
    missing = []
    for log_name, tokens in per_log.items():
        have = cache_store.cached_tokens(cache_dir, log_name, strict=strict)
        missing.extend(t for t in tokens if t not in have)
    return missing


def build_caches(paths: DataPaths, split: Split, cache_dir: Path, tokens: Sequence[str], workers: int,
                 progress: bool | None = None) -> dict[str, str]:
    """Build the scoring caches of `tokens` with the bridge's metric caching (`navsim-bridge cache`).

    Returns token -> reason for every scene whose cache could not be built (it is scored as invalid).
    """
    from .cache.runner import build_split_cache

    if Path(cache_dir).exists() and not Path(cache_dir).is_dir():
        raise EvaluationError(f"scoring-cache folder {cache_dir} is not a directory")
    summary = build_split_cache(split, paths.log_dir(split.data_split), paths.require_maps_root(), cache_dir,
                                workers=workers, tokens=list(tokens), progress=progress is not False)
    if summary.failures:
        token, log_name, error = summary.failures[0]
        print(f"pdms-eval: {len(summary.failures)} scoring cache(s) could not be built (they are scored as "
              f"invalid), e.g. {token} ({log_name}): {error}")
    return {token: error for token, _, error in summary.failures}


# ------------------------------------------------------------------------------------------------ one worker


def camera_request(sensor_config: Any, num_history_frames: int = 4) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """(camera names, history frame indices) that a NAVSIM `SensorConfig` asks for.

    The bridge loads the same frames for every camera, so the union of the frames of all requested cameras
    is loaded for each of them.
    """
    names, frames = [], set()
    for attr in CAMERA_ATTRS:
        value = getattr(sensor_config, attr, False)
        if value is True:
            frames.update(range(num_history_frames))
        elif value is False or value is None:
            continue
        else:
            selected = [int(i) for i in value]
            if not selected:
                continue
            frames.update(i for i in selected if 0 <= i < num_history_frames)
        names.append(attr.upper())
    return tuple(names), tuple(sorted(frames))


class Worker:
    """One agent instance plus what is needed to turn tokens into scored rows."""

    def __init__(self, spec: AgentSpec, split: Split, paths: DataPaths, cache_dir: Path, batch_size: int):
        self.agent = spec.build()
        self.split = split
        self.paths = paths
        self.cache_dir = cache_dir
        self.batch_size = batch_size
        self.requires_scene = bool(getattr(self.agent, "requires_scene", False))
        self.cameras, self.camera_frames = camera_request(self.agent.get_sensor_config(),
                                                         split.scene_filter.num_history_frames)

    def run(self, task: LogTask) -> TaskResult:
        start = time.perf_counter()
        result = TaskResult(task.log_name, [], {}, [], 0.0)
        scene_filter = replace(self.split.scene_filter, log_names=(task.log_name,), tokens=task.tokens,
                               max_scenes=None)
        loader = SceneLoader(self.paths.log_dir(self.split.data_split), scene_filter,
                             self.paths.sensor_dir(self.split.data_split))
        cached = cache_store.cached_tokens(self.cache_dir, task.log_name, strict=True)  # token -> interchange dict
        for i in range(0, len(task.tokens), self.batch_size):
            self._run_batch(loader, cached, task.tokens[i:i + self.batch_size], task.log_name, result)
        result.seconds = time.perf_counter() - start
        return result

    def _fail(self, result: TaskResult, token: str, log_name: str, stage: str, err: BaseException) -> None:
        frame = traceback.extract_tb(err.__traceback__)[-1:] if err.__traceback__ else []
        where = f" ({Path(frame[0].filename).name}:{frame[0].lineno})" if frame else ""
        result.rows.append(invalid_row(token))
        result.failures.append({"token": token, "log_name": log_name, "stage": stage,
                                "error": f"{type(err).__name__}: {err}{where}"})

    def _run_batch(self, loader: SceneLoader, cached: Mapping[str, dict], tokens: Sequence[str], log_name: str,
                   result: TaskResult) -> None:
        ready: list[tuple[str, Any, Any, Any]] = []  # token, agent input, scene for the agent, scoring scene
        for token in tokens:
            stage = "load"
            try:
                window = loader.get_scene(token)
                scenario = cached_scenario(cached, token, self.cache_dir)
                scoring_scene = _scene_from_dict(scenario)
                stage = "agent_input"
                agent_input = window.get_agent_input(loader.sensor_blobs_path, camera_names=self.cameras,
                                                     camera_frames=self.camera_frames)
            except Exception as err:  # one bad scene must not end the run
                self._fail(result, token, log_name, stage, err)
                continue
            scene = PrivilegedScene(window, scenario) if self.requires_scene else None
            ready.append((token, agent_input, scene, scoring_scene))
        if not ready:
            return
        poses = self._predict(ready, result, log_name)
        for (token, _, _, scoring_scene), traj in zip(ready, poses):
            if traj is None:
                continue
            try:
                scored = _score(scoring_scene, traj)
            except Exception as err:
                self._fail(result, token, log_name, "score", err)
                continue
            result.rows.extend(result_rows(scored, [token]))
            result.trajectories[token] = traj

    def _predict(self, ready: list, result: TaskResult, log_name: str) -> list[np.ndarray | None]:
        """Trajectories of a batch; when the batched call fails, each scene is retried alone to find the culprit."""
        try:
            return list(_check_poses(self._call_agent([r[1] for r in ready], [r[2] for r in ready]), len(ready)))
        except Exception as err:
            if len(ready) == 1:
                self._fail(result, ready[0][0], log_name, "agent", err)
                return [None]
        out: list[np.ndarray | None] = []
        for token, agent_input, scene, _ in ready:
            try:
                out.append(_check_poses(self._call_agent([agent_input], [scene]), 1)[0])
            except Exception as err:
                self._fail(result, token, log_name, "agent", err)
                out.append(None)
        return out

    def _call_agent(self, inputs: list, scenes: list) -> np.ndarray:
        agent = self.agent
        batched = getattr(agent, "compute_trajectories", None)
        if batched is not None:
            return batched(inputs, scenes) if self.requires_scene else batched(inputs)
        trajs = [agent.compute_trajectory(a, s) if self.requires_scene else agent.compute_trajectory(a)
                 for a, s in zip(inputs, scenes)]
        return np.stack([np.asarray(getattr(t, "poses", t)) for t in trajs])


def _check_poses(poses: Any, count: int) -> np.ndarray:
    array = np.asarray(poses, dtype=np.float64)
    if array.shape != (count, 8, 3):
        raise ValueError(f"agent returned trajectories of shape {array.shape}, expected ({count}, 8, 3)")
    if not np.isfinite(array).all():
        raise ValueError("agent returned non-finite poses")
    return array


MAP_REACH_M = 200.0  # [m] caches hold the drivable map within 100 m (a square) of the ego: farther = broken


class ScoringSceneError(ValueError):
    """A scoring cache that would score every trajectory 0 for a reason unrelated to the trajectory."""


def check_scoring_scene(scene: Any) -> None:
    """Refuse a scoring scene whose map cannot judge the ego: an empty map, or an ego far from every map object.

    Either would give DAC 0 (PDMS 0) for any trajectory, a silent zero; typical causes are a map file that
    does not cover the log and poses in other units or another frame than the map (e.g. km vs m, local vs UTM).
    """
    if not scene.map_objects:
        raise ScoringSceneError(f"scoring cache of {scene.token}: the map is empty (no drivable-area polygon); "
                                f"every trajectory would fail drivable-area compliance")
    import shapely

    x, y = (float(v) for v in scene.ego.rear_axle[:2])
    ego = shapely.Point(x, y)
    distance = min(float(shapely.distance(ego, obj.polygon)) for obj in scene.map_objects)
    if not distance <= MAP_REACH_M:
        far = f"{distance / 1000:.0f} km" if distance >= 10_000 else f"{distance:.0f} m"
        raise ScoringSceneError(f"scoring cache of {scene.token}: the ego at ({x:.1f}, {y:.1f}) is {far} from the "
                                f"nearest map polygon (a cache holds the map within 100 m); the poses and the map "
                                f"disagree on units or frame")


def _scene_from_dict(scenario: dict) -> Any:
    from pdms import scene_from_dict

    scene = scene_from_dict(scenario)
    check_scoring_scene(scene)
    return scene


def _score(scoring_scene: Any, poses: np.ndarray, details: bool = False) -> Any:
    from pdms import score

    return score(scoring_scene, poses[None], details=details)


# Per-process worker for the process-pool backend.
_PROCESS_WORKER: dict[str, Worker] = {}


def _init_process(spec: AgentSpec, split: Split, paths: DataPaths, cache_dir: Path, batch_size: int,
                  threads: int, gpus: tuple[str, ...] = (), parent_pid: int | None = None) -> None:
    """Pool initializer. An agent that cannot be built (bad checkpoint, device, ...) must not break the pool
    (`BrokenProcessPool` hides the reason): the error is kept and raised by every task, so the parent reports it."""
    import multiprocessing as mp

    from pdms.parallel import die_with_parent

    if parent_pid is not None:
        die_with_parent(parent_pid)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    if gpus:  # before anything imports torch in this fresh (spawned) process
        identity = getattr(mp.current_process(), "_identity", ()) or (1,)
        os.environ["CUDA_VISIBLE_DEVICES"] = gpus[(identity[0] - 1) % len(gpus)]
    try:
        _PROCESS_WORKER["worker"] = Worker(spec, split, paths, cache_dir, batch_size)
    except Exception as err:  # noqa: BLE001 - reported by _run_in_process
        message = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
        _PROCESS_WORKER["error"] = EvaluationError(message or type(err).__name__)


def _run_in_process(task: LogTask) -> TaskResult:
    if "error" in _PROCESS_WORKER:
        raise _PROCESS_WORKER["error"]
    return _PROCESS_WORKER["worker"].run(task)


class _RayWorker:  # wrapped with ray.remote lazily
    def __init__(self, spec: AgentSpec, split: Split, paths: DataPaths, cache_dir: Path, batch_size: int):
        self.worker = Worker(spec, split, paths, cache_dir, batch_size)

    def run(self, task: LogTask) -> TaskResult:
        return self.worker.run(task)


# ------------------------------------------------------------------------------------------------ backends


def _iter_local(tasks: Sequence[LogTask], make_worker: tuple, workers: int,
                gpus: tuple[str, ...] = ()) -> Iterable[TaskResult]:
    if workers == 1 or len(tasks) <= 1:
        worker = Worker(*make_worker)
        for task in tasks:
            yield worker.run(task)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    threads = max(1, (os.cpu_count() or 1) // workers)
    # spawn, not fork: agents hold torch state and threads that must not be forked.
    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=mp.get_context("spawn"),
                             initializer=_init_process, initargs=(*make_worker, threads, tuple(gpus), os.getpid())) as pool:
        futures = [pool.submit(_run_in_process, task) for task in tasks]
        try:
            for future in as_completed(futures):
                yield future.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


RAY_GCS_PORT = 6379  # Ray's default head-node (GCS) port: `ray start --head`
RAY_CLIENT_PORT = 10001  # Ray Client's default port: ray://host


def probe_ray_address(address: str, timeout_s: float) -> None:
    """EvaluationError unless a TCP connection to the Ray head node of `address` opens within `timeout_s`.

    `ray.init` retries an unreachable head for minutes; this check fails fast with the address in the message.
    Forms: ``host:port`` / ``host`` (the GCS, port 6379) and ``ray://host[:port]`` (Ray Client, port 10001).
    """
    import socket

    client = address.startswith("ray://")
    rest = address[len("ray://"):] if client else address
    host, sep, port_text = rest.rstrip("/").rpartition(":")
    if not sep:
        host, port_text = rest.rstrip("/"), ""
    try:
        port = int(port_text) if port_text else (RAY_CLIENT_PORT if client else RAY_GCS_PORT)
    except ValueError:
        raise EvaluationError(f"--ray {address!r}: the port {port_text!r} is not a number") from None
    if not host:
        raise EvaluationError(f"--ray {address!r}: no host name")
    try:
        with socket.create_connection((host.strip("[]"), port), timeout=timeout_s):
            pass
    except socket.timeout:
        raise EvaluationError(f"cannot reach the Ray cluster at {address!r} ({host}:{port}): no answer within "
                              f"{timeout_s:g} s (see --ray-timeout)") from None
    except OSError as err:
        raise EvaluationError(f"cannot reach the Ray cluster at {address!r} ({host}:{port}): "
                              f"{err.strerror or err}") from None


def _iter_ray(tasks: Sequence[LogTask], make_worker: tuple, address: str, workers: int,
              gpus_per_worker: float = 0.0, timeout_s: float = 60.0) -> Iterable[TaskResult]:
    try:
        import ray
        from ray.util import ActorPool
    except ImportError:
        raise EvaluationError("--ray needs Ray: pip install 'ray>=2.9' (or pip install 'diffadapter-vla[ray]')") from None
    if address not in ("local", "auto"):
        probe_ray_address(address, timeout_s)
    ray.init(address=None if address == "local" else address, ignore_reinit_error=True, log_to_driver=False)
    try:
        n_actors = workers if workers > 1 else max(1, int(ray.cluster_resources().get("CPU", 1)))
        actor_cls = ray.remote(num_cpus=1, num_gpus=gpus_per_worker)(_RayWorker)
        actors = [actor_cls.remote(*make_worker) for _ in range(min(n_actors, len(tasks)))]
        pool = ActorPool(actors)
        yield from pool.map_unordered(lambda actor, task: actor.run.remote(task), list(tasks))
    finally:
        ray.shutdown()


# ------------------------------------------------------------------------------------------------ driver


def default_out_dir(cfg: EvalConfig, paths: DataPaths) -> Path:
    base = paths.exp_root if paths.exp_root is not None else Path.cwd()
    agent = cfg.agent.replace(":", "_").replace("/", "_").replace(".", "_")
    split = Path(cfg.split).stem
    return base / "pdms_eval" / f"{agent}-{split}"


def plan_tasks(per_log: Mapping[str, Sequence[str]], done: set[str], chunk: int) -> list[LogTask]:
    """Per-log tasks of the tokens not yet done, each at most `chunk` tokens (so an interruption loses little)."""
    tasks = []
    for log_name, tokens in per_log.items():
        todo = [t for t in tokens if t not in done]
        for i in range(0, len(todo), chunk):
            tasks.append(LogTask(log_name, tuple(todo[i:i + chunk])))
    return tasks


def _run_identity(cfg: EvalConfig, spec: AgentSpec) -> dict[str, Any]:
    return {"agent": spec.path, "agent_kwargs": {k: v for k, v in sorted(spec.kwargs.items()) if k != "device"},
            "split": cfg.split, "max_scenes": cfg.max_scenes}


def _check_run_file(out: Path, identity: dict[str, Any]) -> None:
    run_file = out / "run.json"
    if run_file.exists():
        try:
            previous = json.loads(run_file.read_text())
        except json.JSONDecodeError:
            raise EvaluationError(f"{run_file} is corrupt; delete {out} to start over") from None
        if previous != identity:
            diff = {k: (previous.get(k), identity.get(k)) for k in identity if previous.get(k) != identity.get(k)}
            raise EvaluationError(f"{out} holds results of another run (differs in {diff}); "
                                  f"use another --out or delete the folder")
    else:
        out.mkdir(parents=True, exist_ok=True)
        tmp = run_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(identity, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, run_file)


def _read_failures(path: Path) -> list[dict]:
    if not path.exists():
        return []
    import pandas as pd

    return pd.read_csv(path, dtype=str, keep_default_na=False).to_dict("records")


def _write_failures(path: Path, failures: Sequence[dict]) -> None:
    import pandas as pd

    tmp = path.with_suffix(".tmp")
    pd.DataFrame(list(failures), columns=["token", "log_name", "stage", "error"]).to_csv(tmp, index=False)
    os.replace(tmp, path)


def summarize(rows: Sequence[Mapping]) -> dict[str, Any]:
    """Means of the metrics over the valid rows (NAVSIM's average row), plus counts."""
    means = mean_metrics(rows)
    return {
        "scenes": len(rows),
        "valid": int(sum(bool(r["valid"]) for r in rows)),
        **{short: means[col] for short, col in SUMMARY_COLUMNS},
    }


def format_summary_table(summaries: Mapping[str, Mapping[str, Any]]) -> str:
    """A plain-text table, one line per named summary, metrics in percent (as NAVSIM papers report them)."""
    names = list(summaries)
    width = max([len("agent")] + [len(n) for n in names])
    head = f"{'agent':<{width}}  " + "  ".join(f"{s:>6}" for s, _ in SUMMARY_COLUMNS) + "  scenes"
    lines = [head, "-" * len(head)]
    for name in names:
        s = summaries[name]
        cells = "  ".join(f"{100 * s[k]:6.1f}" if not math.isnan(s[k]) else f"{'nan':>6}" for k, _ in SUMMARY_COLUMNS)
        lines.append(f"{name:<{width}}  {cells}  {s['valid']}/{s['scenes']}")
    return "\n".join(lines)


@dataclass
class ResumeState:
    """What an earlier run in the same `--out` finished: rows, trajectories and failures of the same tokens."""

    rows: list[dict]  # NAVSIM result rows of finished tokens
    trajectories: dict[str, np.ndarray]  # token -> (8, 3) of every valid finished row
    failures: list[dict]  # one entry per invalid finished row
    dropped: list[str]  # tokens found in scores.csv but not finished consistently (scored again)


class _ResultFiles(IncrementalResults):
    """`IncrementalResults` that writes the side files (trajectories, failures) *before* `scores.csv`.

    A resume trusts `scores.csv` only where the side files agree with it (see `read_resume_state`), so a kill at
    any point between the writes leaves a folder that resumes exactly: nothing lost, nothing duplicated.
    """

    def __init__(self, *args: Any, write_side_files: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._write_side_files = write_side_files

    def flush(self) -> None:
        self._write_side_files()
        super().flush()


def _strip_torn_line(path: Path) -> str | None:
    """Cut a last line that has no newline (a file torn while written by something else); returns that line."""
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return None
    cut = data.rfind(b"\n") + 1
    tmp = path.with_suffix(".torn.tmp")
    tmp.write_bytes(data[:cut])
    os.replace(tmp, path)
    return data[cut:].decode("utf-8", "replace")


def read_resume_state(out: Path, wanted: set[str]) -> ResumeState:
    """The finished tokens of `out` (restricted to `wanted`) with their trajectories and failures.

    A row of `scores.csv` counts as finished only when it is whole and its side-file entry exists: a valid row
    needs finite metrics and a trajectory in `trajectories.csv`, an invalid row a line in `failures.csv`. Any
    other row (torn, NaN metrics, side entry missing) is dropped and scored again; side entries of tokens
    that are not finished are dropped too, so the rewritten files hold each token once.
    """
    from pdms.csv_io import AVERAGE_TOKEN, METRIC_COLUMNS, TrajectoryCSVError

    csv_path, traj_path, fail_path = out / "scores.csv", out / "trajectories.csv", out / "failures.csv"
    dropped: list[str] = []
    rows: list[dict] = []
    if csv_path.exists():
        if not csv_path.is_file():
            raise EvaluationError(f"{csv_path} is not a file")
        torn = _strip_torn_line(csv_path)
        torn_token = torn.split(",")[1] if torn and torn.count(",") >= 1 else torn
        if torn_token and torn_token != AVERAGE_TOKEN:
            dropped.append(torn_token)
        try:
            rows = [r for r in read_results_csv(csv_path) if r["token"] in wanted] if csv_path.stat().st_size else []
        except TrajectoryCSVError as err:
            raise EvaluationError(f"cannot resume from {csv_path}: {err}; delete {out} to start over") from None
    trajectories: dict[str, np.ndarray] = {}
    if traj_path.exists():
        try:
            trajectories = dict(read_trajectories(traj_path).trajectories)
        except TrajectoryCSVError:
            trajectories = {}  # unreadable: every valid row is scored again
    try:
        failures = {f["token"]: f for f in _read_failures(fail_path)}
    except Exception:  # noqa: BLE001 - an unreadable side file only means those tokens are scored again
        failures = {}
    kept: list[dict] = []
    for row in rows:
        if row["valid"]:
            whole = all(not math.isnan(row[c]) for c in METRIC_COLUMNS)
            ok = whole and row["token"] in trajectories
        else:
            ok = row["token"] in failures
        (kept if ok else dropped).append(row if ok else row["token"])
    done = {r["token"] for r in kept}
    return ResumeState(
        rows=kept,
        trajectories={t: p for t, p in trajectories.items() if t in done},
        failures=[failures[r["token"]] for r in kept if not r["valid"]],
        dropped=[t for t in dropped if t],
    )


def _check_out_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise EvaluationError(f"--out {out} exists and is not a directory")


def evaluate(cfg: EvalConfig) -> EvalResult:
    """Run the whole evaluation described by `cfg` (resuming in `out` if it holds an unfinished run)."""
    from tqdm import tqdm

    paths = resolve_paths(cfg.data_root, cfg.maps_root, cfg.exp_root)
    split = load_split(cfg.split, paths.data_root, paths.devkit_root)
    if cfg.max_scenes is not None:
        split = replace(split, scene_filter=replace(split.scene_filter, max_scenes=cfg.max_scenes))
    spec = AgentSpec.from_name(cfg.agent, checkpoint=cfg.checkpoint, device=cfg.device, **dict(cfg.agent_kwargs))
    out = Path(cfg.out) if cfg.out else default_out_dir(cfg, paths)
    _check_out_dir(out)
    cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else paths.default_cache_dir(split.name)

    per_log = SceneLoader(paths.log_dir(split.data_split), split.scene_filter).get_tokens_list_per_log()
    order = [t for tokens in per_log.values() for t in tokens]
    if not order:
        raise EvaluationError(f"split {split.name!r} selects no scenes")
    _check_run_file(out, _run_identity(cfg, spec))

    csv_path, traj_path, fail_path = out / "scores.csv", out / "trajectories.csv", out / "failures.csv"
    resume = read_resume_state(out, set(order))
    if resume.dropped:
        print(f"pdms-eval: {len(resume.dropped)} row(s) of {csv_path} are torn or lack their trajectory/failure "
              f"entry (e.g. {resume.dropped[0]}); they are scored again", file=sys.stderr)
    done = {r["token"] for r in resume.rows}
    todo = {log: [t for t in tokens if t not in done] for log, tokens in per_log.items()}
    todo = {log: tokens for log, tokens in todo.items() if tokens}

    missing = missing_caches(cache_dir, todo, strict=not cfg.build_missing_caches)
    cache_failures: dict[str, str] = {}
    if missing:
        if not cfg.build_missing_caches:
            raise EvaluationError(f"{len(missing)} scoring caches missing in {cache_dir} (e.g. {missing[0]}); "
                                  f"build them with: navsim-bridge cache --split {cfg.split}")
        cache_failures = build_caches(paths, split, cache_dir, missing, workers=cfg.workers, progress=cfg.progress)

    trajectories = resume.trajectories
    failures = resume.failures
    log_of = {t: log for log, tokens in per_log.items() for t in tokens}
    failed_rows = []
    for token, reason in cache_failures.items():  # scored invalid here, with the caching error as the reason
        failed_rows.append(invalid_row(token))
        failures.append({"token": token, "log_name": log_of.get(token, ""), "stage": "cache", "error": reason})

    def write_side_files() -> None:
        write_trajectories(traj_path, trajectories)
        _write_failures(fail_path, failures)

    store = _ResultFiles(csv_path, order, resume.rows, cfg.flush_interval_s, write_side_files=write_side_files)
    if failed_rows:
        store.add(failed_rows)
    skip = done | set(cache_failures)
    tasks = plan_tasks(per_log, skip, chunk=4 * cfg.batch_size)
    make_worker = (spec, split, paths, cache_dir, cfg.batch_size)
    backend = (_iter_ray(tasks, make_worker, cfg.ray_address, cfg.workers, cfg.gpus_per_worker, cfg.ray_timeout_s)
               if cfg.ray_address
               else _iter_local(tasks, make_worker, cfg.workers, cfg.gpus))
    bar = tqdm(total=len(order), initial=len(skip), unit="scene", desc=f"pdms-eval {split.name}",
               disable=None if cfg.progress is None else not cfg.progress, dynamic_ncols=True)
    try:
        for result in backend:
            trajectories.update(result.trajectories)
            failures.extend(result.failures)
            store.add(result.rows)
            bar.update(len(result.rows))
    finally:
        bar.close()
        store.flush()
    rows = store.rows()
    summary = summarize(rows)
    summary_path = out / "summary.json"
    tmp = summary_path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"agent": spec.path, "split": split.name, **summary}, indent=2) + "\n")
    os.replace(tmp, summary_path)
    plots = []
    if cfg.plots or cfg.plot_tokens:
        from .bev import render_plots

        plots = render_plots(out / "bev", rows, trajectories, cache_dir, per_log, cfg.plots, cfg.plot_tokens,
                             title=f"{cfg.agent} on {split.name}")
    return EvalResult(out, csv_path, rows, summary, plots, skipped=len(done))
