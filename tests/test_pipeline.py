"""The protocol driver: steps run once per config, reruns skip, changed configs stop loudly."""

import dataclasses
import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from rftf_jax import evaluate, pipeline, value_train
from rftf_jax.tasks import instructions, symbolic


def test_a_step_runs_once_and_a_rerun_skips_it(tmp_path):
    calls = []

    def work():
        calls.append(1)
        return {"value": np.float32(2.5)}

    r = pipeline.Runner(tmp_path, progress=False)
    assert r.step("a", {"n": 1}, work) == {"value": 2.5}
    r.step("b", {"m": 2}, lambda: calls.append(2) or {"ok": True}, deps=("a",))
    stamp = json.loads((tmp_path / "stages" / "a.json").read_text())
    assert stamp["result"] == {"value": 2.5} and stamp["config"] == {"n": 1}

    again = pipeline.Runner(tmp_path, progress=False)
    assert again.step("a", {"n": 1}, work) == {"value": 2.5}
    assert again.step("b", {"m": 2}, lambda: pytest.fail("b ran twice"), deps=("a",)) == {"ok": True}
    assert calls == [1, 2] and again.skipped == ["a", "b"]


def test_a_changed_config_or_input_stops_with_the_stamp_named(tmp_path):
    r = pipeline.Runner(tmp_path, progress=False)
    r.step("a", {"n": 1}, lambda: 1)
    r.step("b", {}, lambda: 2, deps=("a",))
    with pytest.raises(pipeline.StageConfigError, match="a.json"):
        pipeline.Runner(tmp_path, progress=False).step("a", {"n": 2}, lambda: 1)
    # same own config, but its input was made differently: must not be reused either
    other = tmp_path / "other"
    r2 = pipeline.Runner(other, progress=False)
    r2.step("a", {"n": 1}, lambda: 1)
    r2.step("b", {}, lambda: 2, deps=("a",))
    (other / "stages" / "a.json").unlink()
    r3 = pipeline.Runner(other, progress=False)
    r3.step("a", {"n": 3}, lambda: 1)
    with pytest.raises(pipeline.StageConfigError, match="b.json"):
        r3.step("b", {}, lambda: 2, deps=("a",))


class _Exited:
    """A stand-in for a worker's Popen that has exited with `code`."""

    def __init__(self, code):
        self.code = code

    def poll(self):
        return self.code


def test_two_workers_share_steps_through_their_stamps(tmp_path):
    owner = {"a": 0, "b": 1, "c": 0}.__getitem__
    ran = []

    def walk(worker, out):
        r = pipeline.Runner(tmp_path, progress=False, worker=worker, owner=owner)
        out["a"] = r.step("a", {"n": 1}, lambda: ran.append("a") or {"a": 1})
        out["b"] = r.step("b", {"n": 2}, lambda: ran.append("b") or {"b": 2}, deps=("a",))
        out["c"] = r.step(
            "c", {"n": 3}, lambda: ran.append("c") or {"c": r.results["b"]["b"] + 1}, deps=("b",)
        )
        r.collect()
        out["runner"] = r

    w1 = {}
    thread = threading.Thread(target=walk, args=(1, w1))
    thread.start()
    w0 = {}
    walk(0, w0)
    thread.join(timeout=30)
    assert sorted(ran) == ["a", "b", "c"]  # each step ran once, in its own worker
    assert w0["b"] is None and w0["c"] == {"c": 3}  # b came from worker 1's stamp
    assert w1["a"] is None and w1["b"] == {"b": 2}
    r0, r1 = w0["runner"], w1["runner"]
    assert r0.results == r1.results and r0.hashes == r1.hashes
    assert r0.spans == r1.spans and set(r0.spans) == {"a", "b", "c"}  # b's from worker 1's stamp


