"""Behaviour cloning of the base policy (`python train.py --stage bc`).

The policy's action distribution (`distributions`: a 1000-bin discretised Gaussian per arm dimension
and a Bernoulli gripper) is what PPO later takes ratios of, so BC fits that distribution: its spread
(log-std) and the gripper by the negative log-likelihood of the demonstrated action, and its mean by
regression, `mean_weight * |mean - action|^2`, with the mean held fixed in the likelihood term.

Why not the plain likelihood for the mean too (`mean_weight=None`, which is still available): with a
learned std the likelihood lets the model widen the std on the frames it fits worst instead of fitting
them. Measured on the CPU, 320 frames of 6 expert episodes fitted full-batch for 400 Adam steps:
the plain likelihood left a mean absolute action error of 0.090 (lr 3e-4) and 0.194 (lr 1e-3); squared
error alone 0.032; this loss with weight 30, 0.035, at a discretised NLL of 22.9 against 21.2 for the
plain likelihood. With the plain likelihood, 3000 steps on 192 episodes of three tasks gave 6% closed-loop
success on those tasks (docs/results.md).

Batches are windows of `history` frames ending at a step of a successful training episode, and that
step's action.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from rftf_jax import checkpoint, data, distributions, models, parallel
from rftf_jax.envs import layouts
from rftf_jax.tasks import instructions, symbolic


@dataclasses.dataclass(frozen=True)
class BCConfig:
    """Attributes:
    batch: steps per optimiser update.
    lr: AdamW learning rate; weight_decay its decay.
    steps: optimiser steps in all (a resumed run continues up to this count).
    save_every: checkpoint interval (steps); the last step is always saved.
    seed: PRNG seed.
    model: the architecture (its `history` sets the observation window).
    demos_per_task: train on only the first this many successful training episodes of each task (the
      demonstration budget); None uses them all.
    mean_weight: weight of the squared error of the arm mean (module docstring); None fits the mean
      by the likelihood alone.
    schedule: "cosine" (linear warm-up over `warmup` steps, then cosine decay to 1% of `lr` at
      `steps`) or "constant". The schedule's step count lives in the optimiser state, so a resumed
      run continues it; a run resumed with a larger `steps` follows, from its current step, the
      decay to the new end (its learning rate jumps up to that curve).
    clip_norm: clip gradients to this global norm (None: no clipping). The schedule and clipping are
      off by default: on 3 block tasks in scene A (CPU, docs/results.md) the cosine decay with
      clipping fitted the training batches better and did worse in closed loop (5% against 24% and
      32% for two seeds at a constant rate, train and eval phrasings averaged).
    gripper_lookahead: label the gripper with the first close among the next this many commands
      (`data.ChunkSampler`); 0 labels each step with its own command. 3 lifted the same three tasks
      from 29% / 27% to 49% / 39% (train / eval phrasings, two and three seeds): without it the policy
      stopped millimetres from the block and never closed.
    layout_mix: the probability that each handle a sampled step's task does not act on is shown where
      that handle sits in another training scene (`mix_layout`); 0 leaves the layout as recorded. In
      CALVIN each desk has one fixed layout, so every handle's position names the scene, and a policy
      may find a handle by the others (seen on the CPU: asked for the lightbulb in D, whose switch sits
      where A's does, the policy went left to where B's and C's switch is, 0 of 8, against 5 of 8 in A).
    ema_decay: keep an exponential moving average of the parameters (`param_ema`, after each step
      ema <- decay * ema + (1 - decay) * params, starting from the initial parameters), and make it
      the policy this run's checkpoints load as (`load_policy`); None keeps none. Its state lives in
      the optimiser state, so a resumed run continues it.
    """

    batch: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-4
    steps: int = 20_000
    save_every: int = 1000
    seed: int = 0
    model: models.ModelConfig = models.ModelConfig()
    demos_per_task: int | None = None
    mean_weight: float | None = 30.0
    schedule: str = "constant"
    warmup: int = 500
    clip_norm: float | None = None
    gripper_lookahead: int = 3
    layout_mix: float = dataclasses.field(default=0.0, metadata={"new_field": True})
    ema_decay: float | None = dataclasses.field(default=None, metadata={"new_field": True})

    def __post_init__(self):
        if self.schedule not in ("cosine", "constant"):
            raise ValueError(f"schedule must be 'cosine' or 'constant', got {self.schedule!r}")
        if not 0.0 <= self.layout_mix <= 1.0:
            raise ValueError(f"layout_mix must be a probability in [0, 1], got {self.layout_mix}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1) or None, got {self.ema_decay}")


# Checkpoints saved before the schedule and clipping existed were trained with neither.
_OLD_OPTIMIZER = {"schedule": "constant", "clip_norm": None}

# A task acts on (or next to) the layout handle named by a word of its name, in the layout's order
# (`layouts.HANDLE_MOUNTS`: drawer, slider, button, switch); table tasks use none.
_HANDLE_WORDS = ("drawer", "slider", "led", "lightbulb")


@functools.cache
def handles_used() -> np.ndarray:
    """[NUM_TASKS, 4] bool, read-only: the layout handles each task acts on (the drawer for
    push_into_drawer and the drawer lifts, the slider for the shelf lifts and places, the button for
    the LED, the switch for the lightbulb). Cached: `mix_layout` reads it at every BC step."""
    used = np.array([[w in name.split("_") for w in _HANDLE_WORDS] for name in symbolic.TASK_NAMES])
    used.flags.writeable = False
    return used


@functools.cache
def _all_handle_mounts() -> np.ndarray:
    return np.stack([layouts.handle_mounts(s) for s in layouts.SCENES])


def mix_layout(
    layout: np.ndarray, scene: np.ndarray, task: np.ndarray, p: float, sources, rng: np.random.Generator
) -> np.ndarray:
    """Layout augmentation for BC: layout [B, H, 12], scene and task ids [B] -> [B, H, 12].

    Each handle that sample's task does not use (`handles_used`) is, with probability `p`, moved to
    where the same handle sits in a scene drawn uniformly from `sources` (scene ids, the training
    scenes), at the same joint position: its mount's offset between the two scenes is added to every
    frame of the window. The used handles and everything else stay as recorded, so the action still
    fits what the task needs; the other handles stop naming the scene."""
    mounts = _all_handle_mounts()  # [S, 4, 3]
    b, n = layout.shape[0], len(layouts.HANDLE_MOUNTS)
    sources = np.asarray(sources, np.int64)
    other = sources[rng.integers(len(sources), size=(b, n))]  # [B, 4]
    move = (rng.random((b, n)) < p) & ~handles_used()[task]
    delta = mounts[other, np.arange(n)] - mounts[scene]  # [B, 4, 3]
    delta = np.where(move[..., None], delta, 0.0).reshape(b, 1, 3 * n)
    return (layout + delta).astype(layout.dtype)


class EmaState(NamedTuple):
    """`param_ema`'s state: `ema`, the moving average (a pytree like the parameters)."""

    ema: Any


def param_ema(decay: float) -> optax.GradientTransformation:
    """An exponential moving average of the parameters, kept in the optimiser state and passing the
    updates through unchanged; the last link of a chain, so that it averages the parameters each step
    ends at (`optax.incremental_update`). It starts from the initial parameters, so it needs no bias
    correction."""

    def init(params):
        return EmaState(jax.tree.map(jnp.array, params))  # a copy: the BC steps donate both

    def update(updates, state, params=None):
        if params is None:
            raise ValueError("param_ema needs the parameters (pass them to update)")
        new = optax.apply_updates(params, updates)
        return updates, EmaState(optax.incremental_update(new, state.ema, 1.0 - decay))

    return optax.GradientTransformation(init, update)


def make_optimizer(cfg: BCConfig) -> optax.GradientTransformation:
    """AdamW at `cfg.lr` with `cfg.schedule`, after clipping the gradient's global norm, and then
    `param_ema` when `cfg.ema_decay` is set (its state is then the chain's last)."""
    lr = cfg.lr
    if cfg.schedule == "cosine":
        warmup = min(cfg.warmup, cfg.steps // 10)
        decay = max(cfg.steps, warmup + 1)
        lr = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, warmup, decay, end_value=cfg.lr * 0.01)
    tx = optax.adamw(lr, weight_decay=cfg.weight_decay)
    if cfg.clip_norm is not None:
        tx = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), tx)
    return tx if cfg.ema_decay is None else optax.chain(tx, param_ema(cfg.ema_decay))


