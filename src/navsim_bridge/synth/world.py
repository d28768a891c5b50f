"""``write_world``: the synthetic dataset root, in the formats NAVSIM and nuPlan read.

Layout written under ``out``::

    navsim_logs/{trainval,test}/<log_name>.pkl        List[frame dict], one per 2 Hz key frame
    sensor_blobs/{trainval,test}/<log_name>/CAM_F0/<token>.jpg
    maps/nuplan-maps-v1.0.json, maps/.maplocks/, maps/<city>/<version>/map.gpkg   (all four cities)
    splits/navtrain.yaml, splits/navtest.yaml         scene filters (disjoint logs)
    world.json                                        manifest (seed, options, per-log summary)

Everything is a pure function of the seed and the options.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import shutil
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pdms.safe_pickle import dump_portable

from ..maps.builder import MapBuilder
from ..maps.schema import CITIES, NUPLAN_MAP_VERSION
from ..maps.writer import write_maps_root
from .frames import CAMERA_NAMES, FrameOptions, build_log_frames
from .layouts import build_corridor, build_intersection
from .scenario import SIGNAL_RULES, plan_log
from .splits import SCENE_FRAMES, write_split

__all__ = ["WorldConfig", "write_world", "add_synth_arguments", "run_synth", "cli_synth", "SIZES"]

#: named sizes (number of scenes) for ``--size``
SIZES = {"tiny": 24, "small": 240, "medium": 2400, "large": 12000}
_SPLIT_FOLDERS = {"navtrain": "trainval", "navtest": "test"}
_OWNED = ("navsim_logs", "sensor_blobs", "maps", "splits", "world.json")


@dataclass(frozen=True)
class WorldConfig:
    n_scenes: int = 240                 # at least this many 14-frame scenes (frame_interval 1), over both splits
    seed: int = 0
    frames_per_log: int | None = None   # 2 Hz key frames per log; None: 40 (20 s), fewer for tiny worlds
    test_fraction: float = 0.25         # share of logs in navtest (at least one log each)
    frames: FrameOptions = field(default_factory=FrameOptions)
    render: bool = True                 # write camera JPEGs
    intersection_share: float = 0.4     # share of logs on signalised junctions (else corridors)
    # signal rule (navsim_bridge.synth.scenario.SIGNAL_RULES): "clearance" holds a red onset until the group's
    # connectors are clear and makes some egos stop at a red light; "fixed-time" reproduces the first worlds
    signals: str = "clearance"
    workers: int = 1                    # processes writing logs (forked; the result does not depend on it)
    # write only these log indices (every log is still planned, so each written log, its split and the maps
    # are those of the whole world); None: all
    only_logs: tuple[int, ...] | None = None

    def log_plan(self) -> tuple[int, int]:
        """(number of logs, frames per log)."""
        if self.n_scenes < 1:
            raise ValueError(f"n_scenes must be >= 1, got {self.n_scenes}")
        per_log = SCENE_FRAMES - 1
        if self.frames_per_log is not None:
            if self.frames_per_log < SCENE_FRAMES:
                raise ValueError(f"frames_per_log must be >= {SCENE_FRAMES} (one scene), got {self.frames_per_log}")
            return max(2, math.ceil(self.n_scenes / (self.frames_per_log - per_log))), self.frames_per_log
        n_logs = max(4, math.ceil(self.n_scenes / (40 - per_log)))
        return n_logs, min(40, per_log + math.ceil(self.n_scenes / n_logs))


def _prepare(out: Path, overwrite: bool) -> None:
    existing = [p for p in _OWNED if (out / p).exists()]
    if existing and not overwrite:
        raise ValueError(f"{out} already holds a world ({', '.join(existing)}); pass overwrite=True / --overwrite")
    for p in existing:
        target = out / p
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    out.mkdir(parents=True, exist_ok=True)


@dataclass
class _LogJob:
    index: int
    city: str
    layout: object
    rng: np.random.Generator
    log_name: str
    split: str


_JOBS: list[_LogJob] = []  # set before forking workers (read by _run_job)


def _run_job(job_index: int, out: Path, config: WorldConfig, n_frames: int) -> tuple[dict, list[dict]]:
    """Simulate, render and pickle one log; returns its manifest entry and the frame fields splits need."""
    job = _JOBS[job_index]
    duration = (n_frames - 1) * 0.5
    plan = plan_log(job.layout, job.rng, job.log_name, duration, config.signals)
    folder = _SPLIT_FOLDERS[job.split]
    sensor_dir = out / "sensor_blobs" / folder if config.render else None
    frames = build_log_frames(plan, job.log_name, job.city, n_frames, sensor_dir, config.frames, config.seed,
                              job.index)
    pkl = out / "navsim_logs" / folder / f"{job.log_name}.pkl"
    pkl.parent.mkdir(parents=True, exist_ok=True)
    with open(pkl, "wb") as fh:
        dump_portable(frames, fh)  # numpy-1 global names: NAVSIM's numpy 1.23 reads it whatever numpy writes
    kinds: dict[str, int] = {}
    for a in plan.actors[1:]:
        kinds[a.kind] = kinds.get(a.kind, 0) + 1
    entry = {"log_name": job.log_name, "split": job.split, "data_split": folder, "map_location": job.city,
             "layout": job.layout.kind, "frames": n_frames, "actors": dict(sorted(kinds.items())),
             "ego_distance_m": round(float(np.linalg.norm(np.diff(plan.states[0, :, :2], axis=0), axis=1).sum()), 3)}
    if plan.lights is not None:
        entry["red_stop"] = plan.red_stop
    light = [{k: f[k] for k in ("token", "log_name", "roadblock_ids")} for f in frames]
    return entry, light


def write_world(out: str | Path, config: WorldConfig = WorldConfig(), overwrite: bool = False,
                progress: bool = False) -> dict:
    """Write a synthetic world to ``out``; returns the manifest (also saved as ``world.json``).

    Layouts are built first (they share one MapBuilder per city); logs are then simulated, rendered and
    written independently, in ``config.workers`` forked processes when more than one is asked for. Each log
    draws from its own generator, so the result does not depend on the number of workers.
    """
    global _JOBS
    out = Path(out)
    if config.signals not in SIGNAL_RULES:
        raise ValueError(f"signals must be one of {list(SIGNAL_RULES)}, got {config.signals!r}")
    _prepare(out, overwrite)
    n_logs, n_frames = config.log_plan()
    rng = np.random.default_rng(config.seed)
    cities = sorted(CITIES)
    builders = {c: MapBuilder(next_id=1000 + 1_000_000 * k) for k, c in enumerate(cities)}
    n_test = min(n_logs - 1, max(1, round(n_logs * config.test_fraction)))
    test_logs = set(rng.permutation(n_logs)[:n_test].tolist())
    per_city: dict[str, int] = {}
    jobs = []
    for i in range(n_logs):
        city = cities[i % len(cities)]
        j = per_city[city] = per_city.get(city, -1) + 1
        ox, oy = CITIES[city].origin_xy
        placement = (ox + (j % 8) * 1500.0, oy + (j // 8) * 1500.0, float(rng.uniform(-np.pi, np.pi)))
        log_rng = np.random.default_rng([config.seed, i])
        if log_rng.random() < config.intersection_share:
            layout = build_intersection(builders[city], placement, log_rng, n_arms=4 if log_rng.random() < 0.7 else 3)
        else:
            layout = build_corridor(builders[city], placement, log_rng)
        jobs.append(_LogJob(i, city, layout, log_rng, f"synth-{config.seed:04d}-{i:05d}-{layout.kind}",
                            "navtest" if i in test_logs else "navtrain"))
    _JOBS = jobs
    chosen = list(range(n_logs)) if config.only_logs is None else sorted(set(config.only_logs))
    if chosen and not 0 <= chosen[0] <= chosen[-1] < n_logs:
        raise ValueError(f"only_logs must index the world's {n_logs} logs, got {list(config.only_logs)}")
    try:
        if config.workers > 1 and "fork" in mp.get_all_start_methods():
            with mp.get_context("fork").Pool(min(config.workers, max(1, len(chosen)))) as pool:
                results = pool.starmap(_run_job, [(i, out, config, n_frames) for i in chosen], chunksize=1)
        else:
            results = []
            for k, i in enumerate(chosen):
                results.append(_run_job(i, out, config, n_frames))
                if progress:
                    print(f"[synth] log {k + 1}/{len(chosen)} {jobs[i].log_name} ({jobs[i].city}, {jobs[i].split})",
                          file=sys.stderr)
    finally:
        _JOBS = []
    write_maps_root(out / "maps", {c: b.layers() for c, b in builders.items()})
    splits: dict[str, list[list[dict]]] = {"navtrain": [], "navtest": []}
    for (entry, light) in results:
        splits[entry["split"]].append(light)
    counts = {name: write_split(out / "splits" / f"{name}.yaml", name, _SPLIT_FOLDERS[name], frame_lists)
              for name, frame_lists in splits.items()}
    manifest = {
        "generator": "navsim_bridge.synth", "seed": config.seed, "map_version": NUPLAN_MAP_VERSION,
        "n_logs": n_logs, "frames_per_log": n_frames, "scenes": counts,
        "config": {k: v for k, v in asdict(config).items() if k not in ("frames", "workers", "only_logs")}
        | {"frames": asdict(config.frames)} | ({} if config.only_logs is None else {"only_logs": chosen}),
        "logs": [entry for entry, _ in results],
    }
    (out / "world.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return manifest


def add_synth_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``synth`` options (used by ``navsim-bridge synth``)."""
    parser.add_argument("--out", required=True, help="dataset root to write")
    parser.add_argument("--scenes", type=int, default=None, help="at least this many scenes (default: --size)")
    parser.add_argument("--size", choices=sorted(SIZES), default="small", help="named size: " +
                        ", ".join(f"{k}={v}" for k, v in SIZES.items()))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames-per-log", type=int, default=None, help="2 Hz frames per log (default 40)")
    parser.add_argument("--image-size", default="640x360", help="CAM_F0 WIDTHxHEIGHT in pixels")
    parser.add_argument("--cameras", default="CAM_F0", help="comma-separated cameras to render")
    parser.add_argument("--no-images", action="store_true", help="write no JPEGs (logs and maps only)")
    parser.add_argument("--test-fraction", type=float, default=0.25)
    parser.add_argument("--signals", choices=SIGNAL_RULES, default=WorldConfig.signals,
                        help="signal rule: clearance (no vehicle in a connector while it is red; some egos stop "
                        "at a red light) or fixed-time (the first worlds' rule) (default: %(default)s)")
    parser.add_argument("--workers", type=int, default=1, help="parallel processes (logs are independent)")
    parser.add_argument("--overwrite", action="store_true", help="replace a world already in --out")
    return parser