def test_busy_seconds_counts_overlapping_steps_once_and_leaves_out_gaps():
    assert pipeline.busy_seconds([(5, 12), (0, 10), (20, 25), (21, 22)]) == 17
    assert pipeline.busy_seconds([]) == 0
    spans = {"a": (100.0, 110.0), "b": (105.0, 130.0)}
    got = pipeline._busy_span(spans, {"a": 10.0, "b": 25.0})
    assert got == {"wall_s_busy": 30.0, "wall_s_span": 30.0}
    assert pipeline._busy_span(spans, {"a": 10.0, "old": 3.0}) == {}  # a stamp without its times


def test_a_worker_that_stops_is_reported_and_a_stale_stamp_is_not_taken(tmp_path):
    owner = {"a": 0, "b": 1}.__getitem__
    # a stamp of b from another config: worker 0 must not read it as this run's b
    pipeline.Runner(tmp_path, progress=False).step("b", {"n": "old"}, lambda: 0)
    r = pipeline.Runner(tmp_path, progress=False, owner=owner, peers={1: _Exited(3)})
    r.step("a", {"n": 1}, lambda: 1)
    assert r.step("b", {"n": 2}, lambda: pytest.fail("worker 0 ran b"), deps=("a",)) is None
    (tmp_path / "worker1.log").write_text("[b] running\nStageConfigError: stages/x.json was made with ...\n")
    with pytest.raises(pipeline.WorkerError, match=r"worker 1 stopped \(exit code 3\).*worker1.log: Stage"):
        r.collect()


def test_a_field_added_later_keeps_old_stamps_valid_at_its_default():
    """`BCConfig.layout_mix` and `ema_decay` (and `FinetuneConfig.kl_estimator`) came after runs were
    stamped: at their defaults the step's hash is the one it had without them; set, the config (so
    the hash) differs."""
    from rftf_jax import bc

    cfg = pipeline.get_preset("tiny").bc
    added = ("layout_mix", "ema_decay")
    old = {k: v for k, v in pipeline._jsonable(dataclasses.asdict(cfg)).items() if k not in added}
    assert pipeline._jsonable(cfg) == old
    assert pipeline._digest(cfg) == pipeline._digest(old)
    for field, value in zip(added, (0.5, 0.999), strict=True):
        changed = dataclasses.replace(cfg, **{field: value})
        assert pipeline._jsonable(changed)[field] == value
        assert pipeline._digest(changed) != pipeline._digest(cfg)
    assert isinstance(cfg, bc.BCConfig)
    # the same for FinetuneConfig.kl_estimator (session 30): the ppo steps' stamps stay valid
    ppo_cfg = pipeline.get_preset("paper").ppo
    assert "kl_estimator" not in pipeline._jsonable(ppo_cfg)
    assert pipeline._jsonable(dataclasses.replace(ppo_cfg, kl_estimator="k2"))["kl_estimator"] == "k2"


def test_step_owners(tmp_path):
    names = pipeline.step_names(pipeline.get_preset("tiny"))
    assert {pipeline.step_owner(n, 1) for n in names} == {0}
    two = {n: pipeline.step_owner(n, 2) for n in names}
    assert two["demos-ABC"] == two["bc"] == two["value"] == 0 and two["demos-D"] == 1
    assert two["ppo-ABC-sparse"] == two["eval-ppo-ABC-sparse"] == two["eval-base"] == 1
    assert two["ppo-D-dense"] == two["eval-ppo-D-dense"] == two["tasks-ppo-ABC-sparse-D"] == 0
    assert 8 <= sum(two.values()) <= 10  # about half the steps
    d_only = pipeline.step_names(dataclasses.replace(pipeline.get_preset("tiny"), ppo_scenes=("D",)))
    abc_runs = [n for n in names if n.startswith(("ppo-ABC", "eval-ppo-ABC", "tasks-ppo-ABC"))]
    assert len(abc_runs) == 6 and [n for n in names if n not in abc_runs] == d_only
    # the two runs left still go to two workers, each with its chains
    assert {two[n] for n in ("ppo-D-dense", "ppo-D-sparse")} == {0, 1}
    bad = dataclasses.replace(pipeline.get_preset("tiny"), ppo_scenes=("E",))
    with pytest.raises(ValueError, match="ppo_scenes must name"):
        pipeline.step_names(bad)
    with pytest.raises(ValueError, match="ppo_scenes must name"):  # before any step runs
        pipeline.run("tiny", out=tmp_path / "bad", preset=bad, progress=False)
    assert not (tmp_path / "bad").exists()


