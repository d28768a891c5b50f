"""SFT vs DiffGRPO on the synthetic world: navtest PDMS with deterministic 5-step sampling, over 3 RFT seeds.

One command runs everything (world, SFT, RFT per seed, evaluations) and writes ``results.json``,
``results.md`` and ``rft_experiment.png`` to ``--out``::

    python scripts/rft_experiment.py --out runs/rft_experiment

Every stage resumes: a finished RFT run or evaluation found in ``--out`` is reused, so re-running the command
only computes what is missing. Start from a finished README demo (its world, caches and trained tiny agent)::

    python scripts/rft_experiment.py --out runs/rft_experiment --from-demo diffadapter-demo

or from any world and SFT run (``--data-root``, ``--exp-root``, ``--sft-checkpoint``). With ``--rft-log-share F``
the script splits navtrain by log into ``navtrain_sft`` (SFT, trained here with the demo's recipe) and
``navtrain_rft`` (a share F of the logs, RFT only), so RFT optimises scenes the SFT policy has not memorised
(docs/diffgrpo.md, "Results").

Protocol. The SFT checkpoint is evaluated on navtest with ``pdms-eval``'s own path (the agent's deterministic
5-step x0-projection sampler) for each evaluation seed (the seed only sets the initial noise). Each RFT seed
(rollout noise and scene order) starts from the same SFT checkpoint and is evaluated the same way. "Beyond seed
noise" is read as: the mean RFT - SFT difference over the RFT seeds exceeds twice the standard deviation of that
difference across RFT seeds, and every RFT seed improves on SFT. ``sampler_scores`` adds paired figures (same
noise for every policy) of the deterministic and the training sampler on RFT's split and on navtest.

Tiny-world settings differ from the paper's on purpose (docs/diffgrpo.md): learning rates for a tiny head
trained at lr 2e-3, a few epochs instead of 10, frozen VLM caches kept across steps, and one torch thread per
process (on a shared 2-core machine multi-threaded torch spends most of its time waiting).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch


def parse_args(argv=None) -> argparse.Namespace:
    args = _parser().parse_args(argv)
    if args.from_demo:
        demo = Path(args.from_demo)
        if not (demo / "runs" / "diffadapter-tiny").is_dir():
            raise SystemExit(f"rft_experiment: {demo} holds no finished demo (no runs/diffadapter-tiny); run "
                             f"`diffadapter-demo --out {demo}` first")
        args.data_root = args.data_root or str(demo / "data")
        if not args.blank_camera:  # the demo's caches and agent saw the real camera frames
            args.exp_root = args.exp_root or str(demo)
            args.sft_checkpoint = args.sft_checkpoint or str(demo / "runs" / "diffadapter-tiny")
    if args.blank_camera and (args.sft_checkpoint or args.exp_root):
        raise SystemExit("rft_experiment: --blank-camera trains its own SFT agent and caches on the blank world; "
                         "leave out --sft-checkpoint and --exp-root")
    return args


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/rft_experiment", help="experiment directory")
    p.add_argument("--from-demo", metavar="DIR", help="reuse a finished `diffadapter-demo --out DIR`: its world "
                   "(DIR/data), caches (DIR) and trained tiny agent (DIR/runs/diffadapter-tiny) as the SFT checkpoint")
    p.add_argument("--data-root", help="existing synthetic (or real) dataset root; default: write <out>/world")
    p.add_argument("--blank-camera", action="store_true",
                   help="run on a copy of the world whose camera frames are one uniform grey image (SFT and RFT "
                        "then see ego status and history only; see docs/diffgrpo.md, 'Results')")
    p.add_argument("--world-size", default="small", help="size of the world written when --data-root is absent")
    p.add_argument("--exp-root", help="home of the feature and scoring caches (default: <out>/exp)")
    p.add_argument("--sft-checkpoint", help="existing SFT run or checkpoint; default: train one in <out>/sft")
    p.add_argument("--sft-steps", type=int, default=1500, help="SFT optimizer steps when training one (the demo's)")
    p.add_argument("--sft-split", default="navtrain", help="split the SFT checkpoint is trained on (when trained here)")
    p.add_argument("--rft-split", default="navtrain", help="split RFT trains on")
    p.add_argument("--rft-log-share", type=float, default=0.0,
                   help="> 0: hold this share of the navtrain logs out of SFT and run RFT on them only (writes "
                        "splits navtrain_sft / navtrain_rft into the world; see docs/diffgrpo.md)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="RFT seeds")
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[0, 1, 2], help="evaluation noise seeds")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--scenes-per-step", type=int, default=8)
    p.add_argument("--group-size", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--min-lr", type=float, default=1e-5)
    p.add_argument("--bc-weight", type=float, default=0.1)
    p.add_argument("--ref-weight", type=float, default=0.05)
    p.add_argument("--reward-weights", default="5,5,2")
    p.add_argument("--chain-method", default="ddim", choices=("ddim", "x0_projection"),
                   help="mean of the rollout transitions (diffadapter-rft --chain-method)")
    p.add_argument("--eta", type=float, default=1.0, help="DDIM posterior-std scale of the rollouts")
    p.add_argument("--min-std", type=float, default=0.04, help="exploration-noise floor of the rollouts")
    p.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1)")
    p.add_argument("--jobs", type=int, default=1, help="RFT seeds trained in parallel processes (default 1)")
    p.add_argument("--overfit-scenes", type=int, default=0,
                   help="diagnostic instead of the experiment: RFT on only the first N navtrain scenes for "
                        "--overfit-steps steps (seed: the first of --seeds), printing the group reward per step")
    p.add_argument("--overfit-steps", type=int, default=30)
    p.add_argument("--overfit-first", type=int, default=0, help="index of the first navtrain scene to overfit")
    return p


def ensure_world(args, out: Path) -> Path:
    if args.data_root:
        return Path(args.data_root)
    from navsim_bridge.synth import SIZES, WorldConfig, write_world

    root = out / "world"
    if not (root / "world.json").exists():
        write_world(root, WorldConfig(n_scenes=SIZES[args.world_size], seed=0))
    return root


def blank_camera_world(source: Path, root: Path) -> Path:
    """``root``: the world ``source`` with every camera JPEG replaced by one uniform grey frame of the same size.

    Logs, maps and splits are symbolic links to ``source``; the JPEGs are hard links to one grey file (copies
    where the filesystem refuses links), so the copy costs almost no disk. The real loaders read it unchanged.
    """
    import os
    import shutil

    from PIL import Image

    if (root / "world.json").exists():
        return root
    root.mkdir(parents=True, exist_ok=True)
    for name in ("navsim_logs", "maps", "splits"):
        if (source / name).exists() and not (root / name).exists():
            (root / name).symlink_to((source / name).resolve())
    frames = sorted((source / "sensor_blobs").rglob("*.jpg"))
    if not frames:
        raise SystemExit(f"rft_experiment: {source}/sensor_blobs holds no camera JPEGs")
    grey = root / "grey.jpg"
    Image.new("RGB", Image.open(frames[0]).size, (128, 128, 128)).save(grey, quality=90)
    for path in (source / "sensor_blobs").rglob("*"):
        if not path.is_file():
            continue
        target = root / "sensor_blobs" / path.relative_to(source / "sensor_blobs")
        target.parent.mkdir(parents=True, exist_ok=True)
        origin = grey if path.suffix == ".jpg" else path
        if target.exists():
            continue
        try:
            os.link(origin, target)
        except OSError:
            shutil.copyfile(origin, target)
    (root / "world.json").symlink_to((source / "world.json").resolve())  # last: marks the copy complete
    return root


def ensure_sft(args, data_root: Path, exp_root: Path, out: Path) -> Path:
    if args.sft_checkpoint:
        return Path(args.sft_checkpoint)
    from diffadapter_agent.training.sft import TrainConfig, train

    from diffadapter_agent.demo import DemoConfig

    d = DemoConfig()  # the README demo's recipe for the tiny agent (docs/demo.md)
    result = train(TrainConfig(
        split=args.sft_split, data_root=str(data_root), exp_root=str(exp_root), out=str(out / "sft"),
        val_fraction=0.0, max_steps=args.sft_steps, max_minutes=60.0, batch_size=d.batch_size,
        global_batch=d.batch_size, lr=d.lr, min_lr=d.min_lr, warmup_steps=d.warmup_steps,
        val_every=max(args.sft_steps // 5, 1), pdms_every=-1, memo_condition=True, seed=0, progress=False,
        agent={"seed": 0, "history_scale": d.history_scale,
               "model": {"adapter_dim": d.adapter_dim, "history_mlp_ratio": d.history_mlp_ratio,
                         "num_late_layers": d.num_late_layers, "ego_status_input": d.ego_status_input}}))
    return result.out


def ensure_log_split(args, data_root: Path) -> None:
    """Split navtrain by log into navtrain_sft (SFT) and navtrain_rft (RFT, a share ``--rft-log-share``)."""
    if args.rft_log_share <= 0:
        return
    import yaml

    from navsim_bridge.paths import resolve_paths
    from navsim_bridge.scenes import SceneLoader

    args.sft_split, args.rft_split = "navtrain_sft", "navtrain_rft"
    splits = data_root / "splits"
    if (splits / "navtrain_sft.yaml").is_file() and (splits / "navtrain_rft.yaml").is_file():
        return
    if not 0 < args.rft_log_share < 1:
        raise SystemExit(f"rft_experiment: --rft-log-share must lie in (0, 1), got {args.rft_log_share}")
    base = yaml.safe_load((splits / "navtrain.yaml").read_text())
    per_log = SceneLoader.for_split_name("navtrain", resolve_paths(str(data_root))).get_tokens_list_per_log()
    logs = sorted(per_log)
    rng = np.random.default_rng(0)
    rft_logs = set(rng.choice(logs, size=max(1, round(args.rft_log_share * len(logs))), replace=False).tolist())
    for name, chosen in (("navtrain_sft", [g for g in logs if g not in rft_logs]),
                         ("navtrain_rft", [g for g in logs if g in rft_logs])):
        split = {**base, "name": name, "log_names": chosen, "tokens": [t for g in chosen for t in per_log[g]]}
        (splits / f"{name}.yaml").write_text(yaml.safe_dump(split, sort_keys=False))


def rollout_sampler(args):
    """The stochastic sampler RFT trains on, from the experiment's arguments."""
    from diffadapter_agent.model.diffusion.samplers import StochasticSamplerConfig

    return StochasticSamplerConfig(method=args.chain_method, eta=args.eta, min_std=args.min_std)


