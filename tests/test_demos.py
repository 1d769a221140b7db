"""The demonstrations stage: the dataset plumbing (a button-pressing script stands in for the experts),
the setups (every task, the seven that need a prefix chain included), and the chained episodes of the
lift-then-place tasks with the real experts, which must start with the block held."""

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_rollout import press_act, press_init

from rftf_jax import data, demos, experts, rollout
from rftf_jax.envs import layouts, make_env
from rftf_jax.tasks import instructions, symbolic

CHAINED = (
    "place_in_slider",
    "place_in_drawer",
    "stack_block",
    "unstack_block",
    "lift_red_block_drawer",
    "lift_blue_block_drawer",
    "lift_pink_block_drawer",
)


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "abc"
    # the press script cannot lift, so no chained tasks here (their prefix would never complete)
    cfg = demos.DemoConfig(scenes="ABC", episodes=3, batch=2, horizon=12, seed=0, chains=False)
    return demos.generate(cfg, str(out), press_init, press_act), out


def fake_runner(T: int, seen: dict | None = None):
    """A stand-in for `demos._runner` (no physics): every episode T steps and successful, the odd
    rows of each batch diverged; `seen` records the expert functions it was built with and the
    program (prefix class) each batch asked for."""

    def make(env, init, act, horizon, start_steps, settle_steps, exec_noise=0.0):
        if seen is not None:
            seen["fns"], seen["exec_noise"] = (init, act), exec_noise

        def run(key, scene_ids, init_codes, task_ids, phrasing_ids, prefix_task_ids, cls=None):
            if seen is not None:
                seen.setdefault("cls", []).append(cls)
            b = scene_ids.shape[0]
            return rollout.Episodes(
                robot_obs=np.zeros((b, T + 1, 15), np.float32),
                scene_obs=np.zeros((b, T + 1, 24), np.float32),
                layout=np.zeros((b, T + 1, 12), np.float32),
                actions=np.zeros((b, T, 7), np.float32),
                valid=np.ones((b, T + 1), bool),
                length=np.full(b, T, np.int32),
                success=np.ones(b, bool),
                scene_id=np.asarray(scene_ids),
                task_id=np.asarray(task_ids),
                phrasing_id=np.asarray(phrasing_ids),
                start_step=np.zeros(b, np.int32),
                diverged=np.arange(b) % 2 == 1,
            )

        return run

    return make


FAKE_ENV = SimpleNamespace(scenes="ABC", scene_id=layouts.SCENES.index, impl="fake")


def test_diverged_episodes_are_not_written(tmp_path, monkeypatch):
    """The writer gets only episodes whose simulation stayed finite; the summary counts the rest."""
    monkeypatch.setattr(demos, "_runner", fake_runner(4))
    cfg = demos.DemoConfig(scenes="ABC", episodes=6, batch=4, horizon=4, chains=False)
    info = demos.generate(cfg, str(tmp_path / "d"), None, None, env=FAKE_ENV)
    # batches of 4 and 2 (padded to 4): rows 1 and 3 of the first, row 1 of the second diverged
    assert info["diverged"] == 3 and info["episodes"] == 3
    assert sum(info["diverged_tasks"].values()) == 3
    assert data.Dataset.open(tmp_path / "d").num_episodes == 3


def test_expert_options_reach_the_expert_and_the_dataset(tmp_path, monkeypatch):
    """DemoConfig.expert runs the scripted expert with those options (the same functions as
    `experts.as_policy` gives for them) and is recorded in the dataset's config."""
    seen = {}
    monkeypatch.setattr(demos, "_runner", fake_runner(4, seen))
    noisy = experts.ExpertConfig(action_noise=0.2, goal_jitter=0.01)
    cfg = demos.DemoConfig(
        scenes="A", episodes=2, batch=2, horizon=4, chains=False, expert=noisy, exec_noise=0.1
    )
    demos.generate(cfg, str(tmp_path / "d"), env=FAKE_ENV)
    assert seen["fns"] == experts.as_policy(noisy) and seen["fns"] != experts.as_policy()
    assert seen["exec_noise"] == 0.1
    meta = data.Dataset.open(tmp_path / "d").meta["config"]
    assert meta["expert"]["action_noise"] == 0.2 and meta["expert"]["goal_jitter"] == 0.01
    assert meta["exec_noise"] == 0.1
    with pytest.raises(ValueError, match="not the expert functions given"):
        demos.generate(cfg, str(tmp_path / "e"), press_init, press_act, env=FAKE_ENV)
    with pytest.raises(ValueError, match="both"):
        demos.generate(dataclasses.replace(cfg, expert=experts.ExpertConfig()), str(tmp_path / "e"),
                       press_init, None, env=FAKE_ENV)  # fmt: skip