def test_presets():
    with pytest.raises(ValueError, match="unknown preset"):
        pipeline.get_preset("huge")
    tiny = pipeline.get_preset("tiny", seed=3)
    assert tiny.bc.seed == 3 and tiny.value.seed == 3
    assert tiny.bc.model == tiny.value.model  # the value model starts from the base policy's weights
    paper = pipeline.get_preset("paper")
    assert paper.eval_sequences == 1000 and paper.eval_seeds == (0, 1, 2) and paper.eval_max_steps == 360
    assert paper.ppo.eta_success == 0.25 and paper.ppo.eta_failure == 1.0
    v = paper.value  # the paper's 4 x 8 windows; lr 3e-4 and 8 passes (bench/value_sweep.py)
    assert (v.windows, v.window, v.lr, v.epochs, v.steps_per_epoch) == (32, 8, 3e-4, 8, None)
    # value_train's own defaults stay the paper's: lr 1e-5, one epoch
    assert (value_train.ValueTrainConfig().lr, value_train.ValueTrainConfig().epochs) == (1e-5, 1)
    # demonstrations: DART's execution noise with clean labels, jittered goals (docs/results.md)
    assert paper.demo_exec_noise == pipeline.DEMO_EXEC_NOISE > 0 and paper.demo_expert.action_noise == 0
    for p in (tiny, paper):
        assert (p.ppo.num_envs * p.ppo.horizon) % p.ppo.minibatches == 0
    # paper-token: one token for all fixture handles, no layout mix; paper-rel: that without the
    # models' absolute x, y (policy and value alike)
    tok = pipeline.get_preset("paper-token")
    assert not tok.bc.model.handle_tokens and tok.bc.layout_mix == 0.0
    rel = pipeline.get_preset("paper-rel", seed=3)
    no_xy = dataclasses.replace(tok.bc.model, absolute_xy=False)
    assert rel.bc.model == rel.value.model == no_xy
    assert rel.bc.seed == 3 and dataclasses.replace(rel, bc=tok.bc, value=tok.value) == tok
    # paper-handles: paper-token but for a token per fixture handle (policy and value alike)
    hnd = pipeline.get_preset("paper-handles")
    assert hnd.bc.model == hnd.value.model == dataclasses.replace(tok.bc.model, handle_tokens=True)
    assert dataclasses.replace(hnd, bc=tok.bc, value=tok.value) == tok
    # paper: paper-handles with BC's layout augmentation (BC only)
    assert paper.bc.layout_mix == 0.5 and dataclasses.replace(paper.bc, layout_mix=0.0) == hnd.bc
    assert dataclasses.replace(paper, bc=hnd.bc) == hnd
    # paper-tuned: paper but for fine-tuning (bench/ppo_sweep.py's choice) and the BC budget runs, so
    # its demos, BC and value steps are paper's (the same stamps; scripts/gpu_paper.sh FROM=)
    tuned = pipeline.get_preset("paper-tuned")
    t = tuned.ppo
    assert (t.lr, t.kl_coef, t.advantage_norm, t.kl_estimator, t.dense) == (1e-3, 0, "task", "k2", True)
    assert tuned.ppo_episodes == 5000 and tuned.bc_budgets == ()
    same = dict(ppo=paper.ppo, ppo_episodes=paper.ppo_episodes, bc_budgets=paper.bc_budgets)
    assert dataclasses.replace(tuned, **same) == paper
    budget_steps = {"bc-k5", "bc-k20", "tasks-bc-k5-D", "tasks-bc-k20-D"}
    assert set(pipeline.step_names(tuned)) == set(pipeline.step_names(paper)) - budget_steps
    # paper-k20: paper-tuned with BC on 20 demonstrations a task, so the same demos but its own BC stamp
    k20 = pipeline.get_preset("paper-k20", seed=2)
    assert k20.bc == dataclasses.replace(paper.bc, demos_per_task=20, seed=2)
    assert dataclasses.replace(k20, bc=tuned.bc, value=tuned.value) == tuned
    assert pipeline.step_names(k20) == pipeline.step_names(tuned)