def evaluate(checkpoint: Path, seed: int, data_root: Path, exp_root: Path, out: Path) -> dict:
    from navsim_bridge.evaluate import EvalConfig
    from navsim_bridge.evaluate import evaluate as pdms_eval

    result = pdms_eval(EvalConfig(split="navtest", agent="diffadapter", checkpoint=str(checkpoint),
                                  agent_kwargs={"seed": seed}, data_root=str(data_root), exp_root=str(exp_root),
                                  out=str(out), progress=False))
    return {k: float(result.summary[k]) for k in ("NC", "DAC", "TTC", "C", "EP", "PDMS")}


def sampler_scores(checkpoint: Path, data_root: Path, exp_root: Path, chains, split: str = "navtest",
                   samples: int = 8, seed: int = 0) -> dict:
    """Mean PDMS on ``split`` of the deterministic sampler (one draw per scene) and of the *training* sampler
    ``chains`` (a ``StochasticSamplerConfig``; ``samples`` chains per scene -- the quantity RFT maximises).

    The initial noise and the chain noise of scene i come from a generator seeded with ``(seed, i)``, so two
    checkpoints are compared on identical draws (paired). On ``navtrain`` this measures how well RFT optimised
    its own training scenes; on ``navtest`` whether that transfers to unseen logs.
    """
    from navsim_bridge.paths import resolve_paths

    from diffadapter_agent.agent import DiffAdapterAgent
    from diffadapter_agent.model.diffusion.samplers import sample, sample_chain
    from diffadapter_agent.training.rft.model_policy import ModelPolicy
    from diffadapter_agent.training.rft.policy import eps_fn
    from diffadapter_agent.training.rft.rewards import PDMSReward
    from diffadapter_agent.training.rft.run import split_data

    agent = DiffAdapterAgent(checkpoint_path=str(checkpoint))
    agent.initialize()
    paths = resolve_paths(str(data_root), None, str(exp_root))
    tokens, features, scenes = split_data(agent, split, paths, None, None, None, 1, False, exp_root)
    policy = ModelPolicy(agent.model)
    deterministic, stochastic = [], []
    with torch.no_grad():
        for i, token in enumerate(tokens):
            gen = torch.Generator().manual_seed(seed * 100_003 + i)
            cache = policy.prepare_sampling(policy.encode(features(token)))
            x_t = torch.randn((samples + 1, *policy.trajectory_shape), generator=gen)  # row 0: deterministic
            det = sample(eps_fn(policy.predict_eps, cache), agent.schedule, x_t[:1]).trajectory
            chain = sample_chain(eps_fn(policy.predict_eps, cache), agent.schedule, x_t[1:],
                                 chains, generator=gen)
            deterministic.append(agent.normalizer.unnormalize(det.double(), clip=True).numpy())
            stochastic.append(agent.normalizer.unnormalize(chain.trajectory.double(), clip=True).numpy())
    reward = PDMSReward(scenes)
    return {"split": split, "scenes": len(tokens),
            "deterministic": float(reward(tokens, np.stack(deterministic)).score.mean()),
            "stochastic": {k: float(v) for k, v in reward(tokens, np.stack(stochastic)).means().items()}}


