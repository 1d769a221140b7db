"""rftf_jax.models: shapes, parameter groups, value init from the policy, freezing, log-probs."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rftf_jax import distributions as dist
from rftf_jax import models
from rftf_jax.tasks.instructions import embedding_table

CFG = models.ModelConfig.tiny(history=2)
B = 4


def _random_input(key, cfg=CFG, batch=B) -> models.PolicyInput:
    k_i, k_r, k_s, k_l = jax.random.split(key, 4)
    table = embedding_table()
    rows = np.asarray(jax.random.randint(k_i, (batch,), 0, table.shape[0]))
    h = cfg.history
    return models.PolicyInput(
        instruction=jnp.asarray(table[rows]),
        robot_obs=jax.random.uniform(k_r, (batch, h, 15), minval=-1.0, maxval=1.0),
        scene_obs=jax.random.uniform(k_s, (batch, h, 24), minval=-1.0, maxval=1.0),
        layout=jax.random.uniform(k_l, (batch, h, 12), minval=-1.0, maxval=1.0),
    )


policy_apply = jax.jit(functools.partial(models.policy_apply, cfg=CFG))
value_apply = jax.jit(functools.partial(models.value_apply, cfg=CFG))


@pytest.fixture(scope="module")
def policy():
    return models.init_policy(jax.random.PRNGKey(0), CFG)


@pytest.fixture(scope="module")
def value(policy):
    return models.init_value_from_policy(jax.random.PRNGKey(1), policy, CFG)


@pytest.fixture(scope="module")
def batch():
    return _random_input(jax.random.PRNGKey(2))


def test_shapes_and_ranges(policy, value, batch):
    mean, log_std, logit = policy_apply(policy, batch)
    assert mean.shape == (B, 6) and log_std.shape == (B, 6) and logit.shape == (B,)
    assert np.all(np.abs(mean) <= 1.0)
    assert np.all((log_std >= CFG.log_std_min) & (log_std <= CFG.log_std_max))
    np.testing.assert_allclose(log_std, CFG.log_std_init, atol=0.05)  # small last layer at init
    v = value_apply(value, batch)
    assert v.shape == (B,)
    for x in (mean, log_std, logit, v):
        assert np.all(np.isfinite(x))
    # Different inputs give different outputs (the encoders are wired in).
    assert np.ptp(np.asarray(v)) > 0


def test_parameter_groups(policy, value):
    assert set(policy) == {"encoders", "backbone", "action"}
    assert set(policy["action"]) == {"tokens", "head"}
    assert set(value) == {"encoders", "backbone", "value"}
    assert set(value["value"]) == {"tokens", "head"}
    assert policy["action"]["tokens"].shape == (CFG.num_action_tokens, CFG.width)
    assert value["value"]["tokens"].shape == (CFG.num_value_tokens, CFG.width)


def test_value_from_policy_copies_encoders_and_backbone(policy, value, batch):
    for group in ("encoders", "backbone"):
        chex_equal = jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), policy[group], value[group])
        assert all(jax.tree.leaves(chex_equal))
        assert jax.tree.structure(policy[group]) == jax.tree.structure(value[group])
    # Copies, not aliases: distinct buffers (donating one must not invalidate the other).
    a = jax.tree.leaves(policy["encoders"])[0]
    b = jax.tree.leaves(value["encoders"])[0]
    assert a.unsafe_buffer_pointer() != b.unsafe_buffer_pointer()
    # The value group is fresh: another key gives another head, the same trunk.
    other = models.init_value_from_policy(jax.random.PRNGKey(7), policy, CFG)
    assert not np.array_equal(
        other["value"]["head"]["out"]["kernel"], value["value"]["head"]["out"]["kernel"]
    )
    assert not np.array_equal(other["value"]["tokens"], value["value"]["tokens"])
    assert np.ptp(np.asarray(value_apply(value, batch) - value_apply(other, batch))) > 0
    # The context features are exactly the policy's: with the action group put back, the value
    # model's trunk gives the policy's outputs bit for bit.
    out_p = policy_apply(policy, batch)
    out_v = policy_apply({**value, "action": policy["action"]}, batch)
    for x, y in zip(out_p, out_v, strict=True):
        np.testing.assert_array_equal(x, y)


def _perturbed(params, key, scale=0.3):
    """params moved off their initialisation (small query tokens and heads hide mistakes)."""
    leaves, treedef = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(
        treedef, [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys, strict=True)]
    )


@pytest.mark.parametrize(
    "cfg", [CFG, models.ModelConfig.tiny(num_layers=3, handle_tokens=True)], ids=["h2", "l3"]
)
def test_the_split_backbone_matches_the_masked_one(cfg):
    params = _perturbed(models.init_policy(jax.random.PRNGKey(3), cfg), jax.random.PRNGKey(4))
    x = _random_input(jax.random.PRNGKey(5), cfg)
    queries = params["action"]["tokens"]
    context = models.Encoders(cfg).apply({"params": params["encoders"]}, x)
    q = jnp.broadcast_to(queries[None], (B, *queries.shape))
    want = models.Backbone(cfg).apply({"params": params["backbone"]}, context, q)
    ctx = models.encode_context(params, x, cfg)
    n = 1 + cfg.tokens_per_frame * cfg.history
    head_dim = cfg.width // cfg.num_heads
    assert ctx.keys.shape == ctx.values.shape == (B, cfg.num_layers, n, cfg.num_heads, head_dim)
    got = models.query_features(params["backbone"], ctx, queries, cfg)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
    # A query token moved changes only its own path: another token set on the same context.
    other = queries[::-1] * 2.0
    q2 = jnp.broadcast_to(other[None], (B, *other.shape))
    want2 = models.Backbone(cfg).apply({"params": params["backbone"]}, context, q2)
    np.testing.assert_allclose(
        models.query_features(params["backbone"], ctx, other, cfg), want2, atol=1e-5, rtol=1e-5
    )
    for got_out, want_out in zip(
        models.action_head_apply(params, ctx, cfg), models.policy_apply(params, x, cfg), strict=True
    ):
        np.testing.assert_allclose(got_out, want_out, atol=1e-5, rtol=1e-5)


def test_the_action_gradient_on_a_fixed_context_is_the_full_gradients_action_part(batch):
    params = _perturbed(models.init_policy(jax.random.PRNGKey(6), CFG), jax.random.PRNGKey(7))
    action = jnp.concatenate([jnp.full((B, 6), 0.3), jnp.ones((B, 1))], axis=1)

    def full_loss(p):
        return -dist.action_log_prob(*models.policy_apply(p, batch, CFG), action).mean()

    ctx = models.encode_context(params, batch, CFG)
    trainable, frozen = models.split_trainable(params)

    def action_loss(t):
        return -dist.action_log_prob(*models.action_head_apply({**frozen, **t}, ctx, CFG), action).mean()

    want = models.split_trainable(jax.grad(full_loss)(params))[0]
    got = jax.grad(action_loss)(trainable)
    assert max(float(jnp.abs(w).max()) for w in jax.tree.leaves(want)) > 1e-3  # not a trivial zero
    jax.tree.map(lambda g, w: np.testing.assert_allclose(g, w, atol=1e-5, rtol=1e-4), got, want)


def test_trainable_mask_selects_only_action(policy):
    mask = models.trainable_mask(policy)
    assert jax.tree.structure(mask) == jax.tree.structure(policy)
    assert all(jax.tree.leaves(mask["action"]))
    assert not any(jax.tree.leaves(mask["encoders"])) and not any(jax.tree.leaves(mask["backbone"]))
    n_true = sum(jax.tree.leaves(mask))
    assert n_true == len(jax.tree.leaves(policy["action"]))
    both = models.trainable_mask(policy, ("action", "backbone"))
    assert all(jax.tree.leaves(both["backbone"])) and not any(jax.tree.leaves(both["encoders"]))
    with pytest.raises(ValueError, match="unknown parameter groups"):
        models.trainable_mask(policy, ("actions",))


def _bc_loss(params, x, actions):
    mean, log_std, logit = models.policy_apply(params, x, CFG)
    return -jnp.mean(dist.action_log_prob(mean, log_std, logit, actions))


def test_masked_update_leaves_frozen_params_unchanged(policy, batch):
    actions = jnp.concatenate(
        [jax.random.uniform(jax.random.PRNGKey(3), (B, 6), minval=-0.5, maxval=0.5), jnp.ones((B, 1))], -1
    )
    grads = jax.jit(jax.grad(_bc_loss))(policy, batch, actions)
    # The gradient reaches every group (so freezing is the optimiser's doing, not a dead graph).
    for group in ("encoders", "backbone", "action"):
        assert sum(float(jnp.sum(jnp.abs(g))) for g in jax.tree.leaves(grads[group])) > 0

    mask = models.trainable_mask(policy)
    inverse = jax.tree.map(lambda t: not t, mask)
    recipes = {
        "freeze_optimizer": models.freeze_optimizer(optax.adam(1e-2), policy),
        "masked+zero": optax.chain(
            optax.masked(optax.adam(1e-2), mask), optax.masked(optax.set_to_zero(), inverse)
        ),
        "masked alone": optax.masked(optax.adam(1e-2), mask),
    }
    # One compiled function for the three recipes (compiling is the slow part on CPU).
    step = jax.jit(
        lambda p, g: {n: optax.apply_updates(p, tx.update(g, tx.init(p), p)[0]) for n, tx in recipes.items()}
    )
    results = step(policy, grads)
    for name, new in results.items():
        changed = {
            g: any(
                not np.array_equal(a, b)
                for a, b in zip(jax.tree.leaves(policy[g]), jax.tree.leaves(new[g]), strict=True)
            )
            for g in ("encoders", "backbone", "action")
        }
        assert changed["action"], name
        if name == "masked alone":
            # The pitfall documented in models.py: optax.masked passes raw gradients through.
            assert changed["encoders"] and changed["backbone"]
        else:
            assert not changed["encoders"] and not changed["backbone"], name


def _log_phi_diff(a: float, b: float) -> float:
    """log(Phi(b) - Phi(a)) for a < b in float64 via math.erf/erfc, evaluated in the lower tail."""
    if a + b > 0:  # Phi(b) - Phi(a) = Phi(-a) - Phi(-b)
        a, b = -b, -a
    phi = lambda z: 0.5 * math.erfc(-z / math.sqrt(2.0)) if z > -math.inf else 0.0
    return math.log(phi(b) - phi(a))


def _numpy_log_prob(mean, log_std, logit, action, n=dist.NUM_BINS) -> float:
    """Direct float64 computation of the 7-d action log-probability, bin mass
    Phi((e_hi - mu) / s) - Phi((e_lo - mu) / s), the outer bins absorbing the tails."""
    edges = np.linspace(-1.0, 1.0, n + 1)
    total = 0.0
    for d in range(6):
        mu, s = float(mean[d]), math.exp(float(log_std[d]))
        k = int(np.clip(np.floor((action[d] + 1.0) / 2.0 * n), 0, n - 1))
        hi = math.inf if k == n - 1 else (edges[k + 1] - mu) / s
        lo = -math.inf if k == 0 else (edges[k] - mu) / s
        total += _log_phi_diff(lo, hi)
    p_open = 1.0 / (1.0 + math.exp(-float(logit)))
    return total + math.log(p_open if action[6] > 0 else 1.0 - p_open)


action_log_prob = jax.jit(dist.action_log_prob)


def test_log_prob_matches_numpy(policy, batch):
    # Spread the head's outputs (a fresh head gives mean ~ 0, log_std ~ init) to test more of the range.
    head = policy["action"]["head"]
    out = head["out"]
    key = jax.random.PRNGKey(4)
    spread = {
        **policy,
        "action": {
            **policy["action"],
            "head": {**head, "out": {**out, "kernel": 0.5 * jax.random.normal(key, out["kernel"].shape)}},
        },
    }
    mean, log_std, logit = (np.asarray(a) for a in policy_apply(spread, batch))
    assert np.ptp(mean) > 0.1 and np.ptp(log_std) > 0.1
    # Actions within 4 std of the mean (beyond +-1 they fall in the tail bins), plus the model's samples.
    u = np.asarray(jax.random.uniform(jax.random.PRNGKey(5), (B, 6), minval=-4.0, maxval=4.0))
    arm = np.clip(mean + np.exp(log_std) * u, -1.1, 1.1)
    grip = np.where(np.arange(B) % 2 == 0, 1.0, -1.0)[:, None]
    near = np.concatenate([arm, grip], -1).astype(np.float32)
    sampled = np.asarray(jax.jit(dist.sample_action)(jax.random.PRNGKey(6), mean, log_std, logit))
    actions = np.concatenate([near, sampled])
    bins = np.asarray(dist.bin_index(actions[:, :6]))
    assert np.any(bins == 0) or np.any(bins == dist.NUM_BINS - 1)  # a tail bin is exercised
    m2, s2, l2 = (np.concatenate([a, a]) for a in (mean, log_std, logit))
    got = np.asarray(action_log_prob(m2, s2, l2, actions))
    want = [_numpy_log_prob(m2[i], s2[i], l2[i], actions[i]) for i in range(2 * B)]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=2e-3)


def test_angles_wrap(policy, batch):
    """A roll of +pi - eps and -pi + eps (the same orientation) give (nearly) the same outputs."""
    eps = 1e-4
    r = np.asarray(batch.robot_obs).copy()
    s = np.asarray(batch.scene_obs).copy()
    r_a, r_b, s_a, s_b = r.copy(), r.copy(), s.copy(), s.copy()
    r_a[..., 3], r_b[..., 3] = np.pi - eps, -np.pi + eps
    for k in range(3):
        s_a[..., 6 + 6 * k + 3], s_b[..., 6 + 6 * k + 3] = np.pi - eps, -np.pi + eps
    xa = batch.replace(robot_obs=jnp.asarray(r_a), scene_obs=jnp.asarray(s_a))
    xb = batch.replace(robot_obs=jnp.asarray(r_b), scene_obs=jnp.asarray(s_b))
    for a, b in zip(policy_apply(policy, xa), policy_apply(policy, xb), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-3)
    # Whereas a real change of angle does change the output.
    xc = batch.replace(robot_obs=jnp.asarray(r_a).at[..., 3].set(0.0))
    assert not np.allclose(policy_apply(policy, xa)[0], policy_apply(policy, xc)[0], atol=1e-6)


def test_jit_compiles_once(policy, batch):
    traces = []

    def fn(params, x):
        traces.append(1)
        return models.policy_apply(params, x, CFG)

    jitted = jax.jit(fn)
    first = jitted(policy, batch)
    second = jitted(policy, _random_input(jax.random.PRNGKey(9)))
    assert len(traces) == 1
    assert not np.array_equal(first[0], second[0])


def test_single_frame_and_config_checks(policy):
    cfg = models.ModelConfig.tiny()  # history 1
    params = jax.eval_shape(
        lambda k: models.init_policy(k, cfg), jax.random.PRNGKey(0)
    )  # shapes only, no compile
    x = models.PolicyInput.single_frame(
        jnp.zeros((2, 384)), jnp.zeros((2, 15)), jnp.zeros((2, 24)), jnp.zeros((2, 12))
    )
    assert x.history == 1
    mean, _, _ = jax.eval_shape(functools.partial(models.policy_apply, cfg=cfg), params, x)
    assert mean.shape == (2, 6)
    with pytest.raises(ValueError, match="do not match ModelConfig"):
        jax.eval_shape(
            functools.partial(models.policy_apply, cfg=models.ModelConfig.tiny(width=64)), params, x
        )
    with pytest.raises(ValueError, match="frames of history"):
        jax.eval_shape(functools.partial(models.policy_apply, cfg=CFG), policy, x)
    with pytest.raises(ValueError, match="multiple of num_heads"):
        models.ModelConfig(width=30, num_heads=4)


def test_ee_relative_features_and_old_configs():
    x = models.PolicyInput.single_frame(
        jnp.zeros((2, 384)), jnp.zeros((2, 15)), jnp.zeros((2, 24)), jnp.zeros((2, 12))
    )
    absolute = models.ModelConfig.tiny(ee_relative=False)
    params = jax.eval_shape(lambda k: models.init_policy(k, absolute), jax.random.PRNGKey(0))
    assert params["encoders"]["block"]["kernel"].shape[0] == 9
    with pytest.raises(ValueError, match="ee_relative"):
        jax.eval_shape(functools.partial(models.policy_apply, cfg=models.ModelConfig.tiny()), params, x)
    # a config.json written before the field existed describes params made without it
    saved = {k: v for k, v in dataclasses.asdict(absolute).items() if k != "ee_relative"}
    assert models.ModelConfig.from_dict(saved) == absolute
    assert models.ModelConfig.from_dict(dataclasses.asdict(models.ModelConfig())).ee_relative
    # (point - tcp) * REL_SCALE, per point
    robot = jnp.zeros(15).at[:3].set(jnp.asarray([0.1, -0.2, 0.5]))
    pts = jnp.asarray([[0.1, -0.2, 0.5], [0.2, -0.2, 0.45]])
    np.testing.assert_allclose(models.relative_positions(pts, robot), [[0, 0, 0], [1.0, 0, -0.5]], atol=1e-6)


def test_without_absolute_xy_a_shifted_table_looks_the_same(batch):
    """absolute_xy=False: moving the tcp, the blocks and the fixture handles by the same (dx, dy)
    leaves the outputs as they were (only tcp-relative positions and heights are seen); changed joint
    angles still show unless joint_angles=False; with absolute positions (the default) the move shows."""
    r, s, lay = (np.asarray(a).copy() for a in (batch.robot_obs, batch.scene_obs, batch.layout))
    d = np.asarray([0.13, -0.07])
    r[..., 0:2] += d
    for k in range(3):
        s[..., 6 + 6 * k : 8 + 6 * k] += d
    for k in range(4):
        lay[..., 3 * k : 3 * k + 2] += d
    moved = batch.replace(robot_obs=jnp.asarray(r), scene_obs=jnp.asarray(s), layout=jnp.asarray(lay))
    r[..., 7:14] += 0.3
    moved_joints = moved.replace(robot_obs=jnp.asarray(r))

    def same(x, **flags):
        cfg = dataclasses.replace(CFG, **flags)
        params = models.init_policy(jax.random.PRNGKey(3), cfg)
        return np.allclose(*(models.policy_apply(params, y, cfg)[0] for y in (batch, x)), atol=1e-5)

    assert same(moved, absolute_xy=False) and not same(moved)
    assert not same(moved_joints, absolute_xy=False)
    assert same(moved_joints, absolute_xy=False, joint_angles=False)
    with pytest.raises(ValueError, match="needs ee_relative"):
        models.ModelConfig.tiny(absolute_xy=False, ee_relative=False)


@pytest.mark.parametrize("handle_tokens", [False, True])
def test_handle_tokens_give_each_handle_its_own_token(batch, handle_tokens):
    """handle_tokens: a context token per handle, made from that handle's position alone, so a scene
    that puts known handle places together in a new combination gives tokens seen in training;
    without it the one layout token changes when any handle moves."""
    cfg = dataclasses.replace(CFG, handle_tokens=handle_tokens)
    params = models.init_policy(jax.random.PRNGKey(4), cfg)
    lay = np.asarray(batch.layout).copy()
    lay[..., 3:6] += 0.1  # the slider handle (handle 1), in every frame
    moved = batch.replace(layout=jnp.asarray(lay))
    tokens = [models.Encoders(cfg).apply({"params": params["encoders"]}, x) for x in (batch, moved)]
    t, h = cfg.tokens_per_frame, cfg.history
    assert t == (9 if handle_tokens else 6)
    assert tokens[0].shape == (B, 1 + t * h, cfg.width)
    changed = np.flatnonzero(np.any(np.abs(tokens[0] - tokens[1]) > 1e-6, axis=(0, 2)))
    # after the instruction, each frame is robot, fixtures, 3 blocks, then the layout or 4 handles
    layout_slot = 5 + (1 if handle_tokens else 0)
    np.testing.assert_array_equal(changed, [1 + f * t + layout_slot for f in range(h)])
    other = dataclasses.replace(cfg, handle_tokens=not handle_tokens)
    with pytest.raises(ValueError, match="handle_tokens"):
        jax.eval_shape(functools.partial(models.policy_apply, cfg=other), params, batch)
    assert models.ModelConfig.from_dict({"width": 32}).handle_tokens is False  # checkpoints before it
