"""The benchmark harness (bench/): summaries, minibatch choice, the job runner's gate, the SVG plot, and
two cheap benchmarks at 2 envs x 2 steps with the tiny model. The rollout and iteration benchmarks
compile MJX for about a minute on a CPU; they run with RFTF_BENCH_SLOW=1."""

import json
import os
import subprocess
import sys
import textwrap
import xml.dom.minidom
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
sys.path.insert(0, str(BENCH))

import benchlib  # noqa: E402
import pipeline  # noqa: E402
import plot  # noqa: E402


def _run_bench(script: str, argv: list[str], out: Path, timeout: int = 600) -> dict:
    """Run bench/<script> with argv in a fresh process (its own JAX start, as a user runs it); its
    exit status must be 0; returns the JSON it wrote to `out`."""
    done = subprocess.run([sys.executable, str(BENCH / script), *argv], capture_output=True, text=True,
                          timeout=timeout)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(out.read_text())


ROW_KEYS = {
    "what",
    "num_envs",
    "horizon",
    "lower_s",
    "compile_s",
    "first_call_s",
    "steady_s",
    "best_s",
    "env_steps",
    "env_steps_per_s",
    "compile_overhead_s",
    "memory_planned",
    "memory_stats",
    "compile_events",
}


def row(what, num_envs, rate, best_s, memory):
    return {"what": what, "num_envs": num_envs, "horizon": 10, "env_steps_per_s": rate, "best_s": best_s,
            "compile_s": 1.0, "memory_planned": memory}  # fmt: skip


def fake_rows():
    rows = []
    for what, rate in (("physics", 1000.0), ("env", 900.0), ("rollout", 850.0), ("value", 50000.0)):
        rows.append(row(what, 8, rate, 80 / rate, {"planned_peak_bytes": 2e9}))
    rows.append(row("iteration", 8, 700.0, 80 / 700, None))
    for b, rate in ((16, 1500.0), (32, 1800.0)):
        rows.append(row("physics", b, rate, 1.0, None))
    return rows


def test_summary_ratios_goal_and_curves():
    s = pipeline.summarize(fake_rows())
    g = s["by_size"]["8x10"]
    assert g["ratio_to_physics"] == {"env": 0.9, "rollout": 0.85, "value": 50.0, "iteration": 0.7}
    assert g["goal_iteration_vs_physics"] == {"target": 0.75, "ratio": 0.7, "met": False}
    split = g["iteration_split"]
    rest = split["rest_s (logp old/ref, PPO updates, rewards)"]
    assert rest == pytest.approx(80 / 700 - 80 / 850 - 80 / 50000, abs=1e-4)
    assert g["planned_peak_gb"] == {w: 2.0 for w in ("physics", "env", "rollout", "value")}
    assert s["curves"]["horizon_10"]["physics"] == [[8, 1000.0], [16, 1500.0], [32, 1800.0]]
    assert "goal_iteration_vs_physics" not in s["by_size"]["16x10"]


def test_minibatches_divide_the_steps():
    assert pipeline.minibatches_for(4096 * 100, 4, None) == 4
    assert pipeline.minibatches_for(6, 4, None) == 3  # largest divisor below the default
    assert pipeline.minibatches_for(32768 * 25, 4, 102400) == 8
    m = pipeline.minibatches_for(1000 * 360, 4, 50000)
    assert (1000 * 360) % m == 0 and 1000 * 360 / m <= 50000


def test_svg_plot_is_valid(tmp_path):
    rows = fake_rows()
    result = {"meta": {"device_kind": "test"}, "rows": rows, "summary": pipeline.summarize(rows)}
    out = tmp_path / "scaling.svg"
    plot.plot_svg(result, out)
    xml.dom.minidom.parse(str(out))
    assert out.read_text().count("<polyline") == 1  # physics has 3 sizes; the others one point each


def test_profile_attributes_time_to_named_scopes(tmp_path):
    """A traced call's ops are summed under the `jax.named_scope`s of their JAX path, by instruction name
    through the compiled HLO's metadata (on the CPU the host runs them)."""
    import jax
    import jax.numpy as jnp

    def f(x):
        with jax.named_scope("scope_a"):
            y = jnp.sin(x) @ x.T
        with jax.named_scope("scope_b"):
            y = jax.lax.fori_loop(0, 3, lambda i, a: jnp.tanh(a @ a), y)
        return y.sum()

    fn = jax.jit(jax.vmap(f))
    x = jnp.ones((4, 32, 32))
    names = benchlib.hlo_op_names(fn.lower(x).compile().as_text())
    assert any("vmap(scope_a)" in path for path in names.values())
    row = benchlib.time_program(fn, (x,), count=lambda out: 4, reps=1, profile_dir=str(tmp_path))
    summary = row["profile"]["summary"]
    scopes = {r["name"]: r["ms"] for r in summary["host_by_scope"]}
    assert scopes["scope_a"] > 0 and scopes["scope_b"] > 0
    # inclusive: the jit's own scope holds both, each op once (a loop's event is not added to its body's)
    assert scopes["scope_a"] + scopes["scope_b"] <= scopes["jit(f)"] + 1e-6
    assert benchlib._scope_name("vmap(vmap(env_ik))") == "env_ik"


