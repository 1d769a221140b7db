"""The compiled RFTF iteration, tiny: it runs, compiles once, and changes only the action head."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rftf_jax import finetune, models
from rftf_jax.envs import make_env

MCFG = models.ModelConfig.tiny()
CFG = finetune.FinetuneConfig(num_envs=2, horizon=6, lr=1e-2, epochs=2, minibatches=2)


@pytest.fixture(scope="module")
def run():
    env = make_env("D")
    step = finetune.make_train_iteration(env, CFG, MCFG, [3])
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    policy = models.init_policy(k1, MCFG)
    value = models.init_value_from_policy(k2, policy, MCFG)
    base = jax.tree.map(np.asarray, policy)
    state = finetune.init_state(CFG, policy, value, k3)
    history = []
    for _ in range(3):
        state, metrics = step(state)
        history.append(finetune.scalars(metrics))
        state = finetune.adapt_kl(state, history[-1]["kl"], CFG)
    return step, state, base, history, jax.tree.map(np.asarray, metrics["examples"])


def test_examples_hold_the_values_of_both_outcomes_first_successes(run):
    *_, ex = run
    k = max(1, min(finetune.EXAMPLES, CFG.num_envs // 2))
    assert ex["values"].shape == ex["valid"].shape == (2 * k, CFG.horizon + 1)
    assert ex["success"].shape == ex["task"].shape == (2 * k,)
    assert ex["valid"][:, 0].all() and np.isfinite(ex["values"]).all()
    # successes (if any) come first, failures (if any) last
    assert not (ex["success"][k:].any() and not ex["success"][:k].all())


def test_ahead_of_time_compile_is_called_like_the_iteration(run):
    """bench/ compiles the iteration ahead of time (`step.lower(state).compile()`) and calls the
    result with the state alone, as the jitted iteration is called."""
    step, state, *_ = run
    copy = lambda: jax.tree.map(jnp.array, state)  # noqa: E731  (the iteration donates its state)
    compiled = step.lower(copy()).compile()
    assert compiled.memory_analysis() is not None
    (_, m_aot), (_, m_jit) = compiled(copy()), step(copy())
    np.testing.assert_allclose(finetune.scalars(m_aot)["loss"], finetune.scalars(m_jit)["loss"], rtol=1e-5)


def test_iterations_run_and_report(run):
    _, state, _, history, _ = run
    assert int(state.iteration) == 3
    for m in history:
        assert all(np.isfinite(v) for v in m.values()), m
        assert 0.0 <= m["success_rate"] <= 1.0 and 1 <= m["episode_length"] <= CFG.horizon


def test_compiles_once(run):
    step, *_ = run
    assert step._cache_size() == 1


def test_only_the_action_head_changes(run):
    _, state, base, *_ = run
    for group in ("encoders", "backbone"):
        for a, b in zip(jax.tree.leaves(state.params[group]), jax.tree.leaves(base[group]), strict=True):
            np.testing.assert_array_equal(np.asarray(a), b)
    moved = [
        float(jnp.abs(a - b).max())
        for a, b in zip(jax.tree.leaves(state.params["action"]), jax.tree.leaves(base["action"]), strict=True)
    ]
    assert max(moved) > 0.0
    # the reference (base) policy stays frozen
    for a, b in zip(jax.tree.leaves(state.ref_params), jax.tree.leaves(base), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)


def test_tiny_run_checkpoints_and_resumes_to_the_same_state(tmp_path):
    env = make_env("D")
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    policy = models.init_policy(k1, MCFG)
    value = models.init_value_from_policy(k2, policy, MCFG)
    args = (env, CFG, MCFG, [3], policy, value)
    straight = finetune.train_ppo(*args, tmp_path / "a", iterations=2, progress=False)
    finetune.train_ppo(*args, tmp_path / "b", iterations=1, progress=False)
    resumed = finetune.train_ppo(*args, tmp_path / "b", iterations=2, progress=False)
    assert [r["iteration"] for r in resumed] == [2]
    for key in ("success_rate", "kl", "loss", "mean_value"):
        assert resumed[0][key] == pytest.approx(straight[1][key], rel=1e-5, abs=1e-7), key


def test_a_finetuned_checkpoint_loads_as_a_policy(tmp_path):
    from rftf_jax import bc

    env = make_env("D")
    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    policy = models.init_policy(k1, MCFG)
    value = models.init_value_from_policy(k2, policy, MCFG)
    finetune.train_ppo(env, CFG, MCFG, [3], policy, value, tmp_path / "ft", iterations=1, progress=False)
    params, mcfg = bc.load_policy(tmp_path / "ft")
    assert mcfg == MCFG and set(params) == {"encoders", "backbone", "action"}


def test_scene_set_reward_and_lr_do_not_change_the_program():
    """ABC or D, dense or sparse, any learning rate: the same compiled program (so the persistent
    compilation cache serves all four fine-tuning runs of the protocol and an lr sweep), with only its
    arguments differing; and the lr argument is the one that acts (0 leaves the policy as it was)."""
    import dataclasses

    env = make_env("D")
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    policy = models.init_policy(k1, MCFG)
    state = finetune.init_state(CFG, policy, models.init_value_from_policy(k2, policy, MCFG), k3)
    step_d = finetune.make_train_iteration(env, CFG, MCFG, [3])
    sparse = dataclasses.replace(CFG, dense=False, lr=0.0)
    step_abc = finetune.make_train_iteration(env, sparse, MCFG, [0, 1, 2])
    assert step_abc.stage is step_d.stage  # the same jitted function
    # the lowered programs match too, up to the ids MJX Warp gives its FFI calls per registration
    text = lambda step: re.sub(r"call_id = \d+", "", step.lower(state).as_text())  # noqa: E731
    assert text(step_d) == text(step_abc)
    before = jax.tree.map(np.asarray, state.params["action"])
    frozen, _ = step_abc(jax.tree.map(jnp.array, state))
    for x, y in zip(jax.tree.leaves(frozen.params["action"]), jax.tree.leaves(before), strict=True):
        np.testing.assert_array_equal(np.asarray(x), y)
    np.testing.assert_allclose(finetune.scene_weights([0, 1, 2]), [1 / 3, 1 / 3, 1 / 3, 0])
    with pytest.raises(ValueError):
        finetune.scene_weights([4])


def test_tasks_not_applicable_at_reset_are_refused():
    """`FinetuneConfig.tasks` masks the reset's (state, task) table: a task no reset state admits (a
    chained task) leaves nothing to draw, which is an error when the iteration is built."""
    import dataclasses

    env = make_env("D")
    finetune.make_train_iteration(env, dataclasses.replace(CFG, tasks=("open_drawer",)), MCFG, [3])
    with pytest.raises(ValueError, match="applicable at reset"):
        finetune.make_train_iteration(env, dataclasses.replace(CFG, tasks=("stack_block",)), MCFG, [3])
    with pytest.raises(ValueError, match="unknown tasks"):
        finetune.make_train_iteration(env, dataclasses.replace(CFG, tasks=("open_the_fridge",)), MCFG, [3])
