"""Training the value model from temporal feedback (`python train.py --stage value`).

The value model is the policy's architecture with value tokens and a value head in place of the action
tokens and head (`models.init_value_from_policy`), conditioned on the instruction embedding. It learns
from windows of frames of successful demonstrations, in time order, with the temporal ranking loss
(`rftf_jax.value`); actions are never read (the dataset is opened with `allow_actions=False`).
Defaults follow the paper: 32 windows a step (its 4 x 8), learning rate 1e-5, one epoch.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rftf_jax import checkpoint, data, models, parallel, value
from rftf_jax.tasks import instructions


@dataclasses.dataclass(frozen=True)
class ValueTrainConfig:
    """Attributes:
    windows: windows (episodes) per optimiser step (paper: 4 x 8 = 32).
    window: frames per window, sampled in time order.
    lr: Adam learning rate (paper: 1e-5).
    epochs: passes over the training episodes (paper: 1, the first epoch's model is kept).
    steps_per_epoch: optimiser steps per epoch; None = training episodes / windows (at least 1).
    seed: PRNG seed (model init when no --init, sampling).
    model: the architecture (must match the base policy's when starting from it).
    """

    windows: int = 32
    window: int = 8
    lr: float = 1e-5
    epochs: int = 1
    steps_per_epoch: int | None = None
    seed: int = 0
    model: models.ModelConfig = models.ModelConfig()


def make_train_step(cfg: ValueTrainConfig, tx: optax.GradientTransformation, table: jax.Array):
    """(params, opt_state, batch) -> (params, opt_state, metrics), jitted."""

    def loss_fn(params, batch):
        b, n = batch["valid"].shape
        v = models.value_apply(
            params,
            models.PolicyInput.flatten_frames(
                table[batch["phrasing"]], batch["robot_obs"], batch["scene_obs"], batch["layout"]
            ),
            cfg.model,
        ).reshape(b, n)
        loss = value.batched_temporal_ranking_loss(v, batch["valid"])
        correct, count = jax.vmap(value.ordering_accuracy)(v, batch["valid"])
        return loss, {"loss": loss, "accuracy": correct.sum() / jnp.maximum(count.sum(), 1)}

    @jax.jit
    def step(params, opt_state, batch):
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    return step


LOG_EVERY = 10  # steps between rows of <out>.train.jsonl


_FRAME_FIELDS = ("robot_obs", "scene_obs", "layout")


def _pad_stack(xs: list[np.ndarray], frames: int) -> np.ndarray:
    """[n] arrays [L_i, ...] -> [n, frames, ...], each padded by repeating its last frame."""
    return np.stack([np.concatenate([x, np.repeat(x[-1:], frames - len(x), axis=0)]) for x in xs])


@functools.partial(jax.jit, static_argnames="mcfg")
def _score_batch(params, robot_obs, scene_obs, layout, phrasing, valid, *, table, mcfg):
    """[B, F, ...] frames, phrasing [B], valid [B, F] -> values [B, F] and per-episode metrics."""
    b, f = valid.shape
    flat = lambda x: x.reshape((b * f, 1) + x.shape[2:])  # noqa: E731
    instr = jnp.repeat(table[phrasing], f, axis=0)
    x = models.PolicyInput(instr, flat(robot_obs), flat(scene_obs), flat(layout))
    v = models.value_apply(params, x, mcfg).reshape(b, f)
    correct, count = jax.vmap(value.ordering_accuracy)(v, valid)
    rho = jax.vmap(value.spearman_time_correlation)(v, valid)
    return v, correct, count, rho


class EpisodeScorer:
    """Values and ordering metrics of whole episodes, `batch` episodes a call, each padded to
    `max_frames`: one compilation serves every episode and split, and the metrics are computed on
    the device (computed eagerly per episode, every new episode length compiled them again).

    `scorer(params, ep, phrasing)` -> values [L+1] of one episode (dict of `Dataset.episode`);
    `scorer.score(params, eps, phrasings)` -> (values: list of [L_i+1], correct [n], count [n],
    rho [n]) for n episodes: `value.ordering_accuracy` and `value.spearman_time_correlation` of each.
    """

    def __init__(self, cfg: ValueTrainConfig, table: jax.Array, max_frames: int, batch: int = 8):
        self.max_frames, self.batch = max_frames, batch
        # one module-level program for every scorer of a model config (value training's and the
        # pipeline's check each made one, and each compiled the same shapes anew)
        self._score = functools.partial(_score_batch, table=table, mcfg=cfg.model)

    def score(self, params, eps: list[dict], phrasings: list[int]):
        values, correct, count, rho = [], [], [], []
        for c in range(0, len(eps), self.batch):
            chunk, phr = eps[c : c + self.batch], list(phrasings[c : c + self.batch])
            lengths = [ep["robot_obs"].shape[0] for ep in chunk]
            if max(lengths) > self.max_frames:
                raise ValueError(f"an episode has {max(lengths)} frames, this scorer takes {self.max_frames}")
            pad = self.batch - len(chunk)
            chunk, phr = chunk + [chunk[-1]] * pad, phr + [phr[-1]] * pad  # padding rows are dropped
            frames = [_pad_stack([ep[k] for ep in chunk], self.max_frames) for k in _FRAME_FIELDS]
            valid = np.arange(self.max_frames)[None, :] < np.asarray(lengths + [0] * pad)[:, None]
            res = self._score(params, *frames, np.asarray(phr, np.int32), valid)
            v, c, k, r = (np.asarray(x)[: len(lengths)] for x in res)
            values.extend(row[:n] for row, n in zip(v, lengths, strict=True))
            correct.append(c)
            count.append(k)
            rho.append(r)
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
        return values, cat(correct), cat(count), cat(rho)

    def __call__(self, params, ep: dict, phrasing: int) -> np.ndarray:
        return self.score(params, [ep], [phrasing])[0][0]


def evaluate_ordering(params, ds: data.Dataset, split: str, scorer: EpisodeScorer) -> dict:
    """Ordering accuracy over all frame pairs of each successful episode of `split` (the later frame
    should score higher), pooled over episodes, and the mean per-episode Spearman correlation between
    value and time."""
    idx = ds.split_indices(split, successful_only=True)
    eps = [ds.episode(int(i), with_actions=False) for i in idx]
    _, correct, count, rho = scorer.score(params, eps, [int(ds.phrasing_ids[i]) for i in idx])
    return {
        "ordering_accuracy": int(correct.sum()) / max(int(count.sum()), 1),
        "spearman": float(np.mean(rho)) if len(rho) else float("nan"),
        "episodes": len(rho),
    }


def train_value(
    cfg: ValueTrainConfig,
    data_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    init_params: dict | None = None,
    progress: bool = True,
) -> dict:
    """Trains (or resumes) the value model; checkpoints after every epoch into `out_dir`.

    Args:
      init_params: base policy parameters to start the encoders and backbone from; None starts from
        a freshly initialised policy (until the behaviour-cloning stage exists).
    Returns:
      Summary with per-epoch validation metrics (also written to out_dir/metrics.jsonl).
    """
    ds = data.Dataset.open(data_path, allow_actions=False)
    train_eps = ds.split_indices("train", successful_only=True)
    if len(train_eps) == 0:
        raise ValueError(f"dataset {data_path} has no successful training episodes")
    steps_per_epoch = cfg.steps_per_epoch or max(1, len(train_eps) // cfg.windows)
    total = steps_per_epoch * cfg.epochs
    table = jax.device_put(instructions.embedding_table())  # no eager program (see evaluate.eval_setups)
    tx = optax.adam(cfg.lr)
    key = jax.random.PRNGKey(cfg.seed)
    k_pol, k_val = jax.random.split(key)
    base = init_params if init_params is not None else models.init_policy(k_pol, cfg.model)
    params = models.init_value_from_policy(k_val, base, cfg.model)
    state = checkpoint.TrainState(params=params, opt_state=tx.init(params), step=jnp.int32(0), key=key)
    # Everything that shapes the run, except how long it lasts: more epochs may be asked for on resume.
    run_config = {"stage": "value", "data": str(data_path), **dataclasses.asdict(cfg)}
    run_config.pop("epochs")
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    if checkpoint.latest_step(out_dir) is not None:
        state = checkpoint.restore(out_dir, state, config=run_config)
        if progress:
            print(f"resuming from step {int(state.step)} in {out_dir}")
    step_fn = make_train_step(cfg, tx, table)
    max_frames = int(ds.lengths.max()) + 1
    scorer = EpisodeScorer(cfg, table, max_frames)
    history = []
    t0 = time.perf_counter()
    start = int(state.step)
    sampler = data.WindowSampler(
        ds,
        "train",
        cfg.window,
        batch_size=cfg.windows,
        with_actions=False,
    )
    # committed, as the step returns them: else the step compiles twice (`parallel.replicate`)
    params, opt_state = parallel.replicate((state.params, state.opt_state), None)
    train_log, val_log = checkpoint.run_log(out_dir, "train"), checkpoint.run_log(out_dir)
    for log in (train_log, val_log):
        checkpoint.trim_log(log, "step", start)
    for step in range(start, total):
        sampler.reseed(cfg.seed, step)
        params, opt_state, metrics = step_fn(params, opt_state, sampler.sample())
        if step % LOG_EVERY == 0 or step == total - 1:  # the training curve (the paper's Figure 3)
            checkpoint.append_log(train_log, {"step": step + 1, **{k: float(v) for k, v in metrics.items()}})
        if progress and (step % 10 == 0 or step == total - 1):
            rate = (step + 1 - start) / (time.perf_counter() - t0)
            print(
                f"\rstep {step + 1}/{total}  loss {float(metrics['loss']):.4f}  acc "
                f"{float(metrics['accuracy']):.3f}  {rate:.1f} steps/s  "
                f"eta {(total - step - 1) / rate:.0f} s",
                end="",
                flush=True,
            )
        if (step + 1) % steps_per_epoch == 0:
            epoch = (step + 1) // steps_per_epoch
            val = evaluate_ordering(params, ds, "val", scorer)
            row = {"epoch": epoch, "step": step + 1, "train_loss": float(metrics["loss"]), **val}
            history.append(row)
            checkpoint.append_log(val_log, row)
            state = checkpoint.TrainState(params, opt_state, jnp.int32(step + 1), key)
            checkpoint.save(out_dir, step + 1, state, run_config)
            if progress:
                print(f"\n epoch {epoch}: val ordering accuracy {val['ordering_accuracy']:.3f}, "
                      f"spearman {val['spearman']:.3f} ({val['episodes']} episodes)")  # fmt: skip
    return {
        "steps": total,
        "epochs": history,
        "checkpoint": str(out_dir),
        "opened_fields": sorted(ds.opened_fields),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def load_value(directory, step: int | None = None) -> tuple[dict, models.ModelConfig]:
    """(params, model config) of a value-model checkpoint; clear errors for a missing or foreign one."""
    saved = checkpoint.load_config(directory)
    if saved.get("stage") != "value":
        raise ValueError(f"{directory} is not a value-model checkpoint (stage {saved.get('stage')!r})")
    mcfg = models.ModelConfig.from_dict(saved["model"])
    cfg = ValueTrainConfig(lr=saved["lr"], model=mcfg)

    def target_state():  # shapes only (jax.eval_shape): no init compiled or run to restore into
        base = models.init_policy(jax.random.PRNGKey(0), mcfg)
        params = models.init_value_from_policy(jax.random.PRNGKey(0), base, mcfg)
        return checkpoint.TrainState(
            params, optax.adam(cfg.lr).init(params), jnp.int32(0), jax.random.PRNGKey(0)
        )

    return checkpoint.restore(directory, jax.eval_shape(target_state), step=step).params, mcfg