def test_profile_names_gpu_kernels_inside_cuda_graphs(tmp_path):
    """On a GPU a kernel inside a CUDA graph has the graph as its hlo_op and the fusion's name, dots as
    underscores, as its event name; a custom call (cusolver) keeps its instruction as hlo_op."""
    import gzip

    hlo = textwrap.dedent(
        """
        %loop_add_fusion.12 = f32[8]{0} fusion(%p), kind=kLoop, metadata={op_name="jit(run)/vmap(env_ik)/add"}
        ROOT %cholesky.3 = f32[8,8]{1,0} custom-call(%q), metadata={op_name="jit(run)/env_physics/chol" a=3}
        """
    )
    names = benchlib.hlo_op_names(hlo)
    assert names["loop_add_fusion.12"] == names["loop_add_fusion_12"] == "jit(run)/vmap(env_ik)/add"
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}}]
    kernels = [
        ("loop_add_fusion_12", "command_buffer_4", 3.0),
        ("potrf_kernel", "cholesky.3", 5.0),
        ("input_reduce_fusion_9", "command_buffer_4", 2.0),  # not in the module: unmatched
    ]
    events = meta + [
        {"ph": "X", "pid": 1, "tid": 7, "ts": i, "dur": d, "name": n, "args": {"hlo_op": op}}
        for i, (n, op, d) in enumerate(kernels)
    ]
    with gzip.open(tmp_path / "perfetto_trace.json.gz", "wt") as f:
        json.dump({"traceEvents": events}, f)
    summary = benchlib.summarize_trace(str(tmp_path), op_names=names)
    scopes = {r["name"]: r["ms"] for r in summary["device_by_scope"]}
    assert scopes == {
        "jit(run)": 0.008,
        "env_ik": 0.003,
        "add": 0.003,
        "env_physics": 0.005,
        "chol": 0.005,
    }
    assert summary["device_unmatched_ms"] == 0.002


def test_trace_steps_splits_control_steps_substeps_and_solver_iterations(tmp_path):
    """A made-up timeline of 2 control steps of 2 substeps, the solver's loop checked 3 and 2 times."""
    import gzip

    import trace_steps

    def launch(op, dur, kernels=1):
        return [(op, dur / kernels, node) for node in range(kernels)]

    def substep(checks):
        out = launch("cb_start", 10.0, kernels=2)
        for _ in range(checks):
            out += launch("while.1", 1.0) + launch("cb_iter", 4.0, kernels=2)
        return out + launch("cb_end", 2.0)

    step = launch("cb_step", 3.0) + launch("lu.1", 1.0) + substep(3) + substep(2) + launch("cb_after", 5.0)
    events, t = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}}], 0.0
    for op, dur, node in step + step:
        args = {"hlo_op": op, **({"cuda_graph_node_id": str(node)} if op.startswith("cb") else {})}
        events.append({"ph": "X", "pid": 1, "tid": 1, "ts": t, "dur": dur, "name": op, "args": args})
        t += dur + 0.5  # a gap after every kernel
    path = tmp_path / "perfetto_trace.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)
    segs = trace_steps.segments(trace_steps.load_gpu_events(str(path)))
    assert [s["op"] for s in segs[:4]] == ["cb_step", "lu.1", "cb_start", "while.1"]
    assert segs[2]["kernels"] == 2  # one graph launch of two kernels
    out = trace_steps.split(segs, "cb_step", "cb_start", "cb_end", "while.1")
    assert (out["control_steps"], out["substeps"]) == (2, 4)
    assert out["solver_iterations"]["histogram"] == {"1": 2, "2": 2}
    shares = out["share_of_span"]
    assert abs(shares["before_physics"] + shares["physics"] + shares["after_physics"] - 1.0) < 1e-3
    assert shares["physics"] > 0.8 and out["kernels_per_control_step"]["after"] == 1
    with pytest.raises(SystemExit, match="no launch"):
        trace_steps.split(segs, "cb_missing", "cb_start", "cb_end", "while.1")


def test_solver_iters_counts_each_drive(tmp_path):
    import solver_iters

    out = tmp_path / "s.json"
    solver_iters.main(["--batch", "2", "--control-steps", "2", "--impl", "warp", "--out", str(out)])
    r = json.loads(out.read_text())
    cap = r["settings"]["iterations"]
    for drive in ("hold_first", "hold_next", "random"):
        st = r[drive]
        assert 1.0 <= st["mean_per_env"] <= st["mean_of_batch_max"] <= st["max"] <= cap