def sampler_table(checkpoint: Path, data_root: Path, exp_root: Path, chains, train_split: str) -> dict:
    """:func:`sampler_scores` on RFT's training split (key "train") and on navtest."""
    return {"train": sampler_scores(checkpoint, data_root, exp_root, chains, train_split),
            "navtest": sampler_scores(checkpoint, data_root, exp_root, chains, "navtest")}


def run_rft(args, seed: int, sft: Path, data_root: Path, exp_root: Path, out: Path) -> tuple[Path, dict]:
    from diffadapter_agent.training.rft.grpo import GRPOConfig
    from diffadapter_agent.training.rft.losses import AnchorConfig
    from diffadapter_agent.training.rft.rewards import RewardConfig, parse_weights
    from diffadapter_agent.training.rft.run import RunConfig
    from diffadapter_agent.training.rft.run import run_rft as run

    ep, ttc, c = parse_weights(args.reward_weights)
    from diffadapter_agent.training.rft.trainer import RFTConfig

    cfg = RunConfig(sft_checkpoint=str(sft), split=args.rft_split, out=str(out), data_root=str(data_root),
                    exp_root=str(exp_root), progress=False,
                    rft=RFTConfig(epochs=args.epochs, scenes_per_step=args.scenes_per_step, lr=args.lr,
                                  min_lr=args.min_lr, seed=seed, condition_cache_scenes=100_000,
                                  sampler=rollout_sampler(args),
                                  grpo=GRPOConfig(group_size=args.group_size),
                                  anchors=AnchorConfig(bc_weight=args.bc_weight, ref_weight=args.ref_weight)),
                    reward=RewardConfig(progress_weight=ep, ttc_weight=ttc, comfort_weight=c))
    result = run(cfg)
    return result.checkpoint, result.summary