def test_single_program_runs_every_batch_with_the_longest_prefix(tmp_path, monkeypatch):
    for single, want in ((False, None), (True, 2)):
        seen = {}
        monkeypatch.setattr(demos, "_runner", fake_runner(4, seen))
        cfg = demos.DemoConfig(scenes="ABC", episodes=64, batch=16, horizon=4, single_program=single)
        demos.generate(cfg, str(tmp_path / str(single)), env=FAKE_ENV)
        assert seen["cls"] == [want] * 4


def test_dataset_is_written_and_loadable(summary):
    info, out = summary
    ds = data.Dataset.open(out)
    assert ds.num_episodes == 3 == info["episodes"]
    assert info["prefix_failed"] == 0
    assert ds.num_steps == info["steps"]
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        assert ep["actions"].shape[0] + 1 == ep["robot_obs"].shape[0]
        assert np.isfinite(ep["robot_obs"]).all()


@pytest.fixture(scope="module")
def setups():
    fn = jax.jit(demos.sample_setups, static_argnums=(1, 3))
    return jax.tree.map(np.asarray, fn(jax.random.PRNGKey(3), 4096, jnp.asarray([0, 1, 2]), True))


def _apply_chain(codes, prefix):
    """The symbolic state after the prefix tasks, or None where one of them does not apply."""
    state = symbolic.decode_state(codes)
    for t in prefix:
        if t < 0:
            continue
        if not symbolic.applicable(state, int(t)):
            return None
        state = symbolic.apply_task(state, int(t))
    return state


def test_setups_are_applicable_and_use_training_phrasings(setups):
    """Every setup's task applies after its prefix chain (at reset when it has none); phrasings are
    training phrasings of the task."""
    sc, init, task, phr, prefix = setups
    table = symbolic.initial_applicability_table()
    codes = symbolic.initial_state_codes()
    for c, t, p, pre in zip(init[:512], task[:512], phr[:512], prefix[:512], strict=True):
        row = int(np.flatnonzero((codes == c).all(axis=1))[0])
        if (pre < 0).all():
            assert table[row, t]
        else:
            state = _apply_chain(c, pre)
            assert state is not None and symbolic.applicable(state, int(t)), (symbolic.TASK_NAMES[t], pre)
        assert instructions.INSTRUCTIONS[p][0] == t and instructions.INSTRUCTIONS[p][1] == "train"
    assert set(sc.tolist()) <= {0, 1, 2}


def test_setups_cover_every_task(setups):
    """All 34 tasks are drawn; the seven that no initial state admits come with their prefix chain,
    in the share their number of start states gives them (624 of 3024 (state, task) pairs)."""
    _, _, task, _, prefix = setups
    counts = np.bincount(task, minlength=symbolic.NUM_TASKS)
    assert (counts > 0).all(), [symbolic.TASK_NAMES[t] for t in np.flatnonzero(counts == 0)]
    chained = np.isin(task, [symbolic.TASK_IDS[t] for t in CHAINED])
    assert ((prefix >= 0).any(axis=1) == chained).all()
    assert abs(chained.mean() - 624 / 3024) < 0.03
    # the last prefix task of a lift-then-place task is the lift of a table block
    for t in ("place_in_slider", "place_in_drawer", "stack_block"):
        last = prefix[task == symbolic.TASK_IDS[t], -1]
        assert all(symbolic.TASK_NAMES[k].startswith("lift_") and symbolic.TASK_NAMES[k].endswith("_table")
                   for k in last)  # fmt: skip
    table, _ = demos.chain_tables()
    assert table.sum() == 3024 and table.all(axis=0).sum() == 1  # place_in_slider starts anywhere


def test_without_chains_setups_apply_at_reset():
    sc, init, task, phr, prefix = jax.jit(demos.sample_setups, static_argnums=(1, 3))(
        jax.random.PRNGKey(0), 256, jnp.asarray([3]), False
    )
    assert (np.asarray(prefix) == -1).all()
    table = symbolic.initial_applicability_table()
    assert table[:, np.asarray(task)].any(axis=0).all()