def test_solver_accuracy_reads_variants_copies_models_and_measures_errors():
    import mujoco
    import numpy as np
    import solver_accuracy as sa

    assert sa.parse_variant("6:4:") == (6, 4, None) and sa.parse_variant("::0") == (None, None, 0.0)
    with pytest.raises(ValueError, match="IT:LS:TOL"):
        sa.parse_variant("6:4")
    m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
    v = sa.with_options(m, (3, None, 0.0))
    assert (v.opt.iterations, v.opt.ls_iterations, v.opt.tolerance) == (3, m.opt.ls_iterations, 0.0)
    assert m.opt.iterations == 100 and m.opt.tolerance == 1e-8  # the original is left as it was
    ref = np.array([[1.0, 0.0], [0.0, 2.0]])
    assert sa.errors(ref, ref, 0.01)["rel_err_max"] == 0.0
    e = sa.errors(ref + np.array([[0.0, 0.1], [0.0, 0.0]]), ref, 0.01)
    assert e["rel_err_max"] == pytest.approx(0.1) and e["rel_err_median"] == pytest.approx(0.05)
    assert e["max_dqvel_per_substep"] == pytest.approx(0.001)


@pytest.mark.skipif(os.environ.get("RFTF_BENCH_SLOW") != "1", reason="compiles MJX's forward (~1 min each)")
def test_solver_accuracy_compares_the_same_states(tmp_path):
    import solver_accuracy as sa

    out = tmp_path / "a.json"
    sa.main(["--batch", "2", "--control-steps", "1", "--reps", "1", "--variants", "1:1:", "--out", str(out)])
    r = json.loads(out.read_text())
    # a one-step solve of these states is within float32 rounding of the converged one (session 37);
    # a mismatch of states or envs between the two would be off by far more
    assert r["rows"]["1:1:"]["rel_err_max"] < 1e-5 and r["rows"]["1:1:"]["forward_best_s"] > 0
    assert 0 < r["rows"]["native (float64, the XML's options)"]["rel_err_max"] < 0.05
    assert r["settings"]["warm_start"] and r["settings"]["contacts_per_state_mean"] > 0


def test_runner_gates_orders_and_skips(tmp_path):
    """Jobs compile together, then run one at a time in order; after the deadline they are skipped."""
    script = tmp_path / "job.py"
    script.write_text(
        textwrap.dedent(
            f"""
            import json, os, sys, time
            sys.path.insert(0, {str(BENCH)!r})
            import benchlib
            print("to the log, not the protocol")
            benchlib.gate()
            with open(sys.argv[1], "w") as f:
                json.dump({{"t": time.time(), "gated": os.environ.get("BENCH_GATE")}}, f)
            time.sleep(float(sys.argv[2]))
            """
        )
    )
    outs = [str(tmp_path / f"j{i}.json") for i in range(3)]
    jobs = [benchlib.Job(f"j{i}", [str(script), out, "0.3"], out) for i, out in enumerate(outs)]
    st = benchlib.run_jobs(jobs, log_dir=str(tmp_path / "logs"), parallel=True)
    assert [s["state"] for s in st] == ["ok"] * 3
    times = [json.loads(Path(j.out).read_text())["t"] for j in jobs]
    assert times == sorted(times) and times[2] - times[0] >= 0.5  # one after another
    assert "to the log" in (tmp_path / "logs" / "j0.log").read_text()
    late = benchlib.run_jobs(jobs[:1], log_dir=str(tmp_path / "logs2"), parallel=True, deadline_s=-1.0)
    assert late[0]["state"] == "skipped"
    assert not (tmp_path / "logs2" / "j0.log").exists()  # not even started to compile


@pytest.fixture(scope="module")
def ctx():
    return pipeline.make_ctx("ABCD", tiny=True)


@pytest.mark.parametrize("what", ["physics", "value"])
def test_cheap_benchmarks_give_full_rows(ctx, what):
    row = pipeline.bench_one(ctx, what, 2, 2, {"reps": 1, "max_timed_s": 5.0})
    assert ROW_KEYS <= set(row) and row["finite"]
    assert row["env_steps"] == 4 and row["env_steps_per_s"] > 0
    assert row["memory_planned"]["planned_peak_bytes"] > 0
    assert row["compile_events"]["backend_compiles"] >= 1


@pytest.mark.skipif(os.environ.get("RFTF_BENCH_SLOW") != "1", reason="compiles MJX rollouts (~1 min)")
@pytest.mark.parametrize("what", ["env", "rollout", "iteration"])
def test_rollout_and_iteration_benchmarks(ctx, what):
    row = pipeline.bench_one(ctx, what, 2, 2, {"reps": 1, "max_timed_s": 5.0})
    assert ROW_KEYS <= set(row) and row["finite"]
    assert 1 <= row["env_steps"] <= 4


