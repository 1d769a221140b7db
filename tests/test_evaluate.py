"""Chain evaluation: bookkeeping by hand, then a scripted policy whose outcomes are known."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_env import INIT
from test_rollout import press_init

from rftf_jax import evaluate, rollout
from rftf_jax.envs import make_env, scripted
from rftf_jax.tasks import TASK_NAMES


def test_advance_by_hand():
    adv = jax.jit(evaluate.advance, static_argnums=(4,))
    i, s, d, sw = adv(jnp.int32(0), jnp.int32(3), jnp.bool_(False), jnp.bool_(True), 10)
    assert (int(i), int(s), bool(d), bool(sw)) == (1, 0, False, True)
    i, s, d, sw = adv(jnp.int32(1), jnp.int32(9), jnp.bool_(False), jnp.bool_(False), 10)
    assert (int(i), int(s), bool(d), bool(sw)) == (1, 10, True, False)  # step limit reached
    i, s, d, sw = adv(jnp.int32(1), jnp.int32(9), jnp.bool_(False), jnp.bool_(True), 10)
    assert (int(i), int(s), bool(d)) == (2, 0, False)  # success on the last allowed step counts
    i, s, d, sw = adv(jnp.int32(4), jnp.int32(2), jnp.bool_(False), jnp.bool_(True), 10)
    assert (int(i), bool(d), bool(sw)) == (5, True, False)  # the fifth success ends the chain
    i, s, d, sw = adv(jnp.int32(2), jnp.int32(4), jnp.bool_(True), jnp.bool_(True), 10)
    assert (int(i), int(s), bool(d), bool(sw)) == (2, 4, True, False)  # an ended chain stays


def test_summary_by_hand():
    tasks = np.array([[0, 1, 2, 3, 4], [5, 6, 7, 8, 9], [0, 6, 2, 8, 4], [1, 1, 1, 1, 1]])
    out = evaluate.summarize(np.array([5, 0, 2, 1]), tasks)
    assert out["L1"] == 0.75 and out["L2"] == 0.5 and out["L3"] == 0.25 and out["L5"] == 0.25
    assert out["avg_len"] == 2.0
    # task 0 tried by chains 0 and 2, both succeeded; task 6 tried by chain 2 (pos 1, succeeded) and
    # chain 1 never reached it; task 5 tried once by chain 1 and failed
    assert out["per_task"][TASK_NAMES[0]] == {"attempts": 2, "success": 1.0}
    assert out["per_task"][TASK_NAMES[5]] == {"attempts": 1, "success": 0.0}
    # task 1: chain 0 position 1 (won), chain 3 positions 0 (won) and 1 (lost)
    assert out["per_task"][TASK_NAMES[1]] == {"attempts": 3, "success": pytest.approx(2 / 3)}


PERIOD, MAX_STEPS = 25, 40


def periodic_press(key, task_id, phrasing_id, state, carry):
    """Presses the button in steps 10..19 of every 25 (absolute env steps): toggles the LED at about
    steps 13, 38, 63, 88, whatever the instruction."""
    cap, yaw = carry
    phase = state.step % PERIOD
    depth = jnp.where((phase >= 10) & (phase < 20), 0.012 + 0.0115 - 0.018, 0.08)
    return scripted.servo_action(state, cap + jnp.stack([0.0, 0.0, depth]), yaw, -1.0), carry


@pytest.fixture(scope="module")
def completed():
    on, off, op, cl = (
        TASK_NAMES.index(t) for t in ("turn_on_led", "turn_off_led", "open_drawer", "close_drawer")
    )
    tasks = jnp.asarray([[on, off, on, op, cl], [op, cl, on, off, on], [on, on, off, off, on]], jnp.int32)
    env = make_env("D")
    run = evaluate.make_evaluator(env, press_init, periodic_press, max_steps=MAX_STEPS)
    sc = jnp.full(3, 3, jnp.int32)
    args = (sc, jnp.tile(jnp.asarray(INIT), (3, 1)), tasks)
    first = np.asarray(run(jax.random.PRNGKey(0), *args))
    again = np.asarray(run(jax.random.PRNGKey(0), *args))
    # the same chains cut to lengths 2, 0 (padding) and 1 (single-task evaluation)
    short = np.asarray(run(jax.random.PRNGKey(0), *args, lengths=jnp.asarray([2, 0, 1], jnp.int32)))
    # their first subtasks one control step at a time (bench/expert_trace.py), from the per-chain keys
    # the evaluator derives from its key, against the evaluator on the same one-subtask chains
    one = jnp.ones(3, jnp.int32)
    single = np.asarray(run(jax.random.PRNGKey(0), *args, lengths=one))
    begin, step = evaluate.make_chain_stepper(env, lambda _: (press_init, periodic_press), MAX_STEPS)
    keys, _ = evaluate.chain_keys(jax.random.PRNGKey(0), 3)
    cs = begin((), keys, *args, one, jnp.full((3, 5), -1, jnp.int32))
    for t in range(rollout.SETTLE_STEPS + MAX_STEPS):
        cs = step((), cs, jax.random.PRNGKey(t))
        if t == rollout.SETTLE_STEPS - 1:
            at_start = jax.tree.map(np.asarray, cs)
    stepped = (single, np.asarray(cs.index), np.asarray(cs.done))
    # the state `rollout.settle` gives from each chain's reset, as demonstrations and fine-tuning start
    resets = jax.vmap(lambda k, sc, c: env.reset(jax.random.split(k, 3)[0], sc, c))(keys, *args[:2])
    settled = jax.jit(jax.vmap(lambda s: rollout.settle(env, s, rollout.SETTLE_STEPS)))(resets)
    return first, again, np.asarray(tasks), short, stepped, (at_start, jax.tree.map(np.asarray, settled))


def test_chains_advance_on_success_and_stop_on_failure(completed):
    done, *_ = completed
    # on, off, on succeed, open_drawer times out; open_drawer fails at once; the second
    # turn_on_led starts with the LED on, so it can never fire
    assert done.tolist() == [3, 0, 1]


def test_same_seed_same_numbers(completed):
    done, again, tasks, *_ = completed
    np.testing.assert_array_equal(done, again)
    out = evaluate.summarize(done, tasks)
    assert out["L1"] == pytest.approx(2 / 3) and out["L3"] == pytest.approx(1 / 3)
    assert out["avg_len"] == pytest.approx(4 / 3)


def test_chain_lengths_end_chains_early(completed):
    short = completed[3]
    assert short.tolist() == [2, 0, 1]


def test_the_stepper_ends_each_chain_where_the_evaluator_does(completed):
    """`make_chain_stepper`, stepped by hand, agrees with the evaluator it shares its parts with."""
    single, index, ended = completed[4]
    assert single.tolist() == [1, 0, 1]  # as test_chains_advance_on_success_and_stop_on_failure's firsts
    np.testing.assert_array_equal(index, single)
    assert ended.all()


def test_single_task_chains_pad_to_one_batch():
    sc, codes, tasks, lengths, phr = evaluate.single_task_chains(
        jnp.asarray([3, 1]),
        jnp.asarray(INIT)[None].repeat(2, 0),
        jnp.asarray([4, 7]),
        jnp.asarray([9, 11]),
        5,
    )
    assert sc.shape == (5,) and codes.shape == (5, 8) and tasks.shape == (5, 5) and phr.shape == (5, 5)
    assert lengths.tolist() == [1, 1, 0, 0, 0]
    assert tasks[:2, 0].tolist() == [4, 7] and phr[:2, 0].tolist() == [9, 11]
    with pytest.raises(ValueError):
        evaluate.single_task_chains(sc[:2], codes[:2], tasks[:2, 0], phr[:2, 0], 1)


def test_single_task_success_reads_only_the_real_episodes():
    """The padding rows' results (here all successes, and one diverged) never count."""
    seen = {}

    def run(params, key, sc, codes, tasks, progress, lengths, phrasings, with_diverged):
        seen.update(lengths=np.asarray(lengths), tasks=np.asarray(tasks), phrasings=np.asarray(phrasings))
        done = jnp.asarray([1, 0, 0, 1, 1, 1])  # episodes: task 4 succeeds once of two, task 7 once
        return done, jnp.asarray([False, True, False, False, False, True])

    setups = (
        jnp.asarray([3, 1, 2, 0]),
        jnp.asarray(INIT)[None].repeat(4, 0),
        jnp.asarray([4, 4, 7, 7]),
        jnp.asarray([9, 10, 11, 12]),
    )
    res = evaluate.single_task_success(run, None, jax.random.PRNGKey(0), setups, pad_to=6)
    assert seen["lengths"].tolist() == [1, 1, 1, 1, 0, 0]
    assert seen["tasks"][:4, 0].tolist() == [4, 4, 7, 7]
    assert seen["phrasings"][:4, 0].tolist() == [9, 10, 11, 12]
    assert res["success"] == [True, False, False, True] and res["diverged"] == 1 and res["episodes"] == 4
    assert res["per_task"] == {TASK_NAMES[4]: 0.5, TASK_NAMES[7]: 0.5} and res["mean_task_success"] == 0.5


