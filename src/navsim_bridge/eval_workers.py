"""`pdms-eval`'s workers and backends: one `Worker` (an agent plus the scoring of its trajectories) per process,
running per-log tasks in this process, a pool of spawned processes, or Ray actors.

A task is some tokens of one log (`LogTask`); its result (`TaskResult`) holds NAVSIM rows (`pdms.results`: v1.1's,
or v2's one-stage rows with EC left empty under ``metric="epdms"``), the agent's trajectories, the failures
(stage and reason of every token that became an invalid row) and, for EPDMS, each scored token's
`pdms.epdms_frames.ECFrame` (the driver computes EC across tokens at the end). One bad
scene never ends a run. The driver, `navsim_bridge.evaluate`, plans the tasks and keeps the result files.
"""
from __future__ import annotations

import contextlib
import gc
import itertools
import os
import sys
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

import pdms
from pdms.epdms import score_epdms
from pdms.epdms_frames import ECFrame
from pdms.parallel import die_with_parent
from pdms.results import TABLES, invalid_row, result_rows

from .agent_registry import AgentSpec
from .cache.reader import ScoringCache, check_scoring_scene
from .paths import DataPaths
from .scenes import SceneLoader, Split

CAMERA_ATTRS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")


class EvaluationError(ValueError):
    """The evaluation cannot start or continue (bad split, out folder of another run, ...)."""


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
    frames: dict[str, ECFrame] = field(default_factory=dict)  # EPDMS: token -> what EC needs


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

    def __init__(self, spec: AgentSpec, split: Split, paths: DataPaths, cache_dir: Path, batch_size: int,
                 metric: str = "pdms"):
        self.metric = metric
        self.table = TABLES[metric]
        self.agent = spec.build()
        self.split = split
        self.paths = paths
        self.cache = ScoringCache(cache_dir, log_capacity=1, strict=True)  # a task holds tokens of one log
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
        if not self.cache.is_navsim:  # a NAVSIM folder is read per token
            self.cache.log(task.log_name)  # an unreadable cache file fails the task here, naming the file
        for i in range(0, len(task.tokens), self.batch_size):
            self._run_batch(loader, task.tokens[i:i + self.batch_size], task.log_name, result)
        result.seconds = time.perf_counter() - start
        return result

    def _fail(self, result: TaskResult, token: str, log_name: str, stage: str, err: BaseException) -> None:
        frame = traceback.extract_tb(err.__traceback__)[-1:] if err.__traceback__ else []
        where = f" ({Path(frame[0].filename).name}:{frame[0].lineno})" if frame else ""
        result.rows.append(invalid_row(token, self.table))
        result.failures.append({"token": token, "log_name": log_name, "stage": stage,
                                "error": f"{type(err).__name__}: {err}{where}"})

    def _run_batch(self, loader: SceneLoader, tokens: Sequence[str], log_name: str, result: TaskResult) -> None:
        ready: list[tuple[str, Any, Any, Any]] = []  # token, agent input, scene for the agent, scoring scene
        for token in tokens:
            stage = "load"
            try:
                window = loader.get_scene(token)
                scoring_scene = check_scoring_scene(self.cache.scene(token, log_name))
                scenario = self.cache.scenario(token, log_name) if self.requires_scene else None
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
                rows, frame = score_rows(scoring_scene, traj, token, self.metric)
            except Exception as err:
                self._fail(result, token, log_name, "score", err)
                continue
            result.rows.extend(rows)
            result.trajectories[token] = traj
            if frame is not None:
                result.frames[token] = frame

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


def score_trajectory(scoring_scene: Any, poses: np.ndarray, details: bool = False) -> Any:
    """``pdms.score`` of one (8, 3) trajectory."""
    return pdms.score(scoring_scene, poses[None], details=details)


def score_rows(scoring_scene: Any, poses: np.ndarray, token: str, metric: str) -> tuple[list[dict], ECFrame | None]:
    """The result row of one (8, 3) trajectory: v1.1 PDMS, or EPDMS without EC plus the token's EC frame."""
    if metric == "epdms":
        return score_epdms(scoring_scene, poses[None]).rows(token), ECFrame.of(scoring_scene)
    return result_rows(score_trajectory(scoring_scene, poses), [token]), None


# The process-pool backend's state in each worker process: the Worker of the evaluation it runs now.
_PROCESS_WORKER: dict[str, Any] = {}


def limit_threads(threads: int) -> None:
    """At most `threads` compute threads in this process, whether or not torch is imported yet.

    The environment variables only reach a torch imported after them. A spawned worker imports its parent's main
    module first (`diffadapter-demo`'s imports torch), so torch may already run one thread per core: two workers of
    two threads on two cores took 4x as long as one worker (a DiffAdapter agent on 175 navtest scenes, 85 s
    against 20 s).
    """
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(threads))
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