def finished_run(args, seed: int, run_dir: Path) -> tuple[Path, dict] | None:
    """(last checkpoint, summary) of an RFT run that already finished with these settings, else None.

    A finished run is reused without rebuilding its trainer (re-running the command only re-evaluates), so its
    checkpoints need not be resumable by newer code.
    """
    summary_file, latest, config_file = (run_dir / "summary.json", run_dir / "checkpoints" / "LATEST",
                                         run_dir / "rft_config.json")
    if not (summary_file.is_file() and latest.is_file() and config_file.is_file()):
        return None
    rft = json.loads(config_file.read_text())["rft"]
    same = (rft["epochs"] == args.epochs and rft["lr"] == args.lr and rft["min_lr"] == args.min_lr
            and rft["seed"] == seed and rft["scenes_per_step"] == args.scenes_per_step
            and rft["sampler"].get("method", "ddim") == args.chain_method and rft["sampler"]["eta"] == args.eta
            and rft["sampler"]["min_std"] == args.min_std
            and json.loads(config_file.read_text()).get("split", "navtrain") == args.rft_split)
    summary = json.loads(summary_file.read_text())
    name = latest.read_text().strip()
    if not same or summary.get("steps") != int(name.rsplit("_", 1)[-1]):
        return None
    return run_dir / "checkpoints" / name, summary


