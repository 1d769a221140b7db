"""RFTF fine-tuning: one whole iteration (rollout, value scoring, shaped rewards, advantages, PPO
epochs) as one compiled step, `train_iteration(state) -> (state, metrics)`.

Inside the jit: sample (scene, CALVIN initial state, applicable task, fine-tuning phrasing) for every
env; roll the stochastic policy out (`rollout.episode`, `lax.scan`, up to `horizon` steps, ending at
success); score every visited state with the value model; normalise values per episode, shape rewards
and take RFTF advantages (`rewards.episode_advantages`, a reverse `lax.scan`); then PPO epochs over
shuffled minibatches with loss = clipped surrogate + kl_coef * KL to the frozen base policy. Only the
action tokens and head learn: the loss is differentiated with respect to them alone, on the
frozen groups' context computed once per iteration (`models.Context`), and the optimiser zeroes
any update of the other groups as a second guard (`models.freeze_optimizer`). The Python loop
outside only logs, adapts kl_coef and checkpoints.

With a `mesh` (`rftf_jax.parallel`), the same iteration runs data-parallel: each device steps its
slice of the envs, the per-step arrays and minibatches are split over the devices, parameters are
replicated and gradients are averaged over the whole (global) minibatch; the result matches one
device for the same seed and `num_envs` up to float reduction order.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rftf_jax import bc, distributions, models, parallel, ppo, rewards, rollout
from rftf_jax.envs import layouts
from rftf_jax.envs.playtable import PlaytableEnv
from rftf_jax.tasks import instructions, symbolic

EXAMPLES = 4  # episodes of each outcome whose values an iteration returns for plots
TRAINABLE = ("action",)  # the parameter groups fine-tuning trains (`models.GROUPS`)


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """Attributes (paper defaults where the paper gives them):
    num_envs: episodes per iteration.
    horizon: step limit of an episode (CALVIN: 360).
    gamma, lam: discount and trace parameter of the shaped-reward sum.
    eta_success, eta_failure: advantage scales (paper: 0.25, 1).
    clip_eps: PPO clip range (0.2).
    lr: Adam learning rate of the action head (paper: 1e-7).
    epochs, minibatches: PPO passes over an iteration's steps and minibatches per pass.
    kl_coef, kl_target: initial KL coefficient and the adaptive target.
    kl_estimator: "k3" (the issue's exp(d) - d - 1) or "k2" (d^2 / 2), `ppo.kl_to_reference`; k3
      blows up once the policy moves far from the actions it sampled (session 30, lr >= 1e-3).
    advantage_norm: "none" (the paper's advantages as they are), "batch" (centred and scaled to unit
      spread over the iteration's valid steps) or "task" (centred per task, then scaled),
      `ppo.standardize_advantages`; not the paper's, a candidate for this benchmark (session 31).
    dense: shaped rewards (True) or the sparse ablation (rewards 0, A = eta * I).
    tasks: fine-tune on these tasks only (names; None: every task applicable at reset), e.g. the
      tasks a small base policy was trained on.
    """

    num_envs: int = 64
    horizon: int = 360
    gamma: float = 0.99
    lam: float = 0.95
    eta_success: float = 0.25
    eta_failure: float = 1.0
    clip_eps: float = 0.2
    lr: float = 1e-7
    epochs: int = 2
    minibatches: int = 4
    kl_coef: float = 0.1
    kl_target: float = 0.01
    dense: bool = True
    tasks: tuple[str, ...] | None = None
    kl_estimator: str = dataclasses.field(default="k3", metadata={"new_field": True})
    advantage_norm: str = dataclasses.field(default="none", metadata={"new_field": True})

    def __post_init__(self):
        if self.kl_estimator not in ppo.KL_ESTIMATORS:
            raise ValueError(f"kl_estimator must be one of {ppo.KL_ESTIMATORS}, got {self.kl_estimator!r}")
        if self.advantage_norm not in ppo.ADVANTAGE_NORMS:
            raise ValueError(
                f"advantage_norm must be one of {ppo.ADVANTAGE_NORMS}, got {self.advantage_norm!r}"
            )


@struct.dataclass
class FinetuneState:
    """Attributes:
    params: the policy being fine-tuned; ref_params: the frozen base policy (the iteration reads only
    its action group: its encoders and backbone are params', frozen); value_params: the value model;
    opt_state: optimiser state (action group only); kl_coef: [] current KL coefficient; key: PRNG key;
    iteration: [] int32."""

    params: dict
    ref_params: dict
    value_params: dict
    opt_state: optax.OptState
    kl_coef: jax.Array
    key: jax.Array
    iteration: jax.Array


def make_optimizer(cfg: FinetuneConfig, params: dict, lr: jax.Array | float | None = None):
    """Adam on the action group (the rest frozen), at `lr` (default cfg.lr; the compiled iteration
    passes its lr argument here, a traced scalar: Adam's state does not depend on it)."""
    return models.freeze_optimizer(optax.adam(cfg.lr if lr is None else lr), params, TRAINABLE)


# One program per tree, not one eager copy per leaf shape (each a compile, on a GPU too).
_copy_tree = jax.jit(lambda t: jax.tree.map(jnp.copy, t))


def init_state(cfg: FinetuneConfig, policy_params: dict, value_params: dict, key: jax.Array) -> FinetuneState:
    """A fresh state; copies its inputs, since the compiled iteration donates (consumes) the state."""
    tx = make_optimizer(cfg, policy_params)
    return FinetuneState(
        params=_copy_tree(policy_params),
        ref_params=_copy_tree(policy_params),
        value_params=_copy_tree(value_params),
        opt_state=jax.jit(tx.init)(policy_params),
        kl_coef=jnp.float32(cfg.kl_coef),
        key=key,
        iteration=jnp.int32(0),
    )


def make_train_iteration(
    env: PlaytableEnv, cfg: FinetuneConfig, mcfg: models.ModelConfig, scene_ids, mesh=None
):
    """The compiled iteration for one env, config and model: (FinetuneState) -> (FinetuneState, metrics).

    metrics: scalars (`scalars(metrics)` gives them as floats) and "examples", the raw values [2k, T+1]
    with valid [2k, T+1], success [2k] and task [2k] of up to k = EXAMPLES episodes that succeeded
    followed by as many that failed (fewer of a kind show as the other kind's flag).

    scene_ids: the global scene ids to fine-tune in (e.g. [3] for D, [0, 1, 2] for ABC).

    The scene set, `cfg.dense` and `cfg.lr` enter the compiled program as arguments, not constants, so
    runs that differ only in them (ABC or D, dense or sparse, a learning-rate sweep) share one program:
    the same jitted function within a process, and with the JAX implementation the same entry of the
    persistent compilation cache (`rftf_jax.jaxcache`) across processes.
    mesh: None for one device, or a `parallel.make_mesh` mesh to split the cfg.num_envs envs over (it
      must divide them); the state then goes in replicated on it (`parallel.replicate`) and comes
      out so, as do the metrics.
    """
    # host tables go in with device_put: jnp.asarray of a host array compiles a program per shape
    table = jax.device_put(instructions.embedding_table())
    phr_ids, phr_counts = jax.device_put(instructions.phrasing_index("train"))
    codes = jax.device_put(symbolic.initial_state_codes())
    applicable = symbolic.initial_applicability_table()
    if cfg.tasks is not None:
        applicable = applicable & symbolic.task_mask(cfg.tasks)[None, :]
        if not applicable.any():
            raise ValueError(f"none of the tasks {list(cfg.tasks)} is applicable at reset")
    applicable = jax.device_put(applicable)
    weights = scene_weights(scene_ids)
    n_steps = cfg.num_envs * cfg.horizon
    if n_steps % cfg.minibatches:
        raise ValueError("num_envs * horizon must be divisible by minibatches")
    per_device = parallel.check_batch(cfg.num_envs, mesh)
    env.check_batch(per_device)
    shard = lambda t: parallel.constrain(t, mesh)  # batch axis over the devices; identity without a mesh

    def iteration(state: FinetuneState, weights: jax.Array, dense: jax.Array, lr: jax.Array):
        key, k_setup, k_scene, k_phr, k_roll, k_ppo = jax.random.split(state.key, 6)
        idx, task = symbolic.sample_task_pairs(k_setup, cfg.num_envs, codes, applicable)
        scenes = jax.random.choice(k_scene, weights.shape[0], (cfg.num_envs,), p=weights).astype(jnp.int32)
        phrasing = instructions.sample_phrasing_ids(k_phr, task, phr_ids, phr_counts)

        def one_env(params, k, scene, init_codes, task_id, phrasing_id):
            p_init, p_act = bc.policy(params, mcfg, sample=True)
            ep, _ = rollout.episode(
                env, p_init, p_act, k, scene, init_codes, task_id, phrasing_id, cfg.horizon
            )
            return ep

        # `rollout.rollout`, with each device stepping its slice of envs: the per-env keys are split
        # from k_roll for the whole batch (as `rollout.rollout` does), whatever the device count.
        env_keys = jax.random.split(k_roll, cfg.num_envs)
        with jax.named_scope("rollout"):
            eps = parallel.map_envs(one_env, mesh)(state.params, env_keys, scenes, codes[idx], task, phrasing)
        eps = shard(eps)
        # [B, T+1, d]; a diverged episode's frames are frozen at its last finite state, and this
        # zeroes what is non-finite anyway (a reset that failed), so no NaN reaches a gradient
        obs_all = tuple(
            jnp.where(jnp.isfinite(x), x, 0.0) for x in (eps.robot_obs, eps.scene_obs, eps.layout)
        )
        with jax.named_scope("value_scoring"):  # the scopes name the ops in a profile
            values = models.value_apply(
                state.value_params, shard(models.PolicyInput.flatten_frames(table[phrasing], *obs_all)), mcfg
            )
        values = values.reshape(cfg.num_envs, cfg.horizon + 1)
        adv, rew = jax.vmap(
            lambda v, m, s: rewards.episode_advantages(
                v, m, s, cfg.gamma, cfg.lam, cfg.eta_success, cfg.eta_failure, dense=dense
            )
        )(values, eps.valid, eps.success)
        # diverged episodes stay out of the loss: their failure is the simulator's, not the policy's
        act_valid = eps.valid[:, :-1] & eps.valid[:, 1:] & ~eps.diverged[:, None]
        adv_used = adv
        if cfg.advantage_norm != "none":
            group = task if cfg.advantage_norm == "task" else None
            adv_used = ppo.standardize_advantages(adv, act_valid, group, symbolic.NUM_TASKS)
        obs_act = tuple(x[:, :-1] for x in obs_all)  # frames in which the actions were taken
        x_all = shard(models.PolicyInput.flatten_frames(table[phrasing], *obs_act))
        actions = shard(eps.actions.reshape(n_steps, -1))

        # Only the action group learns, and the base policy shares the frozen encoders and backbone,
        # so one context pass serves the old and the base log-probabilities and every minibatch, and
        # a minibatch differentiates the action tokens' path alone (`models.Context`).
        trainable_of = lambda p: models.split_trainable(p, TRAINABLE)[0]
        _, frozen = models.split_trainable(state.params, TRAINABLE)
        with jax.named_scope("context"):
            ctx_all = shard(jax.lax.stop_gradient(models.encode_context(state.params, x_all, mcfg)))

        def logp_of(trainable, ctx, a):
            out = models.action_head_apply({**frozen, **trainable}, ctx, mcfg)
            return distributions.action_log_prob(*out, a)

        logp_old = jax.lax.stop_gradient(logp_of(trainable_of(state.params), ctx_all, actions))
        logp_ref = jax.lax.stop_gradient(logp_of(trainable_of(state.ref_params), ctx_all, actions))
        flat_adv, flat_valid = shard((adv_used.reshape(n_steps), act_valid.reshape(n_steps)))
        tx = make_optimizer(cfg, state.params, lr)
        zero_frozen = jax.tree.map(jnp.zeros_like, frozen)  # the optimiser takes the whole tree

        def loss_fn(trainable, mb):
            ctx, a, lo, lr_, ad, m = mb
            logp = logp_of(trainable, ctx, a)
            surr, sm = ppo.clipped_surrogate(logp, lo, ad, m, cfg.clip_eps)
            kl = ppo.kl_to_reference(logp, lr_, m, cfg.kl_estimator)
            return surr + state.kl_coef * kl, (kl, sm.clip_fraction)

        def epoch(carry, k):
            params, opt_state = carry
            perm = jax.random.permutation(k, n_steps).reshape(cfg.minibatches, -1)

            def minibatch(c, ix):
                params, opt_state = c
                take = lambda t: jax.tree.map(lambda y: y[ix], t)
                mb = (take(ctx_all), actions[ix], logp_old[ix], logp_ref[ix], flat_adv[ix], flat_valid[ix])
                mb = shard(mb)  # each device differentiates its part; XLA all-reduces the gradient
                grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
                (loss, (kl, clip)), grads = grad_fn(trainable_of(params), mb)
                updates, opt_state = tx.update({**zero_frozen, **grads}, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), (loss, kl, clip)

            return jax.lax.scan(minibatch, (params, opt_state), perm)

        with jax.named_scope("ppo_update"):
            (params, opt_state), (loss, kl, clip) = jax.lax.scan(
                epoch, (state.params, state.opt_state), jax.random.split(k_ppo, cfg.epochs)
            )
        valid_states = eps.valid.sum()
        k = max(1, min(EXAMPLES, cfg.num_envs // 2))
        examples = jnp.concatenate([jnp.argsort(~eps.success)[:k], jnp.argsort(eps.success)[:k]])
        metrics = {
            "success_rate": eps.success.mean(),
            "episode_length": eps.length.mean(),
            "diverged": eps.diverged.mean(),
            "env_steps": eps.length.sum(),
            "mean_value": (values * eps.valid).sum() / valid_states,
            "mean_reward": (rew * act_valid).sum() / jnp.maximum(act_valid.sum(), 1),
            "mean_advantage": (adv * act_valid).sum() / jnp.maximum(act_valid.sum(), 1),  # before any norm
            "loss": loss[-1].mean(),
            "kl": kl[-1].mean(),
            "clip_fraction": clip[-1].mean(),
            # A few episodes' raw values for plots (Figure 4): up to k that succeeded, then k that failed.
            "examples": {
                "values": values[examples],
                "valid": eps.valid[examples],
                "success": eps.success[examples],
                "task": task[examples],
            },
        }
        new = state.replace(params=params, opt_state=opt_state, key=key, iteration=state.iteration + 1)
        return new, metrics

    # One jitted function per (env, config up to `dense` and `lr`, model, mesh): within a process its
    # compilation is reused by every run that differs only in the scenes, the reward, the lr or the KL
    # coefficient's start and target (the coefficient is in the state, its target used outside).
    memo_key = (
        id(env),
        dataclasses.replace(cfg, dense=True, lr=0.0, kl_coef=0.0, kl_target=0.0),
        mcfg,
        id(mesh),
    )
    if memo_key not in _JITTED:
        if mesh is None:
            jitted = jax.jit(iteration, donate_argnums=0)
        else:
            rep = parallel.replicated(mesh)
            jitted = jax.jit(iteration, donate_argnums=0, in_shardings=rep, out_shardings=rep)
        _JITTED[memo_key] = (jitted, env, mesh)  # env and mesh held so their ids stay theirs
    args = jax.device_put((weights, np.bool_(cfg.dense), np.float32(cfg.lr)))
    return _Bound(_JITTED[memo_key][0], args)


_JITTED: dict = {}


def scalars(metrics: dict) -> dict[str, float]:
    """The scalar metrics of an iteration as Python floats (waits for the iteration)."""
    return {k: float(v) for k, v in metrics.items() if k != "examples"}


def scene_weights(scene_ids, num_scenes: int = len(layouts.SCENES)) -> jax.Array:
    """[num_scenes] float32 sampling weights, uniform over `scene_ids` (global ids, A=0 .. D=3)."""
    ids = [int(i) for i in scene_ids]
    if not ids or min(ids) < 0 or max(ids) >= num_scenes:
        raise ValueError(f"scene ids must be in 0..{num_scenes - 1}, got {ids}")
    weights = np.zeros(num_scenes, np.float32)
    weights[ids] = 1.0 / len(set(ids))
    return jax.device_put(weights)


class _Bound:
    """A jitted iteration, or its jax Lowered / Compiled stage, with this run's scene weights, reward
    flag and learning rate bound (`args`): called as `iteration(state)`, and `lower(state)` /
    `compile()` give the same kind of object again, so ahead-of-time compiled programs are called
    alike. Every other attribute (`_cache_size`, `memory_analysis`, `as_text`, ...) is the wrapped
    object's own."""

    def __init__(self, stage, args: tuple):
        self.stage, self.args = stage, args

    def __call__(self, state: FinetuneState):
        return self.stage(state, *self.args)

    def lower(self, state: FinetuneState) -> _Bound:
        return _Bound(self.stage.lower(state, *self.args), self.args)

    def compile(self) -> _Bound:
        return _Bound(self.stage.compile(), self.args)

    def __getattr__(self, name):
        return getattr(self.stage, name)


# One compiled update, not five eager ops each compiled; the target static, so that its band is
# computed in Python as in the eager call.
_adapt_kl_coef = jax.jit(ppo.adapt_kl_coef, static_argnums=2)


def adapt_kl(state: FinetuneState, kl: float, cfg: FinetuneConfig) -> FinetuneState:
    """The Python loop's KL-coefficient update between iterations (`ppo.adapt_kl_coef`)."""
    return state.replace(kl_coef=_adapt_kl_coef(state.kl_coef, jnp.float32(kl), cfg.kl_target))


def train_ppo(
    env: PlaytableEnv,
    cfg: FinetuneConfig,
    mcfg: models.ModelConfig,
    scene_ids,
    policy_params: dict,
    value_params: dict,
    out_dir,
    iterations: int,
    seed: int = 0,
    save_every: int = 1,
    progress: bool = True,
    mesh=None,
) -> list[dict]:
    """The Python loop: iterate, log a line per iteration (episodes/s, success, KL, clip fraction, mean
    value), adapt the KL coefficient, checkpoint (resuming from the latest checkpoint in `out_dir`).
    Metrics also go to `<out_dir>.metrics.jsonl`. Returns the metrics of the iterations run now.
    mesh: as in `make_train_iteration` (None: one device); with several processes only process 0
    prints and writes the metrics file."""
    import json
    import time
    from pathlib import Path

    from rftf_jax import checkpoint

    out_dir = Path(out_dir)
    state = parallel.replicate(init_state(cfg, policy_params, value_params, jax.random.PRNGKey(seed)), mesh)
    progress = progress and parallel.is_main_process()
    run_config = {"stage": "ppo", "scenes": [int(s) for s in scene_ids], "seed": seed,
                  **checkpoint.config_fields(cfg), "model": dataclasses.asdict(mcfg)}  # fmt: skip
    if checkpoint.latest_step(out_dir) is not None:
        state = checkpoint.restore(out_dir, state, config=run_config)
        if progress:
            print(f"resuming from iteration {int(state.iteration)} in {out_dir}")
    step = make_train_iteration(env, cfg, mcfg, scene_ids, mesh=mesh)
    rows = []
    t0 = time.perf_counter()
    start = int(state.iteration)
    log = checkpoint.run_log(out_dir)
    if parallel.is_main_process():
        checkpoint.trim_log(log, "iteration", start)
    for it in range(start, iterations):
        t_it = time.perf_counter()
        state, metrics = step(state)
        m = scalars(metrics)
        if it == 0:  # the base policy's own rollouts, scored by the value model (Figure 4)
            ex = jax.tree.map(lambda x: np.asarray(x).tolist(), metrics["examples"])
            if parallel.is_main_process():
                (out_dir.parent / f"{out_dir.name}.value_examples.json").write_text(json.dumps(ex))
        state = adapt_kl(state, m["kl"], cfg)
        m |= {"iteration": it + 1, "episodes": (it + 1) * cfg.num_envs, "kl_coef": float(state.kl_coef),
              "iteration_s": time.perf_counter() - t_it}  # fmt: skip
        rows.append(m)
        if parallel.is_main_process():
            checkpoint.append_log(log, m)
        if (it + 1) % save_every == 0 or it + 1 == iterations:
            checkpoint.save(out_dir, it + 1, state, run_config)
        if progress:
            rate = (it + 1 - start) * cfg.num_envs / (time.perf_counter() - t0)
            print(
                f"iter {it + 1}/{iterations}  {rate:.1f} episodes/s  success {m['success_rate']:.2f}  "
                f"kl {m['kl']:.4f} (coef {m['kl_coef']:.3g})  clip {m['clip_fraction']:.3f}  "
                f"value {m['mean_value']:.3f}  eta {(iterations - it - 1) * cfg.num_envs / rate:.0f} s",
                flush=True,
            )
    return rows