def _config_from_args(args: argparse.Namespace) -> WorldConfig:
    try:
        w, h = (int(v) for v in str(args.image_size).lower().split("x"))
    except ValueError:
        raise ValueError(f"--image-size must look like 640x360, got {args.image_size!r}") from None
    if w < 64 or h < 64:
        raise ValueError(f"--image-size must be at least 64x64, got {w}x{h}")
    cams = tuple(c.strip() for c in str(args.cameras).split(",") if c.strip())
    unknown = [c for c in cams if c not in CAMERA_NAMES]
    if unknown:
        raise ValueError(f"--cameras: unknown {unknown}; known {list(CAMERA_NAMES)}")
    if not 0.0 < args.test_fraction < 1.0:
        raise ValueError(f"--test-fraction must be in (0, 1), got {args.test_fraction}")
    scenes = args.scenes if args.scenes is not None else SIZES[args.size]
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    return WorldConfig(n_scenes=scenes, seed=args.seed, frames_per_log=args.frames_per_log,
                       test_fraction=args.test_fraction, render=not args.no_images, workers=args.workers,
                       signals=args.signals,
                       frames=FrameOptions(image_width=w, image_height=h, render_cameras=cams))


def run_synth(args: argparse.Namespace) -> int:
    """Run ``synth`` from parsed arguments; prints a one-line summary. Raises ValueError on bad input."""
    manifest = write_world(args.out, _config_from_args(args), overwrite=args.overwrite, progress=True)
    print(f"wrote {manifest['n_logs']} logs x {manifest['frames_per_log']} frames to {args.out}: "
          f"navtrain {manifest['scenes']['navtrain']} scenes, navtest {manifest['scenes']['navtest']} scenes")
    return 0


def cli_synth(argv: list[str] | None = None) -> int:
    """Standalone entry: ``python -m navsim_bridge.synth --out DIR [--scenes N] [--seed S]``."""
    parser = add_synth_arguments(argparse.ArgumentParser(prog="navsim-bridge synth", description=__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    try:
        return run_synth(args)
    except (ValueError, OSError) as exc:
        print(f"navsim-bridge synth: error: {exc}", file=sys.stderr)
        return 2