def test_chains_start_from_the_settled_reset(completed):
    """The first SETTLE_STEPS steps of a chain rest and count for nothing; after them the chain holds
    the state `rollout.settle` makes (step counter 0) as its first subtask's start."""
    cs, settled = completed[5]
    assert (cs.settling == 0).all() and (cs.index == 0).all() and (cs.steps == 0).all() and not cs.done.any()
    np.testing.assert_array_equal(cs.env.step, 0)
    np.testing.assert_allclose(cs.env.data.qpos, settled.data.qpos, atol=1e-6)
    np.testing.assert_allclose(cs.start_info.block_pos, settled.info.block_pos, atol=1e-6)
    np.testing.assert_allclose(cs.env.info.block_pos, settled.info.block_pos, atol=1e-6)


def test_setup_tables_and_chain_keys_compile_no_eager_programs():
    """The evaluator's host tables go in with device_put (an eager jnp.asarray of a host array is a
    compile per shape since jax 0.10, each an LLVM and ptxas run on a GPU) and chain_keys is one
    jitted program: a second call with the same shapes compiles nothing."""
    compiles = []

    def listen(name, duration, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        evaluate.chain_keys(jax.random.PRNGKey(0), 7)  # compiles once
        compiles.clear()
        setups = evaluate.eval_setups(5, "D")
        keys, _ = evaluate.chain_keys(jax.random.PRNGKey(1), 7)
        assert keys.shape == (7, 2) and [s.shape for s in setups] == [(5,), (5, 8), (5, 5)]
        assert compiles == []
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_task_setups_draw_in_one_program():
    """Single-task setups draw in one jitted program: another episode count compiles that program
    again and nothing else (eagerly, each of its ~35 jnp ops compiled per shape)."""
    compiles = []

    def listen(name, duration, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            compiles.append(name)

    key = jax.random.PRNGKey(0)
    evaluate.task_setups(key, 2, [3])
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        setups = evaluate.task_setups(key, 3, [3])
        n = 3 * len(set(setups[2].tolist()))
        assert len(compiles) == 1 and setups[0].shape == setups[2].shape == (n,)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)


def test_chain_evaluator_compiles_its_chunk_once_for_committed_params(caplog):
    """Parameters restored from a checkpoint are committed to a device. The start program reads none
    (the policy's start needs no parameters) and must not prune them: its outputs would be left
    uncommitted while the chunk's are committed, and the chunk compiled twice, once for each."""
    env = make_env("D")

    def policy_fn(prm):
        def act(key, task_id, phrasing_id, state, carry):
            action, carry = periodic_press(key, task_id, phrasing_id, state, carry)
            return action + prm, carry

        return press_init, act

    run = evaluate.make_chain_evaluator(env, policy_fn, max_steps=4)
    params = jax.device_put(jnp.zeros(()), jax.devices()[0])  # committed, as restored arrays are
    tasks = jnp.zeros((2, 5), jnp.int32)
    with caplog.at_level(logging.WARNING), jax.log_compiles(True):
        run(
            params,
            jax.random.PRNGKey(0),
            jnp.full(2, 3, jnp.int32),
            jnp.tile(jnp.asarray(INIT), (2, 1)),
            tasks,
        )
    assert sum("Compiling jit(chunk)" in r.getMessage() for r in caplog.records) == 1