def test_train_py_offers_every_preset():
    """train.py lists the presets, and defaults to the pipeline's default, without importing the
    pipeline (its --help stays fast)."""
    import re

    text = (Path(__file__).parent.parent / "train.py").read_text()
    found = re.search(r'"--preset",\s*default="([^"]*)",[^\n]*\n\s*choices=\(([^)]*)\)', text)
    default, offered = found.groups()
    assert sorted(x.strip().strip('"') for x in offered.split(",")) == sorted(pipeline.PRESETS)
    assert default == pipeline.DEFAULT_PRESET and default in pipeline.PRESETS


def test_task_setups_cover_every_startable_task():
    import jax

    table = np.asarray(symbolic.initial_applicability_table())
    codes = np.asarray(symbolic.initial_state_codes())
    sc, init, task, phr = (np.asarray(x) for x in evaluate.task_setups(jax.random.PRNGKey(0), 3, [0, 2]))
    startable = [t for t in range(symbolic.NUM_TASKS) if table[:, t].any()]
    assert sorted(set(task)) == startable and len(task) == 3 * len(startable)
    assert set(sc) <= {0, 2}
    row = {tuple(c): i for i, c in enumerate(codes)}
    assert all(table[row[tuple(c)], t] for c, t in zip(init, task, strict=True))
    eval_ids, _ = instructions.phrasing_index("eval")
    assert all(p in eval_ids[t] for p, t in zip(phr, task, strict=True))
    with pytest.raises(ValueError, match="place_in_slider"):
        evaluate.task_setups(
            jax.random.PRNGKey(0), 1, [3], tasks=[symbolic.TASK_NAMES.index("place_in_slider")]
        )