def test_finetune_budget_runs_its_ahead_of_time_iteration(tmp_path):
    """bench/finetune_budget.py end to end at 2 envs x 3 steps: the ahead-of-time compiled iteration is
    called as the jitted one is (this broke on the GPU once, when the scene set became an argument)."""
    out = tmp_path / "budget.json"
    argv = ["--tiny", "--episodes", "2", "--num-envs", "2", "--horizon", "3", "--out", str(out)]
    result = _run_bench("finetune_budget.py", argv, out)
    assert result["env_steps"] >= 2 and result["end_to_end_s"] > 0
    assert list(result["setup_phases"]) == ["env", "params", "iteration", "state"]
    assert result["setup_phases"]["params"]["backend_compiles"] >= 1  # the init, compiled in the process


def test_eval_chains_precompiles_the_evaluator_it_runs(tmp_path):
    """bench/eval_chains.py at 2 chains x 4 steps with the tiny network: the ahead-of-time compiled
    start and chunk take the arguments the evaluator's run gives them (this broke on the GPU once,
    when the start program began taking per-chain keys, lengths and phrasings). Both chains fail
    their first subtask at the limit, after the settling steps, inside the second chunk, which
    stops there."""
    from rftf_jax.rollout import SETTLE_STEPS

    out = tmp_path / "eval.json"
    argv = ["--tiny", "--num-sequences", "2", "--max-steps", "4", "--out", str(out)]
    result = _run_bench("eval_chains.py", argv, out)
    assert result["compile"]["precompiled"] is True
    assert result["results"]["avg_len"] == 0.0
    assert result["steps_run"] == SETTLE_STEPS + 4
    assert list(result["setup_phases"]) == ["env", "params", "evaluator", "chains"]


def test_eager_compile_counts_each_ways_programs(tmp_path):
    """bench/eager_compile.py: device_put of new shapes compiles nothing, an eager cast one program
    a shape; the JSON has a row per way."""
    out = tmp_path / "eager.json"
    argv = ["--shapes", "3", "--out", str(out)]
    rows = {r["way"]: r for r in _run_bench("eager_compile.py", argv, out, timeout=300)["rows"]}
    assert rows["jax.device_put"]["backend_compiles"] == 0
    assert rows["device_put + astype(bfloat16)"]["backend_compiles"] == 3
    assert all(r["shapes"] == 3 and r["ms_each"] >= 0 for r in rows.values())


def test_ppo_minibatch_times_both_gradients_and_checks_they_agree(tmp_path):
    """bench/ppo_minibatch.py at the tiny model: a row per program, and the action group's gradient
    on the fixed context is the full gradient's action part."""
    out = tmp_path / "mb.json"
    argv = ["--tiny", "--batch", "8", "--reps", "1", "--out", str(out)]
    result = _run_bench("ppo_minibatch.py", argv, out, timeout=300)
    assert [r["program"] for r in result["rows"]] == ["full", "action", "context"]
    assert all(r["batch"] == 8 and r["best_s"] > 0 for r in result["rows"])
    assert result["max_abs_grad_diff"] < 1e-4


def test_expert_chains_reports_every_failure(tmp_path):
    """bench/expert_chains.py at 2 chains x 3 steps a subtask: nothing can succeed that fast, so each
    chain fails its first subtask, and each failure is reported with the state it failed in."""
    out = tmp_path / "chains.json"
    argv = ["--num-sequences", "2", "--max-steps", "3", "--out", str(out)]
    result = _run_bench("expert_chains.py", argv, out)
    assert result["avg_len"] == 0.0
    assert [r["index"] for r in result["failures"]] == [0, 0]
    assert {r["prev"] for r in result["failures"]} == {"(reset)"}
    assert sum(p["attempts"] for p in result["pairs"]) == 2 and sum(p["wins"] for p in result["pairs"]) == 0
    assert all(len(r["tcp"]) == 3 and not r["diverged"] for r in result["failures"])


def test_value_sweep_trains_each_learning_rate(tmp_path):
    """bench/value_sweep.py at the tiny preset, two learning rates, one epoch of 3 steps each: one row of
    per-epoch validation accuracy per rate, each from its own checkpoint directory."""
    import value_sweep
    from test_value_train import synthetic_dataset

    ds = synthetic_dataset(tmp_path / "demos", episodes=12)
    out = tmp_path / "sweep.json"
    argv = ["--data", str(ds), "--lrs", "1e-4,1e-3", "--epochs", "1", "--steps-per-epoch", "3",
            "--preset", "tiny", "--work-dir", str(tmp_path / "work"), "--out", str(out)]  # fmt: skip
    assert value_sweep.main(argv) == 0
    result = json.loads(out.read_text())
    assert set(result["lrs"]) == {"0.0001", "0.001"}
    for r in result["lrs"].values():
        assert len(r["val_ordering_accuracy"]) == 1 and 0.0 <= r["val_ordering_accuracy"][0] <= 1.0
        assert r["val_episodes"] >= 1
    assert sorted(p.name for p in (tmp_path / "work").iterdir() if p.is_dir()) == ["lr0.0001", "lr0.001"]
    with pytest.raises(SystemExit):
        value_sweep.main(["--data", str(ds), "--lrs", "fast"])