def policy_inputs(batch: dict, table: jax.Array) -> models.PolicyInput:
    """ChunkSampler batch -> PolicyInput ([B, 384], [B, H, d])."""
    return models.PolicyInput(
        table[batch["phrasing"]], batch["robot_obs"], batch["scene_obs"], batch["layout"]
    )


def bc_loss(params, batch: dict, cfg: BCConfig, table: jax.Array) -> tuple[jax.Array, dict]:
    """The BC loss of a ChunkSampler batch (module docstring) and its metrics: nll (the policy's
    discretised action NLL), sq_err (squared error of the arm mean, summed over its 6 dims) and
    mean_abs_err, each a batch mean."""
    mean, log_std, logit = models.policy_apply(params, policy_inputs(batch, table), cfg.model)
    arm = batch["action"][:, : distributions.ARM_DIMS]
    sq = jnp.sum((mean - arm) ** 2, axis=-1).mean()
    if cfg.mean_weight is None:
        nll = -distributions.action_log_prob(mean, log_std, logit, batch["action"]).mean()
        loss = nll
    else:
        fixed = jax.lax.stop_gradient(mean)
        nll = -distributions.action_log_prob(fixed, log_std, logit, batch["action"]).mean()
        loss = nll + cfg.mean_weight * sq
    return loss, {"nll": nll, "sq_err": sq, "mean_abs_err": jnp.abs(mean - arm).mean()}