def test_summary_markdown_has_the_papers_tables():
    lv = {k: {"mean": 0.5, "std": 0.1} for k in pipeline.LEVELS}
    summary = {
        "preset": "x", "device": "cpu", "backend": "cpu", "wall_s_total": 1.0, "skipped": [],
        "wall_s": {"bc": 1.0},
        "eval": {"scene": "D", "sequences": 2, "seeds": [0, 1], "max_steps": 5,
                 "policies": {n: lv for n in ["base"] + [f"ppo-{a}-{b}" for a, b in pipeline.PPO_RUNS]}},
        "value": {"epochs": [{"epoch": 1, "ordering_accuracy": 0.9, "spearman": 0.8}],
                  "check": {"ABC-val": {"ordering_accuracy": 0.9, "episodes": 2},
                            "D": {"ordering_accuracy": 0.8, "episodes": 3}}},
        "finetune": {"curves": {}}, "single_task": {}, "demos": {},
    }  # fmt: skip
    md = pipeline.render_markdown(summary)
    for title in ("Table 1", "Table 2", "Table 3", "RFTF in D", "D, sparse", "0.500 ± 0.100"):
        assert title in md
    assert "some step running" not in md
    md = pipeline.render_markdown(summary | {"wall_s_busy": 0.8, "wall_s_span": 0.9})
    assert "some step running for 1 s of the 1 s" in md
    # a base trained on a budget (paper-k20) says so where the step names say "all"
    assert "base policy (BC on ABC)" in md and "demonstrations a task" not in md
    tasks = {"bc-all-D": {"scenes": "D", "phrasings": "eval", "mean_task_success": 0.4}}
    md = pipeline.render_markdown(summary | {"base_demos_per_task": 20, "single_task": tasks})
    assert "base policy (BC on ABC, 20 demonstrations a task)" in md
    assert "bc-all is the base policy, trained on 20 demonstrations a task." in md
    assert md.index("trained on 20") < md.index("| bc-all-D | D | eval | 0.400 |")
    # a run resumed in a later call: its stamp times the last part, its iterations' log every part
    row = {"episodes": 5, "success_rate": 0.5, "kl": 0.01, "mean_reward": 0.0}
    # ppo-D-sparse: a log from before iteration_s was written
    curves = {"ppo-D-dense": [row | {"iteration_s": 3.0}, row | {"iteration_s": 1.0}],
              "ppo-D-sparse": [row, row]}  # fmt: skip
    finetune = {"curves": curves, "ppo-D-dense": {"episodes": 10, "wall_s": 1.5},
                "ppo-D-sparse": {"episodes": 10, "wall_s": 2.0}}  # fmt: skip
    md = pipeline.render_markdown(summary | {"finetune": finetune})
    assert "| ppo-D-dense | 10 | 1.5 | 4.0 | 2.5 | 0.500 / 0.500 | 0.0100 |" in md
    assert "| ppo-D-sparse | 10 | 2.0 | - | - | 0.500 / 0.500 | 0.0100 |" in md


def micro_preset() -> pipeline.Preset:
    from rftf_jax import bc, finetune, models, value_train

    m = models.ModelConfig.tiny()
    return pipeline.Preset(
        demo_episodes=8,
        demo_episodes_d=2,
        demo_batch=8,
        demo_horizon=150,
        demo_chains=False,
        demo_single_program=False,
        demo_expert=pipeline.DEMO_EXPERT,
        bc=bc.BCConfig(batch=8, steps=3, save_every=3, model=m),
        bc_budgets=(1,),
        value=value_train.ValueTrainConfig(windows=2, window=3, epochs=1, steps_per_epoch=2, model=m),
        ppo=finetune.FinetuneConfig(num_envs=2, horizon=4, minibatches=2, epochs=1),
        ppo_episodes=2,
        eval_sequences=2,
        eval_seeds=(0, 1),
        eval_max_steps=3,
        task_episodes=1,
    )