def test_chained_task_prefixes_admit_their_task():
    """bench/expert_chained_tasks.py's prefixes: the shortest, and each one, applied symbolically to
    its CALVIN initial state, leaves a state in which the task applies (which none of those states is)."""
    import expert_chained_tasks as ect

    from rftf_jax.tasks import symbolic

    states = symbolic.initial_states()
    for task, n in (("lift_red_block_drawer", 1), ("place_in_slider", 1), ("unstack_block", 2)):
        found = ect.prefixes(task)
        assert found and all(len(pre) == n for _, pre in found)
        assert not any(symbolic.applicable(s, task) for s in states)
        for i, pre in found:
            s = states[i]
            for t in pre:
                s = symbolic.apply_task(s, t)
            assert symbolic.applicable(s, task)
    assert {pre for _, pre in ect.prefixes("lift_red_block_drawer")} == {("push_into_drawer",)}
    assert all(pre[1] == "stack_block" for _, pre in ect.prefixes("unstack_block"))


def test_chained_samples_repeat_for_the_same_arguments():
    """bench/expert_chained_tasks.py's chains are a function of (tasks, scenes, episodes, seed), which
    bench/expert_trace.py relies on to follow the benchmark's chains; each one's tasks are its prefix,
    then its task, then the task repeated to the chain's length."""
    import expert_chained_tasks as ect
    import numpy as np

    from rftf_jax.tasks import symbolic

    args = (["stack_block", "place_in_drawer"], "CD", 3, 7)
    rows, scene_ids, codes, tasks, lengths = ect.sample_chains(*args)
    rows2, *arrays2 = ect.sample_chains(*args)
    for a, b in zip((scene_ids, codes, tasks, lengths), arrays2, strict=True):
        np.testing.assert_array_equal(a, b)
    assert [(s, t, p) for s, t, p, _ in rows] == [(s, t, p) for s, t, p, _ in rows2]
    np.testing.assert_array_equal(scene_ids, ["ABCD".index(s) for s, *_ in rows])
    np.testing.assert_array_equal(codes, np.stack([c for *_, c in rows]))
    assert [r[:2] for r in rows] == [(s, t) for t in args[0] for s in "CD" for _ in range(3)]
    for (_, task, pre, _), seq, n in zip(rows, tasks, lengths, strict=True):
        assert n == len(pre) + 1
        assert [symbolic.TASK_NAMES[i] for i in seq[:n]] == [*pre, task]
        assert (seq[n:] == symbolic.TASK_IDS[task]).all()


