"""The DiffGRPO loop: rollouts, PDMS rewards, group-relative policy gradient, anchors, checkpoints, resume.

One optimizer step over a minibatch of B scenes (shapes: glossary of :mod:`diffadapter_agent.training.rft.grpo`):

1. **Sampling** (no grad). Per scene: encode the condition once; draw G stochastic chains on the sampling
   schedule (``config.sampler``: DDIM steps with eta = 1 and std floor 0.04, or the paper's x0 projection plus
   noise) against that one cache; encode the frozen reference's condition and draw
   its teacher chain for the BC anchor.
2. **Scoring.** De-normalise the G final states of every scene and score each group with one batched
   ``pdms.score`` call (:class:`~diffadapter_agent.training.rft.rewards.PDMSReward`).
3. **Advantages** per group; zero-variance groups contribute no policy gradient.
4. **Backward**, one scene at a time (memory stays at one scene's graph): one grad-enabled log-prob pass over
   the G policy chains and the teacher chain *together*, against the same cache as step 1; the PG loss with
   step weights, the BC anchor and the SFT-reference regulariser, each scaled so that the accumulated gradient is
   the minibatch mean; then gradient clipping and one AdamW step.

The learning rate follows a cosine from ``lr`` to ``min_lr`` over all steps of the run, without warm-up
(paper appendix: 1e-5 -> 1e-6). The random draws of step n come from a generator seeded with ``(seed, n)``,
so a resumed run draws what the uninterrupted run would have drawn.

**Under torchrun** (``dist`` with world_size W > 1) every rank holds the full policy and one optimizer step
takes ``scenes_per_step`` scenes *per rank* (global batch W x scenes_per_step; paper: 8 x 8 = 64). The epoch's
scene order is the same on every rank; each rank takes a disjoint, contiguous share of every global batch
(sizes differ by at most one, so a short last batch may leave a rank without scenes). Rank 0 draws with the
single-process seed ``(seed, n)``, rank r > 0 with ``(seed, n, r)``. The loss denominators (scenes, and the
informative groups under ``zero_variance="exclude"``) are all-reduced *before* the backward, every rank divides
by the global counts, and one flat all-reduce sums the gradients (``distributed.sum_gradients``): the result is
the gradient of the global minibatch mean, identical on every rank, so clipping and AdamW keep the weights equal.
Step records are reduced to describe the global batch (means over all scenes/chains, loss terms summed, times:
those of the slowest rank). Evaluation is sharded over ranks and gathered. Only rank 0 writes (log, curves,
checkpoints); every rank resumes from the same checkpoint, which must therefore be on a filesystem all ranks see.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from diffadapter_agent.model.checkpoint import CheckpointError, load_training_state, resolve_checkpoint, write_latest
from diffadapter_agent.model.diffusion.samplers import Chain, chain_log_prob, sample, sample_chain
from diffadapter_agent.model.diffusion.schedule import NoiseSchedule
from ..distributed import (DistInfo, all_reduce_sum, barrier, broadcast_parameters, gather_objects, gather_rows,
                           sum_gradients)
from ..optim import OptimConfig, build_optimizer, lr_at
from .config import Checkpointer, CheckpointSpec, ModuleCheckpointer, RFTConfig  # noqa: F401 (re-exported)
from .grpo import group_advantages, pg_denominator_groups, policy_gradient_loss, step_weights
from .history import SUBSCORES, EvalRecord, RFTLog, StepRecord, plot_curves
from .losses import clamp_hit_fraction, eps_mse_regularizer, k3_kl_regularizer, teacher_chain_bc_loss
from .policy import FrozenReference, RecordingEpsFn, ScenePolicy, eps_fn

if TYPE_CHECKING:  # the reward imports pdms; the loop itself only needs its call signature
    from .rewards import GroupScores, PDMSReward

__all__ = ["CheckpointSpec", "Checkpointer", "ModuleCheckpointer", "RFTConfig", "RFTTrainer"]

CHECKPOINT_DIR = "checkpoints"
CURVES_FILE = "rft_curves.png"


@dataclass
class _SceneRollout:
    """Step 1's output for one scene."""

    cache: Any  # the policy's condition cache (reused, with its graph, by the log-prob pass)
    ref_cache: Any  # the frozen reference's condition cache
    chains: Chain  # g policy chains
    teacher: Chain  # the reference's chains for the BC anchor