def _update(cfg: BCConfig, tx: optax.GradientTransformation, table: jax.Array):
    """(params, opt_state, batch) -> (params, opt_state, metrics): one BC step, not jitted."""

    def update(params, opt_state, batch):
        (_, metrics), grads = jax.value_and_grad(bc_loss, has_aux=True)(params, batch, cfg, table)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics

    return update


def make_train_step(cfg: BCConfig, tx: optax.GradientTransformation, table: jax.Array):
    """(params, opt_state, batch) -> (params, opt_state, metrics), jitted."""
    return jax.jit(_update(cfg, tx, table))


def make_train_steps(cfg: BCConfig, tx: optax.GradientTransformation, table: jax.Array):
    """(params, opt_state, batches) -> (params, opt_state, metrics), jitted: the steps of
    `make_train_step` over batches stacked on a leading axis [K, ...], in order, in one `lax.scan`;
    metrics are the last step's. One call per K steps: the paper-size step is a few ms of small
    kernels on a GPU, where a dispatch and a host-to-device copy per step would cost as much."""
    update = _update(cfg, tx, table)

    def body(carry, batch):
        params, opt_state, metrics = update(*carry, batch)
        return (params, opt_state), metrics

    @functools.partial(jax.jit, donate_argnums=(0, 1))
    def steps(params, opt_state, batches):
        (params, opt_state), metrics = jax.lax.scan(body, (params, opt_state), batches)
        return params, opt_state, jax.tree.map(lambda m: m[-1], metrics)

    return steps


def initial_state(cfg: BCConfig, key: jax.Array) -> checkpoint.TrainState:
    """Behaviour cloning's state before its first step: the initialised policy and its optimizer state
    (also, under `jax.eval_shape`, the shapes a BC checkpoint restores into)."""
    params = models.init_policy(key, cfg.model)
    return checkpoint.TrainState(params, make_optimizer(cfg).init(params), jnp.int32(0), key)