def _seed_job(job: tuple) -> tuple[int, dict]:
    """RFT from the SFT checkpoint with one seed, then its navtest evaluations (runs in a worker process)."""
    args, seed, sft, data_root, exp_root, out = job
    torch.set_num_threads(args.threads)
    t0 = time.time()
    ckpt_summary = finished_run(args, seed, out / f"rft-seed{seed}")
    if ckpt_summary is None:
        ckpt_summary = run_rft(args, seed, sft, data_root, exp_root, out / f"rft-seed{seed}")
    ckpt, summary = ckpt_summary
    evals = [evaluate(ckpt, s, data_root, exp_root, out / "eval" / f"rft{seed}-seed{s}") for s in args.eval_seeds]
    return seed, {"checkpoint": str(ckpt), "train_summary": summary, "evals": evals,
                  "pdms_per_eval_seed": [e["PDMS"] for e in evals],
                  "samplers": sampler_table(ckpt, data_root, exp_root, rollout_sampler(args), args.rft_split),
                  "seconds": time.time() - t0}


def overfit(args, sft: Path, data_root: Path, exp_root: Path, out: Path) -> dict:
    """Pipeline check: DiffGRPO on a handful of training scenes must raise their group reward.

    The same trainer, reward and model as the experiment, but every step uses the same ``--overfit-scenes``
    scenes (constant learning rate). If the reward of those scenes does not rise, the loop is broken (sign,
    pairing of chains / rewards / advantages); if it rises here but not on unseen scenes, the problem is
    learning dynamics or transfer. Writes ``overfit.json`` (per-step rewards, deterministic score before/after).
    """
    from navsim_bridge.paths import resolve_paths

    from diffadapter_agent.agent import DiffAdapterAgent
    from diffadapter_agent.training.rft.grpo import GRPOConfig
    from diffadapter_agent.training.rft.losses import AnchorConfig
    from diffadapter_agent.training.rft.model_policy import ModelPolicy
    from diffadapter_agent.training.rft.rewards import PDMSReward, RewardConfig, parse_weights
    from diffadapter_agent.training.rft.run import AgentCheckpointer, split_data
    from diffadapter_agent.training.rft.trainer import RFTConfig, RFTTrainer

    agent = DiffAdapterAgent(checkpoint_path=str(sft))
    agent.initialize()
    paths = resolve_paths(str(data_root), None, str(exp_root))
    first, n = args.overfit_first, args.overfit_scenes
    tokens, features, scenes = split_data(agent, args.rft_split, paths, None, None, first + n, 1, False, exp_root)
    tokens = tokens[first:first + n]
    ep, ttc, c = parse_weights(args.reward_weights)
    cfg = RFTConfig(epochs=args.overfit_steps, scenes_per_step=n, lr=args.lr, min_lr=args.lr, seed=args.seeds[0],
                    plot=False, sampler=rollout_sampler(args), condition_cache_scenes=n,
                    grpo=GRPOConfig(group_size=args.group_size),
                    anchors=AnchorConfig(bc_weight=args.bc_weight, ref_weight=args.ref_weight))
    normalizer = agent.normalizer
    trainer = RFTTrainer(ModelPolicy(agent.model), agent.schedule,
                         PDMSReward(scenes, RewardConfig(progress_weight=ep, ttc_weight=ttc, comfort_weight=c)),
                         features, lambda x: normalizer.unnormalize(x.detach().double().cpu(), clip=True), tokens,
                         out / "overfit", AgentCheckpointer(agent, {}), cfg)
    before = float(trainer.evaluate(tokens, trainer.reward).score.mean())
    rewards = []
    for step in range(args.overfit_steps):
        record = trainer.train_step(tokens)
        rewards.append(record.reward_mean)
        print(f"[overfit] step {step:3d} reward {record.reward_mean:.3f} EP {record.ep:.3f} DAC {record.dac:.3f}",
              flush=True)
    after = float(trainer.evaluate(tokens, trainer.reward).score.mean())
    result = {"tokens": tokens, "lr": args.lr, "bc_weight": args.bc_weight, "ref_weight": args.ref_weight,
              "rewards": rewards, "reward_first5": float(np.mean(rewards[:5])),
              "reward_last5": float(np.mean(rewards[-5:])), "deterministic_before": before,
              "deterministic_after": after}
    (out / "overfit.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"[overfit] reward first 5 steps {result['reward_first5']:.3f}, last 5 {result['reward_last5']:.3f}; "
          f"deterministic {before:.3f} -> {after:.3f}")
    return result


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    names = ["SFT"] + [f"RFT seed {s}" for s in results["rft"]]
    values = [results["sft"]["pdms_per_eval_seed"]] + [r["pdms_per_eval_seed"] for r in results["rft"].values()]
    for i, v in enumerate(values):
        ax.scatter([i] * len(v), v, color="C0" if i == 0 else "C1", alpha=0.6)
        ax.errorbar([i], [np.mean(v)], yerr=[np.std(v)], fmt="_", color="k", markersize=20, capsize=4)
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("navtest PDMS (deterministic 5-step sampling)")
    ax.set_title("navtest, pdms-eval (points: evaluation seeds)", fontsize=10)
    ax.grid(alpha=0.3)
    records = [results["sft"]] + list(results["rft"].values())
    for offset, split, marker in ((-0.12, "train", "o"), (0.12, "navtest", "s")):
        ys = [r["samplers"][split]["stochastic"]["score"] for r in records]
        ax2.scatter(np.arange(len(ys)) + offset, ys, marker=marker, label=f"{split} (training sampler)")
    ax2.axhline(results["sft"]["samplers"]["train"]["stochastic"]["score"], color="C0", lw=0.8, ls=":")
    ax2.axhline(results["sft"]["samplers"]["navtest"]["stochastic"]["score"], color="C1", lw=0.8, ls=":")
    ax2.set_xticks(range(len(names)), names)
    ax2.set_ylabel("PDMS, mean of 8 stochastic chains per scene")
    ax2.set_title("the RFT objective on training scenes vs unseen navtest", fontsize=10)
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.suptitle(f"DiffGRPO on the synthetic world, lr {results['settings']['lr']:g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    data_root = ensure_world(args, out)
    if args.blank_camera:
        data_root = blank_camera_world(data_root, out / "world_blank_camera")
    ensure_log_split(args, data_root)
    exp_root = Path(args.exp_root) if args.exp_root else out / "exp"
    sft = ensure_sft(args, data_root, exp_root, out)
    if args.overfit_scenes:
        overfit(args, sft, data_root, exp_root, out)
        return 0
    print(f"[rft-experiment] world {data_root}, SFT {sft} ({time.time() - started:.0f} s)", flush=True)

    results: dict = {"settings": vars(args), "sft": {}, "rft": {}}
    sft_evals = [evaluate(sft, s, data_root, exp_root, out / "eval" / f"sft-seed{s}") for s in args.eval_seeds]
    results["sft"] = {"checkpoint": str(sft), "evals": sft_evals,
                      "pdms_per_eval_seed": [e["PDMS"] for e in sft_evals],
                      "samplers": sampler_table(sft, data_root, exp_root, rollout_sampler(args), args.rft_split)}
    print(f"[rft-experiment] SFT navtest PDMS {[round(e['PDMS'], 4) for e in sft_evals]}", flush=True)
    jobs = [(args, seed, sft, data_root, exp_root, out) for seed in args.seeds]
    if args.jobs > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as pool:
            finished = list(pool.map(_seed_job, jobs))
    else:
        finished = [_seed_job(job) for job in jobs]
    for seed, record in finished:
        results["rft"][seed] = record
        print(f"[rft-experiment] RFT seed {seed}: navtest PDMS "
              f"{[round(e['PDMS'], 4) for e in record['evals']]} ({record['seconds']:.0f} s)", flush=True)

    sft_mean = float(np.mean(results["sft"]["pdms_per_eval_seed"]))
    deltas = [float(np.mean(r["pdms_per_eval_seed"])) - sft_mean for r in results["rft"].values()]
    results["verdict"] = {
        "sft_mean": sft_mean, "sft_eval_seed_std": float(np.std(results["sft"]["pdms_per_eval_seed"])),
        "rft_means": [float(np.mean(r["pdms_per_eval_seed"])) for r in results["rft"].values()],
        "delta_per_seed": deltas, "delta_mean": float(np.mean(deltas)), "delta_std": float(np.std(deltas, ddof=1))
        if len(deltas) > 1 else float("nan"),
    }
    v = results["verdict"]
    v["beyond_seed_noise"] = bool(all(d > 0 for d in deltas) and len(deltas) > 1
                                  and v["delta_mean"] > 2 * v["delta_std"])
    results["seconds"] = time.time() - started
    (out / "results.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    plot(results, out / "rft_experiment.png")
    lines = ["| policy | navtest PDMS (mean over eval seeds) | per eval seed | NC | DAC | TTC | C | EP |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    rows = [("SFT", results["sft"]["evals"])] + [(f"RFT seed {s}", r["evals"]) for s, r in results["rft"].items()]
    for name, evals in rows:
        m = {k: np.mean([e[k] for e in evals]) for k in ("PDMS", "NC", "DAC", "TTC", "C", "EP")}
        per = ", ".join(f"{e['PDMS']:.4f}" for e in evals)
        lines.append(f"| {name} | {m['PDMS']:.4f} | {per} | {m['NC']:.3f} | {m['DAC']:.3f} | {m['TTC']:.3f} | "
                     f"{m['C']:.3f} | {m['EP']:.3f} |")
    lines.append("")
    lines.append("Paired sampler scores (same noise for every policy), training scenes vs navtest:")
    lines.append("")
    lines.append(f"| policy | {args.rft_split} deterministic | {args.rft_split} stochastic (8 chains) | "
                 "navtest deterministic | "
                 "navtest stochastic (8 chains) |")
    lines.append("| --- | --- | --- | --- | --- |")
    for name, rec in [("SFT", results["sft"])] + [(f"RFT seed {s}", r) for s, r in results["rft"].items()]:
        tr, te = rec["samplers"]["train"], rec["samplers"]["navtest"]
        lines.append(f"| {name} | {tr['deterministic']:.4f} | {tr['stochastic']['score']:.4f} | "
                     f"{te['deterministic']:.4f} | {te['stochastic']['score']:.4f} |")
    lines.append("")
    lines.append(f"RFT - SFT: {v['delta_mean']:+.4f} +- {v['delta_std']:.4f} (std over RFT seeds); "
                 f"beyond seed noise: {v['beyond_seed_noise']}")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