class RFTTrainer:
    """Runs DiffGRPO on ``policy`` for the scenes ``tokens``.

    Args:
        policy: the denoiser (its ``module``'s ``requires_grad`` parameters are trained).
        schedule: the training noise schedule.
        reward: scores groups of metric trajectories.
        features: token -> what ``policy.encode`` takes for that scene.
        denormalize: normalised (n, t, c) tensor -> metric ego-frame tensor (n, t, c).
        tokens: the training scenes.
        out_dir: run directory (log, curves, ``checkpoints/``).
        checkpointer: writes/reads checkpoints (:class:`ModuleCheckpointer`, or the agent's own format).
        config: run settings.
        reference: the frozen SFT policy (default: the policy's weights at construction).
        eval_tokens / eval_reward: optional split for the deterministic end-of-epoch evaluation.
        dist: this process's place in a torchrun job (default: a single process); every rank must construct
            its trainer with the same arguments, and ``fit``/``evaluate``/``resume`` are then collective.
    """

    def __init__(self, policy: ScenePolicy, schedule: NoiseSchedule, reward: PDMSReward,
                 features: Callable[[str], Any], denormalize: Callable[[Tensor], Tensor], tokens: Sequence[str],
                 out_dir: str | Path, checkpointer: Checkpointer, config: RFTConfig = RFTConfig(),
                 reference: FrozenReference | None = None, eval_tokens: Sequence[str] = (),
                 eval_reward: PDMSReward | None = None, progress: bool = False, dist: DistInfo | None = None) -> None:
        if len(tokens) == 0:
            raise ValueError("no training tokens for RFT")
        if eval_tokens and eval_reward is None:
            raise ValueError("eval_tokens given without an eval_reward to score them")
        self.policy = policy
        self.schedule = schedule
        self.reward = reward
        self.features = features
        self.denormalize = denormalize
        self.tokens = list(tokens)
        self.out_dir = Path(out_dir)
        self.checkpointer = checkpointer
        self.config = config
        self.reference = reference if reference is not None else FrozenReference(policy)
        self.eval_tokens = list(eval_tokens)
        self.eval_reward = eval_reward
        self.dist = dist if dist is not None else DistInfo()
        self.progress = progress and self.dist.is_main
        self.params = [p for p in policy.module.parameters() if p.requires_grad]
        if not self.params:
            raise ValueError("the policy has no trainable parameters")
        self.global_scenes_per_step = config.scenes_per_step * self.dist.world_size
        self.steps_per_epoch = math.ceil(len(self.tokens) / self.global_scenes_per_step)
        total = config.epochs * self.steps_per_epoch
        self.total_steps = total if config.max_steps is None else min(total, config.max_steps)
        self._optim_cfg = OptimConfig(lr=config.lr, min_lr=config.min_lr, warmup_steps=0,
                                      total_steps=max(self.total_steps, 1), weight_decay=config.weight_decay,
                                      betas=config.betas, grad_clip=config.grad_clip)
        self.optimizer = build_optimizer(self.params, self._optim_cfg)  # AdamW, the lr set per step (lr_at)
        self.step = 0  # optimizer steps done
        if self.dist.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self.log = RFTLog(self.out_dir, enabled=self.dist.is_main)  # written by rank 0 only
        self._weights = step_weights(config.sampler.num_steps, config.grpo.gamma)
        self._frozen_caches: dict[str, Any] = {}  # token -> frozen condition cache (condition_cache_scenes)

    # ------------------------------------------------------------------------------------------- one step
    def _noise(self, n: int, generator: torch.Generator) -> Tensor:
        t, c = self.policy.trajectory_shape
        return torch.randn((n, t, c), generator=generator, dtype=torch.float32)

    def _encode(self, token: str, features: Any) -> Any:
        """The policy's condition cache of one scene, with grad through its trainable part."""
        rebind = getattr(self.policy, "rebind", None)
        if not self.config.condition_cache_scenes or rebind is None:
            return self.policy.encode(features)
        frozen = self._frozen_caches.pop(token, None)
        if frozen is None:
            with torch.no_grad():
                frozen = self.policy.encode(features)
        self._frozen_caches[token] = frozen  # most recently used last
        while len(self._frozen_caches) > self.config.condition_cache_scenes:
            self._frozen_caches.pop(next(iter(self._frozen_caches)))
        return rebind(frozen, features)

    def _rollout(self, token: str, generator: torch.Generator) -> _SceneRollout:
        cfg = self.config
        features = self.features(token)
        cache = self._encode(token, features)
        prepare = getattr(self.policy, "prepare_sampling", None)
        sampling_cache = cache if prepare is None else prepare(cache)
        chains = sample_chain(eps_fn(self.policy.predict_eps, sampling_cache), self.schedule,
                              self._noise(cfg.grpo.group_size, generator), cfg.sampler, generator=generator)
        ref_cache = self.reference.encode_from(cache, features)
        teacher = sample_chain(eps_fn(self.reference.predict_eps, self.reference.prepare_sampling(ref_cache)),
                               self.schedule,
                               self._noise(cfg.anchors.bc_chains_per_scene, generator), cfg.sampler,
                               generator=generator)
        return _SceneRollout(cache=cache, ref_cache=ref_cache, chains=chains, teacher=teacher)

    def _scene_losses(self, roll: _SceneRollout, adv_index: int, advantages, n_groups: int,
                      n_scenes: int) -> dict[str, Tensor]:
        """Loss terms of one scene, each already divided for the minibatch mean (sum over scenes = mean).

        ``n_groups`` / ``n_scenes`` are the PG denominator and the scene count of the *global* minibatch (all
        ranks), so that the sum over every rank's scenes is the global mean.
        """
        cfg = self.config
        g = roll.chains.states.shape[0]
        k = roll.chains.states.shape[1] - 1
        states = torch.cat([roll.chains.states, roll.teacher.states], dim=0)  # (g + n_bc, k + 1, t, c)
        recorder = RecordingEpsFn(self.policy.predict_eps, roll.cache)
        lp = chain_log_prob(recorder, self.schedule, states, cfg.sampler, std_floor=cfg.logprob.std_floor,
                            reduce=cfg.logprob.reduction, clamp=cfg.logprob.clamp, batch_steps=True)  # (g+n, k)
        pg = policy_gradient_loss(lp[None, :g], advantages.group(adv_index), self._weights.to(lp), cfg.grpo,
                                  num_groups=n_groups)
        bc = teacher_chain_bc_loss(lp[g:]) / n_scenes
        x_rows, s_rows, eps_rows = recorder.calls[0]  # step-major rows: (k * (g + n), t, c)
        rows = torch.arange(k * (g + roll.teacher.states.shape[0]), device=x_rows.device)
        own = (rows % (g + roll.teacher.states.shape[0])) < g  # the policy's own chain states
        if cfg.anchors.ref_form == "eps_mse":
            eps_ref = self.reference.predict_eps(roll.ref_cache, x_rows[own], s_rows[own])
            ref = eps_mse_regularizer(eps_rows[own], eps_ref) / n_scenes
        else:
            lp_ref = chain_log_prob(eps_fn(self.reference.predict_eps, roll.ref_cache), self.schedule,
                                    roll.chains.states, cfg.sampler, std_floor=cfg.logprob.std_floor,
                                    reduce=cfg.logprob.reduction, clamp=cfg.logprob.clamp, batch_steps=True)
            ref = k3_kl_regularizer(lp[:g], lp_ref) / n_scenes
        return {"pg": pg, "bc": bc, "ref": ref}

    def step_seed(self) -> int:
        """Seed of this rank's draws for the next step: ``(seed, step)``, and ``(seed, step, rank)`` on rank > 0."""
        if self.dist.rank == 0:
            return _mix_seed(self.config.seed, self.step)
        return _mix_seed(self.config.seed, self.step, self.dist.rank)

    def shard(self, batch: Sequence[str]) -> list[str]:
        """This rank's contiguous share of a global batch (shares differ in size by at most one scene)."""
        w, r = self.dist.world_size, self.dist.rank
        base, extra = divmod(len(batch), w)
        start = r * base + min(r, extra)
        return list(batch[start:start + base + (1 if r < extra else 0)])

    def train_step(self, batch_tokens: Sequence[str]) -> StepRecord:
        """One optimizer step; ``batch_tokens`` are *this rank's* scenes (all of them for one process).

        Under torchrun every rank calls it at the same step (it is collective; a rank may have no scenes).
        Returns the step's record, describing the global batch on every rank; logs nothing.
        """
        cfg = self.config
        t_start = time.perf_counter()
        generator = torch.Generator().manual_seed(self.step_seed())
        self.policy.module.train()

        rollouts = [self._rollout(tok, generator) for tok in batch_tokens]
        t_sampled = time.perf_counter()

        g = cfg.grpo.group_size
        loaded_before = _load_seconds(self.reward)
        if rollouts:
            finals = torch.stack([r.chains.trajectory for r in rollouts])  # (b, g, t, c) normalised
            b = finals.shape[0]
            metric = self.denormalize(finals.reshape(b * g, *finals.shape[2:])).reshape(finals.shape)
            scores = self.reward(list(batch_tokens), metric.detach().cpu().double().numpy())
            rewards = torch.as_tensor(scores.reward, dtype=torch.float64)  # (b, g)
        else:  # a rank without scenes in a short last batch
            scores, rewards = None, torch.zeros((0, g), dtype=torch.float64)
        t_scored = time.perf_counter()
        t_loading = _load_seconds(self.reward) - loaded_before

        advantages = group_advantages(rewards, cfg.grpo)
        # The global minibatch's denominators, before any backward: [PG groups, scenes].
        n_groups, n_scenes = (int(round(v)) for v in all_reduce_sum(
            [pg_denominator_groups(advantages, cfg.grpo), len(rollouts)], self.dist))
        lr = lr_at(self.step, self._optim_cfg)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        totals = {"pg": 0.0, "bc": 0.0, "ref": 0.0}
        for i, roll in enumerate(rollouts):
            terms = self._scene_losses(roll, i, advantages, n_groups, n_scenes)
            loss = terms["pg"] + cfg.anchors.bc_weight * terms["bc"] + cfg.anchors.ref_weight * terms["ref"]
            loss.backward()
            for name in totals:
                totals[name] += float(terms[name].detach())
        sum_gradients(self.params, self.dist)  # one flat all-reduce: the global minibatch mean on every rank
        grad_norm = _clip_gradients(self.params, cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        t_end = time.perf_counter()

        local = {
            "chains": float(rewards.numel()), "scenes": float(len(rollouts)),
            "reward": float(rewards.sum()), "reward_std": float(rewards.std(dim=1, unbiased=True).sum()),
            "informative": float(advantages.informative.sum()),
            "abs_advantage": float(advantages.advantages.abs().sum()),
            "clamp": float(sum(clamp_hit_fraction(r.chains.states, r.chains.means, r.chains.stds, cfg.logprob)
                               for r in rollouts)),
            **{name: float(np.sum(getattr(scores, name))) if scores is not None else 0.0 for name in SUBSCORES},
            **totals,
        }
        times = {"sampling": t_sampled - t_start, "scoring": t_scored - t_sampled, "loading": t_loading,
                 "backward": t_end - t_scored, "total": t_end - t_start}
        glob, slowest = self._reduce_step_stats(local, times)
        chains, scenes = glob["chains"], glob["scenes"]
        loss_total = glob["pg"] + cfg.anchors.bc_weight * glob["bc"] + cfg.anchors.ref_weight * glob["ref"]
        return StepRecord(
            step=self.step, epoch=(self.step - 1) // self.steps_per_epoch, lr=lr, loss=loss_total,
            pg_loss=glob["pg"], bc_loss=glob["bc"], ref_loss=glob["ref"],
            reward_mean=glob["reward"] / chains, reward_std=glob["reward_std"] / scenes,
            zero_variance_fraction=1.0 - glob["informative"] / scenes,
            abs_advantage=glob["abs_advantage"] / chains, clamp_fraction=glob["clamp"] / scenes,
            grad_norm=grad_norm, **{name: glob[name] / chains for name in SUBSCORES},
            time_sampling=slowest["sampling"], time_scoring=slowest["scoring"], time_loading=slowest["loading"],
            time_backward=slowest["backward"], time_total=slowest["total"])

    def _reduce_step_stats(self, sums: Mapping[str, float], times: Mapping[str, float]
                           ) -> tuple[dict[str, float], dict[str, float]]:
        """(sums over ranks of ``sums``, the ``times`` of the slowest rank) -- one all-gather for both.

        ``times`` must hold ``"total"``; the slowest rank is the one with the largest total, and all its times
        are reported together so that the split still adds up.
        """
        keys, tkeys = sorted(sums), sorted(times)
        rows = gather_rows([sums[k] for k in keys] + [times[k] for k in tkeys], self.dist)  # (world, n)
        slowest = rows[int(rows[:, len(keys) + tkeys.index("total")].argmax()), len(keys):]
        return dict(zip(keys, rows[:, :len(keys)].sum(axis=0).tolist())), dict(zip(tkeys, slowest.tolist()))

    # ------------------------------------------------------------------------------------------ evaluation
    @torch.no_grad()
    def evaluate(self, tokens: Sequence[str] | None = None, reward: "PDMSReward | None" = None) -> "GroupScores":
        """Deterministic sampling (``config.eval_sampler``, paper: 5 x0-projection steps) on ``tokens``.

        The initial noise of token i is drawn from a generator seeded with ``(eval_seed, i)``, so two policies
        evaluated on the same tokens start from the same noise. Returns scores of shape (n_tokens, 1).
        Under torchrun it is collective: rank r samples and scores tokens r, r + W, ... and every rank returns
        the gathered scores of all tokens, equal to what one process computes.
        """
        tokens = self.eval_tokens if tokens is None else list(tokens)
        reward = self.eval_reward if reward is None else reward
        if not tokens or reward is None:
            raise ValueError("evaluate needs tokens and a reward to score them")
        self.policy.module.eval()
        mine = list(range(self.dist.rank, len(tokens), self.dist.world_size))
        trajectories = []
        for i in mine:
            gen = torch.Generator().manual_seed(_mix_seed(self.config.eval_seed, i))
            cache = self.policy.encode(self.features(tokens[i]))
            prepare = getattr(self.policy, "prepare_sampling", None)
            cache = cache if prepare is None else prepare(cache)
            result = sample(eps_fn(self.policy.predict_eps, cache), self.schedule, self._noise(1, gen),
                            self.config.eval_sampler)
            trajectories.append(self.denormalize(result.trajectory)[0])
        self.policy.module.train()
        local = None
        if mine:
            metric = torch.stack(trajectories)[:, None].detach().cpu().double().numpy()  # (n_mine, 1, t, c)
            local = reward([tokens[i] for i in mine], metric)
        if self.dist.world_size == 1:
            return local
        return _assemble_scores(gather_objects((mine, local), self.dist), len(tokens))

    def _evaluate_record(self, epoch: int) -> EvalRecord:
        scores = self.evaluate()
        m = scores.means()
        return EvalRecord(step=self.step, epoch=epoch, split="eval", scenes=len(self.eval_tokens),
                          score=m["score"], nc=m["nc"], dac=m["dac"], ep=m["ep"], ttc=m["ttc"],
                          comfort=m["comfort"])

    # ------------------------------------------------------------------------------------ checkpoint/resume
    def checkpoint_path(self) -> Path:
        return self.out_dir / CHECKPOINT_DIR / f"step_{self.step:07d}"

    def save(self) -> Path:
        """Write the trainable weights, optimizer state and loop position; point ``LATEST`` at it.

        On ranks other than 0 this writes nothing and returns the path rank 0 writes.
        """
        path = self.checkpoint_path()
        if not self.dist.is_main:
            return path
        meta = {"rft": {"step": self.step, "config": _jsonable(self.config.to_dict())}}
        state = {"step": self.step, "total_steps": self.total_steps, "steps_per_epoch": self.steps_per_epoch,
                 "n_tokens": len(self.tokens), "world_size": self.dist.world_size}
        self.checkpointer.save(path, optimizer=self.optimizer, trainer_state=state, meta=meta)
        write_latest(self.out_dir / CHECKPOINT_DIR, path.name)
        return path

    def resume(self) -> bool:
        """Continue from ``out_dir/checkpoints/LATEST`` if it exists; returns whether it did.

        Under torchrun every rank reads the same checkpoint (weights and optimizer state); a run directory that
        some ranks see and others do not (no shared filesystem) is an error on every rank.
        """
        folder = self.out_dir / CHECKPOINT_DIR
        found = (folder / "LATEST").is_file()
        path = resolve_checkpoint(folder) if found else None
        seen = gather_objects(None if path is None else path.name, self.dist)
        if len(set(seen)) > 1:
            raise CheckpointError(f"{folder}: ranks see different checkpoints ({seen}); the run directory must be "
                                  "on a filesystem shared by all ranks")
        if path is None:
            return False
        self.checkpointer.load_weights(path)
        state = load_training_state(path, self.optimizer)
        if state.get("n_tokens") != len(self.tokens) or state.get("steps_per_epoch") != self.steps_per_epoch:
            raise CheckpointError(f"{path}: written for {state.get('n_tokens')} tokens / "
                                  f"{state.get('steps_per_epoch')} steps per epoch, this run has "
                                  f"{len(self.tokens)} / {self.steps_per_epoch} ({self.config.scenes_per_step} "
                                  f"scenes per step x {self.dist.world_size} rank(s))")
        self.step = int(state["step"])
        if self.dist.is_main:
            self.log.truncate_after(self.step)
        return True

    # ----------------------------------------------------------------------------------------------- loop
    def epoch_order(self, epoch: int) -> list[str]:
        """The training tokens in the (seeded) order of ``epoch``."""
        perm = np.random.default_rng([self.config.seed, epoch]).permutation(len(self.tokens))
        return [self.tokens[i] for i in perm]

    def fit(self, stop_at: int | None = None) -> list[StepRecord]:
        """Train until ``total_steps`` (resuming mid-epoch is exact); returns this call's step records.

        ``stop_at`` ends the call early after that many steps in all (a checkpoint is written there), as an
        interruption would; the learning-rate schedule still spans ``total_steps``.
        """
        cfg = self.config
        main = self.dist.is_main
        done: list[StepRecord] = []
        end = self.total_steps if stop_at is None else min(stop_at, self.total_steps)
        broadcast_parameters(self.params, self.dist)  # every rank starts from rank 0's weights (no-op alone)
        if self.eval_tokens and self.step == 0 and self.step < end:
            record = self._evaluate_record(epoch=-1)  # the starting (SFT) policy, for the curves
            if main:
                self.log.append(record)
        bar = _progress(end, self.step, self.progress)
        while self.step < end:
            epoch, index = divmod(self.step, self.steps_per_epoch)
            order = self.epoch_order(epoch)
            batch = order[index * self.global_scenes_per_step:(index + 1) * self.global_scenes_per_step]
            record = self.train_step(self.shard(batch))
            if main:
                self.log.append(record)
            done.append(record)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(reward=f"{record.reward_mean:.3f}", zero_var=f"{record.zero_variance_fraction:.2f}")
            end_of_epoch = self.step % self.steps_per_epoch == 0 or self.step == self.total_steps
            if end_of_epoch and self.eval_tokens:
                evaluation = self._evaluate_record(epoch)
                if main:
                    self.log.append(evaluation)
            periodic = cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0
            if (end_of_epoch or periodic or self.step == end) and main:
                self.save()
                if cfg.plot:
                    self.plot()
        if bar is not None:
            bar.close()
        barrier(self.dist)  # rank 0's last checkpoint is on disk before any rank returns
        return done

    def plot(self) -> Path:
        """Rewrite the curves PNG from the log (rank 0; other ranks write nothing and return the path)."""
        path = self.out_dir / CURVES_FILE
        if not self.dist.is_main:
            return path
        steps, evals = self.log.read()
        return plot_curves(steps, evals, path)


# ----------------------------------------------------------------------------------------------- helpers
def _mix_seed(seed: int, *index: int) -> int:
    """A 63-bit seed for (seed, index, ...) tuples, different for every tuple in practice."""
    return int(np.random.SeedSequence([seed, *index]).generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def _assemble_scores(parts: Sequence[tuple[list[int], Any]], n: int) -> Any:
    """Per-rank ``(token indices, scores of those tokens)`` -> one scores object over all ``n`` tokens."""
    filled = [(idx, scores) for idx, scores in parts if idx]
    cls = type(filled[0][1])
    columns = {}
    for f in fields(cls):
        first = np.asarray(getattr(filled[0][1], f.name))
        column = np.empty((n, *first.shape[1:]), dtype=first.dtype)
        for idx, scores in filled:
            column[idx] = getattr(scores, f.name)
        columns[f.name] = column
    return cls(**columns)


def _load_seconds(reward: Any) -> float:
    """Seconds the reward has spent loading scoring caches so far (0 for rewards that do not say)."""
    scenes = getattr(reward, "scenes", None)
    return float(getattr(scenes, "load_seconds", 0.0))


def _clip_gradients(params: list[torch.nn.Parameter], max_norm: float) -> float:
    grads = [p for p in params if p.grad is not None]
    if not grads:
        return 0.0
    if max_norm > 0:
        return float(torch.nn.utils.clip_grad_norm_(grads, max_norm))
    return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in grads])))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="rft", unit="step")