def run_config(cfg: BCConfig, data_path) -> dict:
    """The config saved beside BC's checkpoints: all that shapes the run but its length (a resumed
    run may be asked to go further)."""
    config = {"stage": "bc", "data": str(data_path), **dataclasses.asdict(cfg)}
    config.pop("steps")
    return config


def train_bc(cfg: BCConfig, data_path, out_dir, progress: bool = True, chunk: int = 20) -> dict:
    """Trains (or resumes, from the latest checkpoint in `out_dir`) the base policy.

    `chunk` steps run per device call (`make_train_steps`), aligned to multiples of it (a step that
    cannot be, after a resume or before an end or a checkpoint off the grid, runs alone); the batches
    and their order are those of one step at a time, so it changes the speed, not the run (up to
    float rounding), and is not part of the checkpoint's config.

    Returns a summary (last metrics, steps, checkpoint path); metrics also go to
    `<out_dir>.metrics.jsonl` at every checkpoint.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1, got {chunk}")
    ds = data.Dataset.open(data_path)
    table = jax.device_put(instructions.embedding_table())  # no eager program (see evaluate.eval_setups)
    tx = make_optimizer(cfg)
    key = jax.random.PRNGKey(cfg.seed)
    state = initial_state(cfg, key)
    config = run_config(cfg, data_path)
    out_dir = Path(out_dir)
    if checkpoint.latest_step(out_dir) is not None:
        state = checkpoint.restore(out_dir, state, config=config)
        if progress:
            print(f"resuming from step {int(state.step)} in {out_dir}")
    start = int(state.step)
    subset = None if cfg.demos_per_task is None else ds.first_per_task("train", cfg.demos_per_task)
    sampler = data.ChunkSampler(
        ds, "train", cfg.model.history, batch_size=cfg.batch, episodes=subset,
        gripper_lookahead=cfg.gripper_lookahead,
    )  # fmt: skip
    sources = np.unique(ds.scene_ids[sampler.episodes])  # the training scenes, for `mix_layout`
    step_fn = make_train_step(cfg, tx, table)
    steps_fn = make_train_steps(cfg, tx, table) if chunk > 1 else None
    # committed, as the step returns them: else the step compiles twice (`parallel.replicate`)
    params, opt_state = parallel.replicate((state.params, state.opt_state), None)
    metrics = {}
    log = checkpoint.run_log(out_dir)
    checkpoint.trim_log(log, "step", start)

    def batch_at(step: int) -> dict:
        sampler.reseed(cfg.seed, step)
        batch = sampler.sample()
        if cfg.layout_mix:
            scene = ds.scene_ids[batch["episode"]].astype(np.int64)
            rng = np.random.default_rng([cfg.seed, step, 1])  # per step: a resumed run draws the same
            layout = mix_layout(batch["layout"], scene, batch["task"], cfg.layout_mix, sources, rng)
            batch = {**batch, "layout": layout}
        return batch

    t0 = time.perf_counter()
    done = start
    while done < cfg.steps:
        # a whole chunk when one fits before the end and the next checkpoint, else one step
        next_save = (done // cfg.save_every + 1) * cfg.save_every
        n = chunk if done % chunk == 0 and done + chunk <= min(cfg.steps, next_save) else 1
        if n > 1:
            batches = [batch_at(s) for s in range(done, done + n)]
            stacked = {k: np.stack([b[k] for b in batches]) for k in batches[0]}
            params, opt_state, metrics = steps_fn(params, opt_state, stacked)
        else:
            params, opt_state, metrics = step_fn(params, opt_state, batch_at(done))
        done += n
        # a line after each 20th step (steps 1, 21, 41, ...), as one step at a time printed
        if progress and ((done - 1) // 20 != (done - n - 1) // 20 or done == cfg.steps):
            rate = (done - start) / (time.perf_counter() - t0)
            print(
                f"\rstep {done}/{cfg.steps}  nll {float(metrics['nll']):.3f}  {rate:.1f} steps/s  "
                f"eta {(cfg.steps - done) / rate:.0f} s",
                end="",
                flush=True,
            )
        if done % cfg.save_every == 0 or done == cfg.steps:
            checkpoint.save(
                out_dir, done, checkpoint.TrainState(params, opt_state, jnp.int32(done), key), config
            )
            checkpoint.append_log(log, {"step": done, **{k: float(v) for k, v in metrics.items()}})
    if progress:
        print()
    return {
        "steps": cfg.steps,
        "resumed_from": start,
        "metrics": {k: float(v) for k, v in metrics.items()},
        "checkpoint": str(out_dir),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def load_policy(directory, step: int | None = None, ema: bool = True) -> tuple[dict, models.ModelConfig]:
    """(params, model config) of a policy checkpoint: behaviour cloning (`--stage bc`) or RFTF
    fine-tuning (`--stage ppo`); clear errors for a missing or foreign directory. A BC run with
    `ema_decay` loads as its moving average; `ema=False` gives its last step's parameters instead."""
    saved = checkpoint.load_config(directory)
    if saved.get("stage") not in ("bc", "ppo"):
        raise ValueError(f"{directory} is not a policy checkpoint (stage {saved.get('stage')!r})")
    mcfg = models.ModelConfig.from_dict(saved["model"])
    if saved["stage"] == "ppo":
        from rftf_jax import finetune

        ff = {f.name for f in dataclasses.fields(finetune.FinetuneConfig)}
        fcfg = finetune.FinetuneConfig(**{k: v for k, v in saved.items() if k in ff})

        def target_state():
            policy = models.init_policy(jax.random.PRNGKey(0), mcfg)
            value = models.init_value_from_policy(jax.random.PRNGKey(0), policy, mcfg)
            return finetune.init_state(fcfg, policy, value, jax.random.PRNGKey(0))

        # shapes only: initialising real parameters to restore into would compile and run the init
        return checkpoint.restore(directory, jax.eval_shape(target_state), step=step).params, mcfg
    saved = {**_OLD_OPTIMIZER, **saved}
    cfg = BCConfig(**{k: v for k, v in saved.items() if k in {f.name for f in dataclasses.fields(BCConfig)}
                      and k != "model"}, model=mcfg)  # fmt: skip
    target = jax.eval_shape(lambda: initial_state(cfg, jax.random.PRNGKey(0)))  # shapes only: no init run
    state = checkpoint.restore(directory, target, step=step)
    if ema and cfg.ema_decay is not None:
        return state.opt_state[-1].ema, mcfg
    return state.params, mcfg