def _init_process(threads: int, gpus: tuple[str, ...] = (), parent_pid: int | None = None) -> None:
    """Pool initializer: the process's threads and GPU, and its end with the parent."""
    import multiprocessing as mp

    if parent_pid is not None:
        die_with_parent(parent_pid)
    limit_threads(threads)
    if gpus:  # before anything imports torch in this fresh (spawned) process
        identity = getattr(mp.current_process(), "_identity", ()) or (1,)
        os.environ["CUDA_VISIBLE_DEVICES"] = gpus[(identity[0] - 1) % len(gpus)]


def _run_in_process(job: int, make_worker: tuple, task: LogTask) -> TaskResult:
    """One task of evaluation `job`. The process builds that evaluation's Worker at its first task (dropping the
    previous evaluation's). An agent that cannot be built (bad checkpoint, device, ...) fails every task of its
    evaluation with the same EvaluationError, which the parent reports."""
    if _PROCESS_WORKER.get("job") != job:
        _PROCESS_WORKER.clear()
        gc.collect()  # the previous agent (and, on a GPU, its memory) is freed before the next one is built
        _PROCESS_WORKER["job"] = job
        try:
            _PROCESS_WORKER["worker"] = Worker(*make_worker)
        except Exception as err:  # noqa: BLE001 - raised by every task of this job
            message = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
            _PROCESS_WORKER["error"] = EvaluationError(message or type(err).__name__)
    if "error" in _PROCESS_WORKER:
        raise _PROCESS_WORKER["error"]
    return _PROCESS_WORKER["worker"].run(task)


class _RayWorker:  # wrapped with ray.remote lazily
    def __init__(self, spec: AgentSpec, split: Split, paths: DataPaths, cache_dir: Path, batch_size: int,
                 metric: str = "pdms"):
        self.worker = Worker(spec, split, paths, cache_dir, batch_size, metric)

    def run(self, task: LogTask) -> TaskResult:
        return self.worker.run(task)


# ------------------------------------------------------------------------------------------------ backends


class LocalPool:
    """Spawned worker processes that run the tasks of one evaluation after another (`run`).

    Each process imports torch and the agents' modules once and keeps them, so a caller that evaluates several
    agents (`diffadapter-demo`: seven) pays for starting the processes once, not once per agent. A process
    builds an evaluation's agent at its first task of that evaluation. Spawned, not forked: agents hold torch
    state and threads that must not be forked. The processes end with the pool (`close`, or leaving a ``with``
    block) and with their parent.

    Args:
        workers: processes.
        gpus: worker k sees only GPU ``gpus[k % len(gpus)]`` (CUDA_VISIBLE_DEVICES).
        threads: compute threads per process (default: the cores shared out, at least 1).
    """

    def __init__(self, workers: int, gpus: tuple[str, ...] = (), threads: int | None = None) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if workers < 1:
            raise EvaluationError(f"workers must be >= 1, got {workers}")
        threads = threads if threads is not None else max(1, (os.cpu_count() or 1) // workers)
        self._executor = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                             initializer=_init_process, initargs=(threads, tuple(gpus), os.getpid()))
        self._jobs = itertools.count()

    def run(self, tasks: Sequence[LogTask], make_worker: tuple) -> Iterable[TaskResult]:
        """The results of one evaluation's tasks, as they finish; `make_worker`: `Worker`'s arguments."""
        from concurrent.futures import as_completed

        job = next(self._jobs)
        futures = [self._executor.submit(_run_in_process, job, make_worker, task) for task in tasks]
        try:
            for future in as_completed(futures):
                yield future.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "LocalPool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


@contextlib.contextmanager
def shared_pool(workers: int, gpus: tuple[str, ...] = ()) -> Iterator[LocalPool | None]:
    """A `LocalPool` of `workers` processes for several evaluations, closed on leaving; None for one worker (each
    evaluation then runs in this process, as `evaluate` does with `workers=1`)."""
    if workers <= 1:
        yield None
        return
    with LocalPool(workers, gpus) as pool:
        yield pool


def iter_local(tasks: Sequence[LogTask], make_worker: tuple, workers: int,
               gpus: tuple[str, ...] = ()) -> Iterable[TaskResult]:
    """One evaluation's tasks in this process (`workers` 1, or a single task) or in a pool of its own."""
    if workers == 1 or len(tasks) <= 1:
        worker = Worker(*make_worker)
        for task in tasks:
            yield worker.run(task)
        return
    threads = max(1, (os.cpu_count() or 1) // workers)
    with LocalPool(min(workers, len(tasks)), gpus, threads) as pool:
        yield from pool.run(tasks, make_worker)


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


def iter_ray(tasks: Sequence[LogTask], make_worker: tuple, address: str, workers: int,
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