def test_the_whole_protocol_runs_small_and_a_rerun_skips_everything(tmp_path):
    """The pipeline's core at the smallest size: every step runs, the summary holds the paper's tables,
    and running the same command again redoes nothing."""
    out = tmp_path / "micro"
    # two workers (the CLI's default on a CPU): worker 1 is a second process, started by this one
    s = pipeline.run("micro", out=out, preset=micro_preset(), progress=False, workers=2)
    assert (out / "worker1.log").exists()
    assert not s["skipped"]
    names = pipeline.step_names(micro_preset())
    assert list(s["wall_s"]) == names  # every step
    stamps = {n: json.loads((out / "stages" / f"{n}.json").read_text()) for n in names}
    for w in (0, 1):  # each worker ran its steps in the protocol's order, and each after its inputs
        mine = [n for n in names if stamps[n]["worker"] == w]
        assert mine and sorted(mine, key=lambda n: stamps[n]["started_unix"]) == mine
    for n, st in stamps.items():
        assert all(stamps[d]["finished_unix"] <= st["started_unix"] for d in st["inputs"]), n
    assert stamps["eval-base"]["started_unix"] < stamps["tasks-bc-all-D"]["started_unix"]  # chains first
    for name in ["base"] + [f"ppo-{a}-{b}" for a, b in pipeline.PPO_RUNS]:
        res = s["eval"]["policies"][name]
        assert len(res["per_seed"]) == 2 and all(r["num_chains"] == 2 for r in res["per_seed"])
        assert 0.0 <= res["avg_len"]["mean"] <= 5.0
    assert set(s["single_task"]) >= {"bc-all-D", "bc-all-ABC", "bc-k1-D", "ppo-D-dense-D"}
    assert s["single_task"]["bc-all-D"]["episodes"] == pipeline._num_startable()
    assert s["finetune"]["curves"]["ppo-D-sparse"][0]["episodes"] == 2
    assert s["finetune"]["curves"]["ppo-D-sparse"][0]["iteration_s"] > 0
    # the paired differences: every comparison, on the same 2 x 2 chains and the same episodes
    ev, tasks = s["eval"]["policies"], s["single_task"]
    assert set(s["paired"]["avg_len"]) == {f"{a} - {b}" for a, b in pipeline.comparisons()}
    for a, b in pipeline.comparisons():
        d = s["paired"]["avg_len"][f"{a} - {b}"]
        assert d["n"] == 2 and d["mean"] == pytest.approx(ev[a]["avg_len"]["mean"] - ev[b]["avg_len"]["mean"])
    stamp = json.loads((out / "stages" / "eval-ppo-D-dense.json").read_text())["result"]
    for r, seed in enumerate(stamp["per_seed"]):  # seed-major: seed r's chains are slice r
        assert np.mean(stamp["chain_lengths"][2 * r : 2 * r + 2]) == pytest.approx(seed["avg_len"])
    d = s["paired"]["single_task_D"]["ppo-D-dense - base"]
    success = {k: json.loads((out / "stages" / f"tasks-{k}.json").read_text())["result"]["success"]
               for k in ("ppo-D-dense-D", "bc-all-D")}  # fmt: skip
    assert d["n"] == len(success["bc-all-D"]) == pipeline._num_startable()
    assert d["mean"] == pytest.approx(np.mean(success["ppo-D-dense-D"]) - np.mean(success["bc-all-D"]))
    assert "chain_lengths" not in ev["base"] and "success" not in tasks["bc-all-D"]  # in the stamps only
    assert "## Paired differences" in (out / "summary.md").read_text()
    assert "D" in s["value"]["check"] and (out / "summary.md").read_text().startswith("# RFTF protocol")
    again = pipeline.run("micro", out=out, preset=micro_preset(), progress=False)
    assert set(again["skipped"]) == set(s["wall_s"]) and again["eval"] == s["eval"]
    assert s["backend"] == "cpu" and again["backend"] == pipeline.FROM_STAMPS == "report of the stamps"
    stopped = pipeline.run("micro", out=out, preset=micro_preset(), progress=False, until="value")
    assert stopped["stopped_after"] == "value"
    with pytest.raises(ValueError, match="unknown step"):
        pipeline.run("micro", out=out, preset=micro_preset(), progress=False, until="valu")
    # a report of a run cut short: the finished steps' numbers as the full summary has them
    (out / "stages" / "eval-ppo-D-dense.json").unlink()
    (out / "stages" / "tasks-ppo-D-sparse-D.json").unlink()
    part = pipeline.report(out, progress=False)
    assert part["missing"] == ["eval-ppo-D-dense", "tasks-ppo-D-sparse-D"]  # in step order
    assert part["eval"]["policies"] == {k: v for k, v in s["eval"]["policies"].items() if k != "ppo-D-dense"}
    assert part["single_task"] == {k: v for k, v in s["single_task"].items() if k != "ppo-D-sparse-D"}
    assert part["device"] == "cpu" and json.loads((out / "summary.json").read_text())["missing"]
    md = (out / "summary.md").read_text()
    assert "2 steps not run yet" in md and "| D, RFTF | not run |" in md
    assert "| device |" not in md  # one machine: no device column
    # a run continued from another machine's steps names each step's device
    stamp = out / "stages" / "bc.json"
    stamp.write_text(json.dumps(json.loads(stamp.read_text()) | {"device": "NVIDIA H200"}))
    mixed = pipeline.report(out, progress=False)
    assert mixed["step_devices"]["bc"] == "NVIDIA H200" and mixed["step_devices"]["value"] == "cpu"
    assert f"| bc | {s['wall_s']['bc']} | NVIDIA H200 |" in (out / "summary.md").read_text()
    assert "| epoch | val ordering accuracy" in (out / "summary.md").read_text()
    (out / "value.metrics.jsonl").unlink()  # a run started from another's value model (FROM=)
    assert not pipeline.report(out, progress=False)["value"]["epochs"]
    assert "No per-epoch log" in (out / "summary.md").read_text()
    # another fine-tuning seed from the same base (what scripts/gpu_paper.sh FROM= copies): the base's
    # stamps hold, fine-tuning runs again with that seed
    again = tmp_path / "seed1"
    (again / "stages").mkdir(parents=True)
    for d in ("demos", "bc", "value"):
        shutil.copytree(out / d, again / d)
    base_steps = [n for n in names if not n.startswith(("ppo-", "eval-ppo-", "tasks-ppo-"))]
    for n in base_steps:
        shutil.copy(out / "stages" / f"{n}.json", again / "stages")
    # (in D only: the ABC runs are left out, and D's come first)
    seeded = dataclasses.replace(micro_preset(), finetune_seed=1, ppo_scenes=("D",))
    stopped = pipeline.run("micro", out=again, preset=seeded, progress=False, until="ppo-D-dense")
    assert stopped["stopped_after"] == "ppo-D-dense"
    for n in base_steps:  # not run again
        assert (again / "stages" / f"{n}.json").read_text() == (out / "stages" / f"{n}.json").read_text()
    assert not list((again / "stages").glob("ppo-ABC-*"))
    new, old = (json.loads((d / "stages" / "ppo-D-dense.json").read_text()) for d in (again, out))
    assert new["config"]["seed"] == 1 and old["config"]["seed"] == 0 and new["hash"] != old["hash"]
    assert new["result"]["last"]["loss"] != old["result"]["last"]["loss"]  # other rollouts
    saved = json.loads((again / "preset.json").read_text())
    assert saved["finetune_seed"] == 1 and saved["ppo_scenes"] == ["D"]
    partial = pipeline.report(again, progress=False)
    assert "ppo-ABC-dense" not in partial["missing"] and "eval-ppo-D-dense" in partial["missing"]
    assert "Fine-tuned in D only" in (again / "summary.md").read_text()
    with pytest.raises(FileNotFoundError, match="no run under"):
        pipeline.report(tmp_path / "nothing", progress=False)


def test_paired_differences_by_hand():
    """`_paired`: mean and standard error of a - b per item, the evaluation seeds' replicas of an item
    averaged first (they replay the same sequence), pairs with a missing or unequal list left out."""
    base = [0, 1, 0, 1, 2, 0]  # 2 replicas x 3 chains, replica-major
    tuned = [1, 1, 0, 2, 2, 1]  # per chain over the replicas: d = (1 + 1) / 2, (0 + 0) / 2, (0 + 1) / 2
    items = {"base": base, "ppo-D-dense": tuned, "ppo-D-sparse": base[:4], "ppo-ABC-dense": None}
    out = pipeline._paired(items, replicas=2)
    d = np.array([1.0, 0.0, 0.5])
    assert set(out) == {"ppo-D-dense - base"}
    assert out["ppo-D-dense - base"] == pytest.approx({"mean": 0.5, "se": d.std(ddof=1) / np.sqrt(3), "n": 3})
    single = pipeline._paired({"base": [0, 0, 1, 1], "ppo-D-dense": [1, 0, 1, 1]})
    assert single["ppo-D-dense - base"] == pytest.approx({"mean": 0.25, "se": 0.25, "n": 4})