def greedy_policy(params: dict, mcfg: models.ModelConfig):
    """The (init, act) pair of `rftf_jax.rollout` for a single-frame (history 1) policy acting greedily
    (each arm dimension at its distribution's mean bin, the gripper at its likelier side)."""
    return policy(params, mcfg, sample=False)


def policy(params: dict, mcfg: models.ModelConfig, sample: bool = False):
    """The (init, act) pair of `rftf_jax.rollout` for a single-frame (history 1) policy: greedy, or with
    `sample` drawing each action from the policy's 1000-bin distribution, as fine-tuning's rollouts
    do (the key comes from the rollout)."""
    if mcfg.history != 1:
        raise ValueError("the policy needs history 1 here (longer histories need a frame buffer)")
    table = jax.device_put(instructions.embedding_table())

    def init(key, task_id, state):
        return ()

    def act(key, task_id, phrasing_id, state, carry):
        x = models.PolicyInput.single_frame(
            table[phrasing_id][None],
            state.obs.robot_obs[None],
            state.obs.scene_obs[None],
            state.obs.layout[None],
        )
        mean, log_std, logit = models.policy_apply(params, x, mcfg)
        if sample:
            return distributions.sample_action(key, mean, log_std, logit)[0], carry
        return distributions.deterministic_action(mean, logit)[0], carry

    return init, act