def test_expert_table_merges_later_files_over_earlier_ones(tmp_path, capsys):
    """bench/expert_table.py: a later file's cell replaces an earlier one's, others are kept, prefix
    tasks count attempts, a cell under the goal is bold, and a file of another benchmark is refused."""
    import expert_table

    def write(name, benchmark, per_scene):
        path = tmp_path / name
        path.write_text(json.dumps({"benchmark": benchmark, "per_scene": per_scene}))
        return str(path)

    cell = {"successes": 40, "episodes": 50}
    full = {**cell, "successes": 50}
    old = write("old.json", "expert_tasks", {"A": {"open_drawer": cell, "close_drawer": full}})
    new = write("new.json", "expert_tasks", {"A": {"open_drawer": {"successes": 49, "episodes": 50}}})
    chained = write("chained.json", "expert_chained_tasks",
                    {"B": {"stack_block": {"successes": 40, "attempts": 48, "chains": 50}}})  # fmt: skip
    cells = expert_table.merge([old, new, chained])
    assert cells["A"]["open_drawer"] == {"successes": 49, "n": 50, "source": "new.json"}
    assert cells["A"]["close_drawer"]["source"] == "old.json"
    assert cells["B"]["stack_block"]["n"] == 48
    out = tmp_path / "merged.json"
    assert expert_table.main([old, new, chained, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| open_drawer | 49/50 | - | - | - |" in printed
    assert "| stack_block | - | **40/48** | - | - |" in printed
    summary = json.loads(out.read_text())["summary"]
    assert (summary["cells"], summary["successes"], summary["n"]) == (3, 139, 148)
    assert summary["below"] == [["stack_block", "B", "40/48"]]
    with pytest.raises(SystemExit, match="not an expert_tasks"):
        expert_table.merge([write("other.json", "physics", {})])


@pytest.mark.parametrize(
    "script, argv, message",
    [
        ("task_eval", ["--checkpoint", "/nonexistent/bc"], "no config.json"),
        ("task_eval", ["--checkpoint", "/nonexistent/bc", "--env", "E"], "scene"),
        ("rftf_check", ["--stage", "report", "--tasks", "open_the_fridge"], "unknown tasks"),
    ],
)
def test_small_checks_refuse_bad_input_before_any_work(script, argv, message, capsys):
    """The closed-loop benches stop at a bad checkpoint, scene or task name with the reason (argparse's
    exit status 2), before building an environment."""
    module = __import__(script)
    with pytest.raises(SystemExit) as exit_info:
        module.main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_ppo_sweep_starts_a_step_only_when_one_as_long_as_the_longest_fits():
    import ppo_sweep

    assert ppo_sweep.step_fits(1e9, 1e9, None)
    assert ppo_sweep.step_fits(300.0, 150.0, 450.0) and not ppo_sweep.step_fits(300.5, 150.0, 450.0)
    assert ppo_sweep.step_fits(449.0, 0.0, 450.0) and not ppo_sweep.step_fits(451.0, 0.0, 450.0)


def test_bc_chunk_times_each_chunk_size(tmp_path):
    """bench/bc_chunk.py on a tiny dataset: a row per chunk size, the same run whatever the chunk;
    bad sizes refused. (Its rates are GPU figures: at these sizes they are noise.)"""
    import bc_chunk
    from test_bc import synthetic

    d = synthetic(tmp_path / "d")
    out = tmp_path / "c.json"
    argv = ["--data", str(d), "--preset", "tiny", "--steps", "6", "--warmup", "2", "--out", str(out)]
    assert bc_chunk.main([*argv, "--chunks", "1", "2"]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["chunk"] for r in rows] == [1, 2] and all("steady_steps_per_s" in r for r in rows)
    assert rows[0]["final_nll"] == pytest.approx(rows[1]["final_nll"], rel=1e-4)
    with pytest.raises(SystemExit):
        bc_chunk.main([*argv, "--chunks", "0"])


def test_policy_shift_is_zero_against_itself_and_sees_another_run(tmp_path, capsys):
    """bench/policy_shift.py: a checkpoint scored against itself shifts by exactly nothing; a policy
    trained further differs in its outputs and (BC trains every group) in the groups fine-tuning
    freezes; a policy of another model size is refused."""
    import dataclasses

    import jax
    import policy_shift
    from test_bc import synthetic

    from rftf_jax import bc, models

    tiny = models.ModelConfig.tiny()
    d = synthetic(tmp_path / "d")
    for name, steps, model in (("a", 2, tiny), ("b", 4, tiny), ("w", 2, dataclasses.replace(tiny, width=16))):
        cfg = bc.BCConfig(batch=8, steps=steps, save_every=steps, model=model)
        bc.train_bc(cfg, d, tmp_path / name, progress=False)
    out = tmp_path / "shift.json"
    argv = ["--base", str(tmp_path / "a"), "--data", str(d), "--frames", "16", "--out", str(out)]
    assert policy_shift.main([*argv, "--tuned", str(tmp_path / "a"), str(tmp_path / "b")]) == 0
    rows = json.loads(out.read_text())["tuned"]
    same, other = rows[str(tmp_path / "a")], rows[str(tmp_path / "b")]
    assert same["mean_abs_dmean"] == same["mean_abs_dgripper_prob"] == same["frozen_max_abs_change"] == 0.0
    assert same["demo_logp_tuned"] == same["demo_logp_base"]
    assert same["mean_log_std_tuned"] == same["mean_log_std_base"]
    assert other["mean_abs_dmean"] > 0 and other["frozen_max_abs_change"] > 0
    assert all(v > 0 for v in jax.tree.leaves(other["action_param_rel_change"]))
    with pytest.raises(SystemExit) as exit_info:
        policy_shift.main([*argv, "--tuned", str(tmp_path / "w")])
    assert exit_info.value.code == 2 and "another model config" in capsys.readouterr().err


def test_sweep_seeds_pairs_runs_within_each_training_seed(tmp_path, capsys):
    import sweep_seeds

    def r(run, success, episodes=4, **kw):
        return {"run": run, "episodes": episodes, "eval": {"greedy": {"success": success}}, **kw}

    # two sweeps on the same setups: the first's seed-0 rows predate `train_seed`
    (tmp_path / "a.jsonl").write_text("\n".join(json.dumps(x) for x in [
        r("base", [0, 0, 1, 1], episodes=0),
        r("dense", [1, 0, 1, 1]),
        r("sparse", [0, 0, 1, 1]),
        r("dense", [0, 0, 0, 0], episodes=2),  # another evaluation point: left out
    ]))  # fmt: skip
    (tmp_path / "b.jsonl").write_text("\n".join(json.dumps(x) for x in [
        r("base", [0, 1, 1, 1], episodes=0),
        r("dense-seed1", [1, 1, 1, 1], train_seed=1),
        r("sparse-seed1", [0, 1, 1, 1], train_seed=1),
        r("dense-seed2", [1, 1, 1, 1], train_seed=2),  # no sparse of seed 2: not a pair
    ]))  # fmt: skip
    out = tmp_path / "rep.json"
    argv = [
        str(tmp_path / "a.jsonl"),
        str(tmp_path / "b.jsonl"),
        "--episodes",
        "4",
        "--pair",
        "dense",
        "sparse",
    ]
    assert sweep_seeds.main([*argv, "--out", str(out)]) == 0
    g = json.loads(out.read_text())["modes"]["greedy"]
    assert g["base_rows"] == [50.0, 75.0] and g["base"] == 62.5  # the bases averaged per episode
    assert [p["seed"] for p in g["per_seed"]] == [0, 1]
    s0, s1 = g["per_seed"]
    # seed 0: dense - sparse = [1, 0, 0, 0] per episode: mean 25, std 0.5, se 0.5 / 2 = 0.25
    assert s0["difference"][0] == pytest.approx(25.0) and s0["difference"][1] == pytest.approx(25.0)
    assert s1["dense - base"][0] == pytest.approx(100 * (1 - 0.625))
    o = g["over_seeds"]["difference"]
    assert o["mean"] == pytest.approx(25.0) and o["std"] == pytest.approx(0.0) and o["n"] == 2
    d = g["by_run"]["dense"]  # dense alone: seed 2 has no sparse row but counts here
    assert d["seeds"] == [0, 1, 2] and d["success"] == [75.0, 100.0, 100.0]
    # minus the pooled base [0, 0.5, 1, 1]: 12.5, 37.5, 37.5 points
    assert d["over_seeds"]["mean"] == pytest.approx((12.5 + 37.5 + 37.5) / 3) and d["over_seeds"]["n"] == 3
    assert g["by_run"]["sparse"]["seeds"] == [0, 1]
    printed = capsys.readouterr().out
    assert "| 1 | 100.0 | 75.0 |" in printed and "dense alone, seeds [0, 1, 2]" in printed
    with pytest.raises(SystemExit):  # no seed with both runs there
        sweep_seeds.main([*argv[:2], "--episodes", "2", "--pair", "dense", "sparse"])
    with pytest.raises(SystemExit):  # the same seed's run twice
        sweep_seeds.main([str(tmp_path / "a.jsonl"), *argv])
    assert "two rows of 'dense', seed 0" in capsys.readouterr().err


def test_protocol_seeds_pools_the_paired_differences_over_finetuning_seeds(tmp_path, capsys):
    import protocol_seeds

    from rftf_jax import pipeline

    def run(name, finetune_seed, chains, tasks, base_hash="b", curves=None):
        """A finished run: chains and tasks map each policy to its per-item lists (1 evaluation seed);
        its summary's paired differences as the pipeline computes them from those lists; curves maps
        a fine-tuning run to its training success per iteration (250 episodes each)."""
        root = tmp_path / name
        (root / "stages").mkdir(parents=True)
        preset = {"seed": 0, "finetune_seed": finetune_seed, "eval_seeds": [0]}
        (root / "preset.json").write_text(json.dumps(preset))
        paired = {"avg_len": pipeline._paired(chains), "single_task_D": pipeline._paired(tasks)}
        finetune = {"curves": {
            f"ppo-{name}": [{"episodes": 250 * (i + 1), "success_rate": x} for i, x in enumerate(success)]
            for name, success in (curves or {}).items()
        }}  # fmt: skip
        summary = {"finetune_seed": finetune_seed, "paired": paired, "finetune": finetune}
        (root / "summary.json").write_text(json.dumps(summary))

        def stamp(step, result, h):
            (root / "stages" / f"{step}.json").write_text(json.dumps({"hash": h, "result": result}))

        # the stamps every pooled run must share: its base and the base's evaluations (the setups)
        for step in ("bc", "value"):
            stamp(step, {}, base_hash)
        stamp("eval-base", {"chain_lengths": chains["base"]}, "e")
        stamp("tasks-bc-all-D", {"success": tasks["base"]}, "t")
        return str(root)

    policies = ["base", "ppo-ABC-dense", "ppo-ABC-sparse", "ppo-D-dense", "ppo-D-sparse"]
    base = [1, 0, 2]
    # seed 0 (finetune_seed None: the run's seed): D dense - sparse per chain [1, 1, 0], mean 2/3
    c0 = dict(zip(policies, [base, [1, 1, 2], [1, 0, 2], [2, 1, 2], [1, 0, 2]], strict=True))
    # seed 1: D dense - sparse per chain [0, -1, 0], mean -1/3
    c1 = dict(zip(policies, [base, [1, 0, 2], [1, 0, 2], [1, 0, 2], [1, 1, 2]], strict=True))
    t = {p: [0, 1] for p in policies}
    # training success per iteration, 250 episodes apart; ABC-dense only in seed 0 (not pooled)
    k0 = {"D-dense": [0.5, 0.7], "D-sparse": [0.4, 0.7], "ABC-dense": [0.1, 0.2]}
    k1 = {"D-dense": [0.6, 0.5], "D-sparse": [0.6, 0.8]}
    runs = [run("s0", None, c0, t, curves=k0), run("s1", 1, c1, t, curves=k1)]
    out, fig = tmp_path / "pooled.json", tmp_path / "curves.png"
    assert protocol_seeds.main([*runs, "--out", str(out), "--figure", str(fig)]) == 0
    res = json.loads(out.read_text())
    assert fig.stat().st_size > 0
    curves = res["curves"]
    assert sorted(curves) == ["ppo-D-dense", "ppo-D-dense - ppo-D-sparse", "ppo-D-sparse"]
    dense = curves["ppo-D-dense"]
    assert dense["episodes"] == [250, 500] and dense["seeds"] == 2
    assert dense["mean"] == pytest.approx([0.55, 0.6])
    # two seeds a and b: std (ddof 1) |a - b| / sqrt(2), se that / sqrt(2) = |a - b| / 2
    assert dense["se"] == pytest.approx([0.05, 0.1])
    # paired per seed: [0.1, 0.0] and [0.0, -0.3]
    diff = curves["ppo-D-dense - ppo-D-sparse"]
    assert diff["mean"] == pytest.approx([0.05, -0.15]) and diff["se"] == pytest.approx([0.05, 0.15])
    assert [r["finetune_seed"] for r in res["runs"]] == [0, 1]
    d = res["avg_len"]["ppo-D-dense - ppo-D-sparse"]
    assert d["per_seed"]["0"]["mean"] == pytest.approx(2 / 3)
    assert d["per_seed"]["1"]["mean"] == pytest.approx(-1 / 3)
    # over the seeds: mean 1/6, std (ddof 1) of a spread of 1 is 1 / sqrt(2), se that / sqrt(2)
    assert d["mean"] == pytest.approx(1 / 6) and d["std"] == pytest.approx(2**-0.5)
    assert d["se"] == pytest.approx(0.5) and d["positive"] == 1 and d["seeds"] == 2
    # each seed's paired se: std of [1, 1, 0] and of [0, -1, 0] (ddof 1) over sqrt(3 chains), 1/3;
    # the mean of the two from the evaluations alone: sqrt(2 / 9) / 2
    assert d["eval_se"] == pytest.approx((2 / 9) ** 0.5 / 2)
    assert res["single_task_D"]["ppo-D-dense - base"]["mean"] == 0.0
    row = "| ppo-D-dense - ppo-D-sparse | avg_len | 0: +0.667, 1: -0.333 | +0.167 +- 0.500 | 0.236 | 1 of 2 |"
    assert row in capsys.readouterr().out
    alone = protocol_seeds.pool([protocol_seeds.load_run(runs[0])])  # one seed: no spread
    assert alone["avg_len"]["ppo-D-dense - ppo-D-sparse"]["se"] is None
    alone = protocol_seeds.pool_curves([protocol_seeds.load_run(runs[0])])
    assert alone["ppo-ABC-dense"]["se"] is None and alone["ppo-ABC-dense"]["mean"] == [0.1, 0.2]
    cut = run("s3", 3, c1, t, curves={"D-dense": [0.6], "D-sparse": [0.6, 0.8]})
    # another episode grid is not pooled point by point, nor its difference
    pooled = protocol_seeds.pool_curves([protocol_seeds.load_run(r) for r in (runs[0], cut)])
    assert list(pooled) == ["ppo-D-sparse"] and pooled["ppo-D-sparse"]["se"] == pytest.approx([0.1, 0.05])
    other_base = run("s2", 2, c1, t, base_hash="other")
    with pytest.raises(SystemExit):
        protocol_seeds.main([runs[0], other_base])
    assert "differ in their bc stamp" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the same fine-tuning seed twice
        protocol_seeds.main([runs[1], runs[1]])
    assert "comes twice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        protocol_seeds.main([str(tmp_path / "nothing")])
    assert "not a protocol run" in capsys.readouterr().err
    (tmp_path / "s1" / "summary.json").unlink()
    with pytest.raises(SystemExit):
        protocol_seeds.main(runs)
    assert "has no summary.json" in capsys.readouterr().err


def test_random_policy_writes_a_loadable_checkpoint(tmp_path):
    """bench/random_policy.py: a BC checkpoint of the initialised parameters, which bc.load_policy
    reads back as they were (benchmarks then start from a checkpoint as eval.py does); a second
    write into the same folder is refused."""
    import jax
    import numpy as np
    import random_policy

    from rftf_jax import bc, models

    out = str(tmp_path / "rp")
    random_policy.main(["--out", out, "--tiny", "--seed", "3"])
    params, mcfg = bc.load_policy(out)
    assert mcfg == models.ModelConfig.tiny()
    expect = models.init_policy(jax.random.PRNGKey(3), mcfg)
    jax.tree.map(np.testing.assert_array_equal, params, expect)
    with pytest.raises(SystemExit, match="already holds"):
        random_policy.main(["--out", out, "--tiny"])