# --------------------------------------------------------------------------------------------------
# Chained episodes with the experts (scene D, one batch of 4 envs, ~270 control steps)

HORIZON, START_STEPS = 150, 120


@pytest.fixture(scope="module")
def chained_episodes():
    """place_in_slider, place_in_drawer and stack_block after a lift of a table block, next to a task
    without a prefix (turn_on_led), in one batch."""
    env = make_env("D")
    runner = demos.DemoRunner(env, *experts.as_policy(), HORIZON, (START_STEPS, 0))
    tasks = ["place_in_slider", "place_in_drawer", "stack_block", "turn_on_led"]
    base = dict(led=0, lightbulb=0, slider="right", drawer="open", red_block="table", blue_block="table",
                pink_block="slider_left", grasped=0)  # fmt: skip
    lifts = ["lift_blue_block_table", "lift_red_block_table", "lift_red_block_table", None]
    prefix = np.full((4, demos.PREFIX_LEN), -1, np.int32)
    for i, lift in enumerate(lifts):
        if lift:
            prefix[i, -1] = symbolic.TASK_IDS[lift]
            assert symbolic.applicable(symbolic.apply_task(base, lift), tasks[i])
    tid = np.asarray([symbolic.TASK_IDS[t] for t in tasks], np.int32)
    phr = instructions.phrasing_index("train")[0][tid, 0]
    eps = runner(
        jax.random.PRNGKey(0),
        jnp.full(4, env.scene_id("D"), jnp.int32),
        jnp.tile(jnp.asarray(symbolic.encode_state(base)), (4, 1)),
        jnp.asarray(tid),
        jnp.asarray(phr),
        prefix,
    )
    return eps, lifts


def test_chained_episodes_start_with_the_block_held(chained_episodes):
    """The recorded episode (and the rule's start state) begins when the prefix lift succeeded: the
    lifted block hangs between the closed pads, more than 4 cm above the table; the task without a
    prefix starts at once."""
    eps, lifts = chained_episodes
    half = layouts.layout("D").block_half_sizes
    assert int(eps.start_step[3]) == 0 and bool(eps.success[3])
    for i, lift in enumerate(lifts[:3]):
        assert int(eps.start_step[i]) > 0, lift
        b = next(k for k, c in enumerate(("red", "blue", "pink")) if f"_{c}_" in lift)
        robot, scene = eps.robot_obs[i, 0], eps.scene_obs[i, 0]
        block = scene[6 + 6 * b : 9 + 6 * b]
        assert block[2] - (layouts.TABLE_TOP_Z + half[b, 2]) > 0.04, (lift, block)
        assert np.linalg.norm(block - robot[:3]) < 0.02, (lift, block, robot[:3])
        assert robot[6] < 2 * half[b, 1] + 0.015 and robot[14] < 0  # pads closed on it
    # valid frames are a prefix of each row, actions in range
    for i in range(4):
        n = int(eps.length[i])
        assert n >= 1 and eps.valid[i, : n + 1].all() and not eps.valid[i, n + 1 :].any()
    assert np.abs(eps.actions).max() <= 1.0


def test_chained_place_tasks_succeed(chained_episodes):
    """Their rules need the block held at the start (held_start), so a success also shows that the
    start state was taken at the held block."""
    eps, _ = chained_episodes
    assert int(eps.success[:3].sum()) >= 2, eps.success.tolist()


def test_setups_keep_to_the_chosen_tasks():
    chosen = ("open_drawer", "stack_block")
    mask = demos.task_mask(chosen)
    fn = jax.jit(demos.sample_setups, static_argnums=(1, 3))
    _, _, task, _, prefix = fn(jax.random.PRNGKey(4), 512, jnp.asarray([0, 1, 2]), True, mask)
    assert {symbolic.TASK_NAMES[t] for t in np.asarray(task)} == set(chosen)
    # stack_block needs its lift first
    stack = np.asarray(task) == symbolic.TASK_IDS["stack_block"]
    assert (np.asarray(prefix)[stack] >= 0).any(axis=-1).all()
    assert demos.task_mask(None) is None
    with pytest.raises(ValueError, match="unknown tasks"):
        demos.task_mask(("open_the_fridge",))
    with pytest.raises(ValueError, match="no setup admits"):
        demos.generate(
            demos.DemoConfig(scenes="A", episodes=2, chains=False, tasks=("stack_block",)),
            "/nonexistent",
            None,
            None,
        )
