"""The whole RFTF protocol in one command (`python train.py --stage all --preset tiny|paper`).

demonstrations (ABC for training, D for the value model's held-out check) -> base policy (behaviour
cloning on ABC, plus smaller demonstration budgets for the budget curve) -> value model (from the base
policy's weights) -> RFTF fine-tuning in ABC and in D, dense and sparse -> CALVIN chain evaluation in D
(the base policy and the four fine-tuned ones, several seeds) -> `summary.json` and `summary.md` with
tables shaped like the paper's.

Every step writes a stamp `stages/<step>.json` holding a hash of its config and of its inputs' stamps.
A rerun skips a step whose stamp matches (and says so); the checkpointed steps (bc, value, ppo) resume
from their last checkpoint when interrupted; a step whose config changed stops with an error naming
the stamp, rather than silently mixing results of two configs.

`workers=2` (the command line's default on a CPU) runs independent steps in a second process, which
`run` starts: MJX Warp's step keeps one CPU core busy, and threads of one process do not overlap. The
workers share nothing but the stamps: a step waits for another worker's step only when it depends on
it, and worker 0 writes the summary.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
import types
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from rftf_jax import bc, checkpoint, experts, finetune, models, value_train

EVAL_SCENE = "D"
TRAIN_SCENES = "ABC"
PPO_SCENES = ("ABC", "D")  # generalisation (Table 1) and adaptation (Table 2)
PPO_RUNS = tuple((s, r) for s in PPO_SCENES for r in ("dense", "sparse"))
LEVELS = ("L1", "L2", "L3", "L4", "L5", "avg_len")
# the summary's backend where no step ran in the process that wrote it (`report`, a rerun that skipped all)
FROM_STAMPS = "report of the stamps"


@dataclasses.dataclass(frozen=True)
class Preset:
    """Sizes of one run of the protocol.

    Attributes:
      demo_episodes: expert episodes in ABC (the training data of BC and the value model).
      demo_episodes_d: expert episodes in D (only to measure the value model on an unseen scene).
      demo_batch, demo_horizon: envs per compiled demo rollout; step limit of a demo episode.
      demo_chains: also demonstrate the tasks that need a prefix chain (`demos.DemoConfig.chains`).
      demo_single_program: one compiled demonstration rollout per dataset
        (`demos.DemoConfig.single_program`; pays on a GPU, not on a CPU).
      demo_expert: the expert's options for demonstrations (`demos.DemoConfig.expert`), e.g. goal
        jitter; demo_exec_noise: execution noise (`demos.DemoConfig.exec_noise`, DART). Both put BC's
        states off the clean path, with the expert's corrections from there as labels.
      bc: the default base policy's training; bc_budgets: demonstrations per task of extra BC runs for
        the budget curve (the default base uses every demonstration).
      value: the value model's training.
      ppo: fine-tuning; ppo_episodes: episodes per fine-tuning run (the paper: about 1000).
      eval_sequences, eval_seeds, eval_max_steps: CALVIN chain evaluation in D.
      task_episodes: single-task evaluation, episodes per task (0 skips it), eval_max_steps each.
      finetune_seed: the fine-tuning runs' seed (None: the run's `seed`, which every stage takes).
        Another value repeats fine-tuning from the same base: only the ppo steps' configs change, so
        a copy of a run's base steps (`scripts/gpu_paper.sh` FROM=) skips them.
      ppo_scenes: the settings fine-tuned (dense and sparse in each): "ABC" (generalisation) and "D"
        (adaptation). ("D",) halves the work of another fine-tuning seed; the steps' stamps do not
        depend on it, so the same directory run again with both adds the ABC runs.
    """

    demo_episodes: int
    demo_episodes_d: int
    demo_batch: int
    demo_horizon: int
    demo_chains: bool
    demo_single_program: bool
    demo_expert: experts.ExpertConfig
    bc: bc.BCConfig
    bc_budgets: tuple[int, ...]
    value: value_train.ValueTrainConfig
    ppo: finetune.FinetuneConfig
    ppo_episodes: int
    eval_sequences: int
    eval_seeds: tuple[int, ...]
    eval_max_steps: int
    task_episodes: int
    demo_exec_noise: float = 0.0
    finetune_seed: int | None = None
    ppo_scenes: tuple[str, ...] = PPO_SCENES


# CPU checks in scene A (docs/results.md): on 3 handle/button tasks, demonstrations with noise on the
# recorded actions gave BC 50% closed-loop success against 33% clean; on 3 block tasks, with
# tcp-relative inputs, executing the noise and recording the clean action (DART) did as well as
# recording it (14.6% / 12.5% at 120 steps), with clean labels; so DART, with the goals jittered.
DEMO_EXPERT = experts.ExpertConfig(goal_jitter=0.01)  # the demonstrating expert: jittered goals
DEMO_EXEC_NOISE = 0.15


def _tiny() -> Preset:
    # About 14 minutes on a 2-core CPU from an empty compilation cache with two workers, 19 with one
    # (session 12, docs/results.md). Subtasks get 120 steps, about what the expert needs, so success
    # is possible, if rare for so small a policy.
    m = models.ModelConfig.tiny()
    return Preset(
        demo_episodes=96,
        demo_episodes_d=16,
        demo_batch=16,
        demo_horizon=120,
        demo_chains=False,
        demo_single_program=False,
        demo_expert=DEMO_EXPERT,
        demo_exec_noise=DEMO_EXEC_NOISE,
        bc=bc.BCConfig(batch=64, lr=1e-3, steps=1000, save_every=500, model=m),
        bc_budgets=(),
        value=value_train.ValueTrainConfig(windows=8, lr=1e-3, epochs=2, steps_per_epoch=50, model=m),
        ppo=finetune.FinetuneConfig(num_envs=8, horizon=120, lr=1e-4, minibatches=4),
        ppo_episodes=16,
        eval_sequences=8,
        eval_seeds=(0, 1, 2),
        eval_max_steps=120,
        task_episodes=1,
    )


def _paper_token() -> Preset:
    # The model and CALVIN's evaluation (1000 chains x 3 seeds, 360 steps a subtask) at full size, the
    # data and the number of optimiser steps far below the paper's (which trained for days on 4 A40s);
    # one token for the four fixture handles, no layout augmentation. The `paper` preset until session
    # 29 (15.0% single-task success in D, 35.7% in ABC, session 24's run before the joint angles);
    # `paper` below is this with a token per handle and BC's layout mix.
    m = models.ModelConfig()
    return Preset(
        # 2048 setups gave 1,877 episodes, 67% successful, ~37 per task (H100, 2026-12-16): too few
        demo_episodes=4096,
        demo_episodes_d=1024,
        demo_batch=1024,
        demo_horizon=360,
        demo_chains=True,
        demo_single_program=True,  # H200: 2 programs compiled in ~230 s of the 265 s of demos-ABC
        demo_expert=DEMO_EXPERT,
        demo_exec_noise=DEMO_EXEC_NOISE,
        # lr 1e-3 and 3x the steps of the first GPU run (4000 at 3e-4 left the policy under 1%); the
        # mean-regression loss is BCConfig's default (bc.py). H200: 70-115 s a run, compile included.
        bc=bc.BCConfig(batch=256, lr=1e-3, steps=12_000, save_every=4000, model=m),
        bc_budgets=(5, 20),
        # the paper's 32 windows of 8 frames, but lr 3e-4 (the paper's 1e-5 fine-tunes a pre-trained
        # VLA; ours starts from a small BC model): on the H200 (2026-12-16) 10 epochs at 1e-5 reached
        # only 0.880 ABC-val ordering accuracy; on the CPU (bench/value_sweep.py, 258 episodes,
        # docs/results.md) 150 steps at 3e-4 gave 0.931 against 0.832 at 1e-5, then a plateau.
        value=value_train.ValueTrainConfig(lr=3e-4, epochs=8, model=m),
        # lr 3e-5, not the paper's 1e-7 (`FinetuneConfig`'s default; `--lr 1e-7` runs it): Adam moves a
        # parameter by at most about lr a step; 1,000 episodes here are 80 steps (4 iterations x 2 epochs
        # x 10 minibatches), so 1e-7 would move the action head by under 1e-5, where 3e-5 moved its
        # outputs by only 0.04 of a std (session 29, docs/results.md). The paper's 1e-7 fine-tunes a
        # pre-trained VLA for 10 hours on four A40s.
        ppo=finetune.FinetuneConfig(num_envs=250, horizon=360, lr=3e-5, minibatches=10),
        ppo_episodes=1000,
        eval_sequences=1000,
        eval_seeds=(0, 1, 2),
        eval_max_steps=360,
        task_episodes=20,
    )


def _paper_rel() -> Preset:
    # The paper preset with a base policy and value model that do not see where on the table things
    # are (`ModelConfig.absolute_xy`): only tcp-relative positions, heights and the joint angles. An
    # experiment on why the paper preset's base misses D's fixtures (drawer, LED 0% in D after
    # 95-100% in ABC). On the 2-core CPU (bench/bc_check.py, ABC -> D, 3 fixture tasks, 16 episodes
    # a cell, session 25) it won with one BC seed (0.60 against 0.12) and lost with another (0.27
    # against 0.48). At paper size (H100, session 26) it did worse in D: 9.4% single-task success
    # against the paper base's 15.0%, 34.1% in ABC against 35.7%; docs/results.md.
    p = _paper_token()
    m = dataclasses.replace(p.bc.model, absolute_xy=False)
    return dataclasses.replace(
        p, bc=dataclasses.replace(p.bc, model=m), value=dataclasses.replace(p.value, model=m)
    )


def _paper_handles() -> Preset:
    # The paper preset with one token per fixture handle for the policy and the value model
    # (`ModelConfig.handle_tokens`). D's handles each sit where some training scene has them, in a
    # combination none has; one token for all four makes that a new input. On the 2-core CPU
    # (bench/bc_check.py, ABC -> D, open_drawer, move_slider_left, turn_on_led, 16 episodes a cell,
    # session 27) it lifted success in D with evaluation phrasings from 0.21 to 0.92 (BC seed 0) and
    # from 0.38 to 0.73 (seed 1), and all eight fixture tasks from 0.36 to 0.55 (seed 0; the
    # lightbulb 0 either way). At paper size (H200, session 28): 21.3% in D against 15.0%, 26.5% in ABC
    # against 35.7%; docs/results.md.
    p = _paper_token()
    m = dataclasses.replace(p.bc.model, handle_tokens=True)
    return dataclasses.replace(
        p, bc=dataclasses.replace(p.bc, model=m), value=dataclasses.replace(p.value, model=m)
    )


def _paper() -> Preset:
    # The default: `paper-handles` with BC's layout augmentation (`BCConfig.layout_mix` 0.5): the handles
    # a task does not use are shown where another training scene has them half the time, so they stop
    # naming the scene (`paper-mix` in session 28). On the 2-core CPU (bench/bc_check.py, ABC -> D, the
    # eight fixture tasks, 8 episodes a cell, session 28) it lifted success in D with evaluation
    # phrasings from 0.55 / 0.53 to 0.67 / 0.67 (BC seeds 0 / 1). At paper size (H100, session 29, all
    # 24 steps in three device calls, results/paper-s29/): 28.5% single-task success in D and 40.9% in
    # ABC against 21.3% / 26.5% for `paper-handles` and 15.0% / 35.7% for `paper-token`; Avg. Len. 0.435.
    # Rebuilt on H200s: 35.9% in D (session 30), 26.3% (session 38, results/paper/, two workers).
    p = _paper_handles()
    return dataclasses.replace(p, bc=dataclasses.replace(p.bc, layout_mix=0.5))


def _paper_tuned() -> Preset:
    # `paper` with fine-tuning chosen on held-out setups in D (bench/ppo_sweep.py, 27 tasks x 20
    # episodes with evaluation phrasings, from a rebuilt `paper` base at 35.2-35.9% greedy; H200,
    # sessions 30-32, docs/results.md). lr 1e-3: at the preset's KL target 3e-4 and 1e-3 stayed within
    # 2 points of the base and 3e-3 collapsed. No KL penalty: at target 0.01 the adaptive coefficient
    # held every run at 0.01 nats a step from the base and within 2 points of it up to 10,000
    # episodes; without it dense rewards reached +11.7 points greedy (+4.3 sampled) at 5,000 episodes,
    # +14.4 at 7,500. Advantages centred per task (not the paper's): without, greedy rose as much but
    # sampled actions not at all (-0.7 at 5,000). k2 only keeps the logged KL finite (k3 overflows
    # this far from the base). 5,000 episodes keep the whole protocol inside one session's device
    # time; no BC budget runs (they are `paper`'s, and the base is the same).
    p = _paper()
    ppo = dataclasses.replace(p.ppo, lr=1e-3, kl_coef=0.0, kl_estimator="k2", advantage_norm="task")
    return dataclasses.replace(p, ppo=ppo, ppo_episodes=5000, bc_budgets=())


def _paper_k20() -> Preset:
    # `paper-tuned` with a base policy trained on only the first 20 successful demonstrations of each
    # task (`BCConfig.demos_per_task`), the budget that did best in D (H100, session 43, the same 540
    # setups, greedy): 38.6% single-task success over three BC seeds (40.9 / 36.9 / 38.0) against 28.3%
    # for all the data, 37.0% for 10 a task, 30.6% for 40, 30.9% for 5; 42.8% in ABC (seed 0). Its
    # value model starts from this base, so its value and fine-tuning steps are its own (the demos are
    # paper's). No BC budget runs (session 43 measured the curve). End to end on an H100 (session 45,
    # results/paper-k20/): its rebuilt base 33.0% in D; dense ahead of sparse and D of ABC, one seed.
    p = _paper_tuned()
    return dataclasses.replace(p, bc=dataclasses.replace(p.bc, demos_per_task=20))


# What `train.py` runs without --preset, and so the default base policy: BC on 20 demonstrations a
# task. #5 asks for the budget that leaves room to improve in D; 20 a task is the best budget in D in
# every rebuild (session 43: 38.6% over three BC seeds against 28.3% for all the data; the mean of
# four rebuilds 37.2%), below the issue's 40-85% band. With `paper-tuned`'s fine-tuning from it, RFTF
# in D beat the base and dense beat sparse on single tasks in D in 5 of 5 fine-tuning seeds
# (sessions 45-47, results/paper-k20-seeds.md). `paper` keeps the paper's fine-tuning and all the data.
DEFAULT_PRESET = "paper-k20"

PRESETS: dict[str, Callable[[], Preset]] = {
    "tiny": _tiny,
    "paper": _paper,
    "paper-tuned": _paper_tuned,
    "paper-k20": _paper_k20,
    "paper-token": _paper_token,
    "paper-rel": _paper_rel,
    "paper-handles": _paper_handles,
}


def get_preset(name: str, seed: int = 0) -> Preset:
    """A named preset with `seed` applied to every stage's training seed."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    p = PRESETS[name]()
    return dataclasses.replace(
        p,
        bc=dataclasses.replace(p.bc, seed=seed),
        value=dataclasses.replace(p.value, seed=seed),
    )


class StageConfigError(RuntimeError):
    """A finished step's stamp was made with another config."""


class _Stop(Exception):
    """Raised after the step named by `until`."""


def _device() -> str:
    """The device kind, marked where XLA's deterministic GPU ops were on (`train.py --deterministic`)."""
    import jax

    from rftf_jax import determinism

    dev = jax.devices()[0]
    mark = ", deterministic ops" if dev.platform == "gpu" and determinism.requested() else ""
    return f"{dev.device_kind}{mark}"


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x):
        return _jsonable(checkpoint.config_fields(x))  # stamps made before a new field stay valid
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(_jsonable(obj), sort_keys=True).encode()).hexdigest()[:16]


def _write_json(path: Path, obj: Any) -> None:
    checkpoint.write_json(path, _jsonable(obj))


class WorkerError(RuntimeError):
    """Another worker process of the pipeline stopped before a step this one waits for."""


class Runner:
    """Runs named steps once per config: `step(name, config, fn, deps)` returns fn()'s JSON result,
    or the stamped result when the step already ran with the same config and inputs.

    With several workers (processes walking the same protocol, `run(..., workers=N)`), `owner(name)`
    says which one runs a step. Another worker's step returns None at once and is waited for (its
    stamp, with the hash this worker expects) only when a step here depends on it, or by `collect`.
    peers: the other workers' `subprocess.Popen`s (worker 0), whose exit while a stamp is awaited
    raises WorkerError; a worker > 0 stops waiting when worker 0, its parent, is gone.
    """

    POLL_S = 0.5

    def __init__(
        self,
        root: Path,
        progress: bool = True,
        until: str | None = None,
        worker: int = 0,
        owner: Callable[[str], int] | None = None,
        peers: dict[int, Any] | None = None,
    ):
        self.root = Path(root)
        self.progress = progress
        self.until = until
        self.worker = worker
        self.owner = owner or (lambda name: 0)
        self.peers = peers or {}
        self.parent = os.getppid()
        self.t_start = time.time()
        self.hashes: dict[str, str] = {}
        self.results: dict[str, Any] = {}
        self.wall: dict[str, float] = {}
        self.devices: dict[str, str] = {}  # the machine each step ran on (a copied stamp keeps its own)
        self.spans: dict[str, tuple[float, float]] = {}  # (start, end) in unix seconds, where stamped
        self.skipped: list[str] = []
        self.pending: dict[str, tuple[Any, tuple[str, ...]]] = {}

    def _stamp(self, name: str) -> Path:
        return self.root / "stages" / f"{name}.json"

    def _hash(self, config: Any, deps: tuple[str, ...]) -> str:
        """A step's identity: its config and its inputs' hashes (all of them known by now)."""
        return _digest({"config": config, "inputs": {d: self.hashes[d] for d in deps}})

    def step(self, name: str, config: Any, fn: Callable[[], Any], deps: tuple[str, ...] = ()) -> Any:
        self.poll()
        if self.owner(name) != self.worker:
            self.pending[name] = (config, deps)
            if name == self.until:
                self.resolve(name)
                raise _Stop(name)
            return None
        for d in deps:
            self.resolve(d)
        h = self._hash(config, deps)
        stamp = self._stamp(name)
        if stamp.exists():
            saved = json.loads(stamp.read_text())
            if saved["hash"] != h:
                raise StageConfigError(
                    f"{stamp} was made with a different config or inputs; use another --out, or delete "
                    f"it (and what it made) to redo step {name!r}"
                )
            if self.progress:
                print(f"[{name}] done before with this config ({stamp}); skipping", flush=True)
            self.hashes[name], self.results[name] = h, saved["result"]
            self.wall[name] = saved["wall_s"]
            self.devices[name] = saved.get("device", "not recorded")
            self._span(name, saved)
            self.skipped.append(name)
            if name == self.until:
                raise _Stop(name)
            return saved["result"]
        if self.progress:
            print(f"[{name}] running", flush=True)
        started, t0 = time.time(), time.perf_counter()
        result = _jsonable(fn())
        wall = round(time.perf_counter() - t0, 1)
        # when and by which worker, with its inputs: the order a run took can be read back
        saved = {"name": name, "hash": h, "config": config, "result": result, "wall_s": wall,
                 "device": _device(), "started_unix": started, "finished_unix": time.time(),
                 "worker": self.worker, "inputs": list(deps)}  # fmt: skip
        _write_json(stamp, saved)
        self._span(name, saved)
        if self.progress:
            print(f"[{name}] finished in {wall:.0f} s", flush=True)
        self.hashes[name], self.results[name], self.wall[name] = h, result, wall
        self.devices[name] = _device()
        if name == self.until:
            raise _Stop(name)
        return result

    def _take(self, name: str, block: bool) -> bool:
        """Takes another worker's finished step `name` in (its hash, result, wall-clock); waits for it
        when `block`. False when not blocking and it is not there yet."""
        if name in self.hashes:
            return True
        config, deps = self.pending[name]
        if not all(self._take(d, block) for d in deps):
            return False
        h = self._hash(config, deps)
        stamp = self._stamp(name)
        while True:
            saved = json.loads(stamp.read_text()) if stamp.exists() else None
            if saved is not None and saved["hash"] == h:  # a stamp of another config is waited out
                break
            if not block:
                return False
            self._check_peers(name)
            time.sleep(self.POLL_S)
        self.hashes[name], self.results[name], self.wall[name] = h, saved["result"], saved["wall_s"]
        self.devices[name] = saved.get("device", "not recorded")
        self._span(name, saved)
        before = stamp.stat().st_mtime < self.t_start
        if before:
            self.skipped.append(name)
        if self.progress:
            how = "done before with this config" if before else f"finished in {saved['wall_s']:.0f} s"
            print(f"[{name}] {how} (worker {self.owner(name)})", flush=True)
        return True

    def _span(self, name: str, saved: dict) -> None:
        if "started_unix" in saved:  # stamps before session 34 lack the times
            self.spans[name] = (saved["started_unix"], saved["finished_unix"])

    def resolve(self, name: str) -> None:
        """Waits for step `name` (run here, or by another worker) and takes its result in."""
        self._take(name, block=True)

    def poll(self) -> None:
        """Takes in, without waiting, the other workers' steps that have finished."""
        for name in list(self.pending):
            self._take(name, block=False)

    def collect(self) -> None:
        """Waits for every step of the other workers seen so far."""
        for name in list(self.pending):
            self.resolve(name)

    def _check_peers(self, waiting_for: str) -> None:
        for w, proc in self.peers.items():
            code = proc.poll()
            if code is not None:
                log = self.root / f"worker{w}.log"
                lines = log.read_text(errors="replace").strip().splitlines() if log.exists() else []
                last = f": {lines[-1]}" if lines else ""  # an error's own message is its last line
                raise WorkerError(
                    f"worker {w} stopped (exit code {code}) before step {waiting_for!r} finished; see "
                    f"{log}{last}"
                )
        if self.worker > 0 and os.getppid() != self.parent:
            raise WorkerError(f"worker 0 is gone; worker {self.worker} stops")


def busy_seconds(spans: Iterable[tuple[float, float]]) -> float:
    """Seconds in which at least one of the (start, end) intervals was running: a run's wall-clock
    when workers overlap (the steps' sum counts shared time twice) without the gaps between calls."""
    busy, reach = 0.0, -math.inf
    for start, end in sorted(spans):
        if end > reach:
            busy += end - max(start, reach)
            reach = end
    return busy


def _mean_std(per_seed: list[dict]) -> dict:
    return {
        k: {"mean": float(np.mean([r[k] for r in per_seed])), "std": float(np.std([r[k] for r in per_seed]))}
        for k in LEVELS
    }


def ppo_runs(preset: Preset) -> list[tuple[str, str]]:
    """The (scenes, reward) fine-tuning runs of `preset`: PPO_RUNS in the settings of `ppo_scenes`."""
    scenes = tuple(preset.ppo_scenes)
    unknown = sorted(set(scenes) - set(PPO_SCENES))
    if unknown or not scenes:
        raise ValueError(f"ppo_scenes must name some of 'ABC' and 'D', got {scenes!r}")
    return [(s, r) for s, r in PPO_RUNS if s in scenes]


def step_names(preset: Preset) -> list[str]:
    """The protocol's steps in the order they run (the names of `stages/<step>.json` and of --until).

    The steps that read the datasets come first (demonstrations, BC, the value model): a run split
    over several GPU calls carries checkpoints between them, not the datasets; then the BC budget runs'
    single-task evaluations (the curve against the number of demonstrations: once scored, their
    checkpoints need not travel between calls). Then fine-tuning (RFTF and the sparse ablation, in
    ABC and D), the CALVIN chains of the base and the fine-tuned policies (the paper's tables), and
    last the single-task evaluations (per-task diagnostics), so that a run cut short by its device
    time has the tables first."""
    names = ["demos-ABC", "demos-D", "bc"] + [f"bc-k{k}" for k in preset.bc_budgets]
    names += ["value", "value-check"]
    if preset.task_episodes:
        names += [f"tasks-bc-k{k}-D" for k in preset.bc_budgets]
    ppo = [f"ppo-{s}-{r}" for s, r in ppo_runs(preset)]
    names += ppo + ["eval-base"] + [f"eval-{n}" for n in ppo]
    if preset.task_episodes:
        names += ["tasks-bc-all-D", "tasks-bc-all-ABC"] + [f"tasks-{n}-D" for n in ppo]
    return names


def run(
    preset_name: str,
    out: str | os.PathLike | None = None,
    seed: int = 0,
    impl: str | None = None,
    progress: bool = True,
    preset: Preset | None = None,
    until: str | None = None,
    mesh=None,
    workers: int = 1,
    worker: int = 0,
) -> dict:
    """Runs (or continues) the whole protocol; returns the summary dict (also written to
    `<out>/summary.json` and `<out>/summary.md`).

    Args:
      preset_name: a key of PRESETS, or a label for `preset` when that is given.
      out: the results directory (default results/<preset_name>).
      seed: training seed of every stage (evaluation seeds are the preset's).
      impl: MJX implementation (None: the machine's default).
      preset: explicit sizes (research code, tests) instead of the named preset.
      mesh: fine-tune data-parallel over this `parallel.make_mesh` mesh (None: one device).
      until: stop after this step (e.g. "value-check"), to split a run over several sessions; the
        rerun skips what is done.
      workers: processes that run independent steps at once (`step_owner`); this one is worker 0,
        starts the others and writes the summary. On a CPU the MJX Warp step keeps one core busy
        (threads of one process do not overlap), so two workers use a 2-core machine; on a GPU two
        can share the device (one compiles while the other runs) when neither preallocates its
        memory (`train.py --workers 2` sets XLA_PYTHON_CLIENT_PREALLOCATE=false).
      worker: this process's index (the started workers pass theirs).
    """
    preset = preset if preset is not None else get_preset(preset_name, seed)
    names = step_names(preset)  # checks ppo_scenes before any step runs
    if until is not None and until not in names:
        raise ValueError(f"unknown step {until!r} for --until; the steps are: {', '.join(names)}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if workers > 1 and mesh is not None:
        raise ValueError(
            "workers > 1 runs steps in separate processes, each on one device: use one of the two"
        )
    root = Path(out) if out is not None else Path("results") / preset_name
    root.mkdir(parents=True, exist_ok=True)
    peers = {}
    if worker == 0:
        _write_json(root / "preset.json", {"preset": preset_name, "seed": seed, **dataclasses.asdict(preset)})
        if workers > 1:
            peers = _start_workers(root, workers, preset_name, preset, seed, impl, until)
    owner = functools.partial(step_owner, workers=workers)
    r = Runner(root, progress, until, worker=worker, owner=owner, peers=peers)
    try:
        return _protocol(preset, preset_name, root, r, seed, impl, progress, mesh)
    except _Stop as stop:
        if progress:
            print(f"stopped after step {stop} (--until); run the same command again without it to go on")
        return {"stopped_after": str(stop), "wall_s": r.wall}
    finally:
        for proc in peers.values():
            if proc.poll() is None:
                proc.terminate()
            proc.wait()


def step_owner(name: str, workers: int) -> int:
    """The worker that runs step `name` when the protocol runs in `workers` processes: the base policy's
    evaluations (single-task and chains) on the last worker, the fine-tuning runs dealt out in turn,
    each with its chain evaluation, and the rest (demonstrations in ABC, BC, the value model, the
    fine-tuned policies' single-task evaluations) on worker 0; demos-D on worker 1. With 2 workers the
    tiny preset's work after BC splits about evenly (docs/results.md; measured before session 33 put
    the chains before the single-task steps, after which the tiny protocol took 391 s against 330-530
    s before). Each worker compiles the evaluator and the iteration for itself: MJX Warp's calls
    number themselves per process, so the workers' programs differ in the compilation cache."""
    if workers == 1:
        return 0
    for i, (scenes, reward) in enumerate(PPO_RUNS):
        run_name = f"ppo-{scenes}-{reward}"
        if name in (run_name, f"eval-{run_name}"):
            return i % workers
    if name == "demos-D":
        return 1
    if name == "eval-base" or name.startswith("tasks-bc-"):
        return workers - 1
    return 0


def _start_workers(root: Path, workers: int, preset_name, preset, seed, impl, until) -> dict:
    """Starts workers 1..workers-1 (`python -m rftf_jax.pipeline <spec>`), each logging to
    `<root>/worker<w>.log`."""
    import pickle
    import subprocess
    import sys

    spec = root / "stages" / "workers.pkl"
    spec.parent.mkdir(parents=True, exist_ok=True)
    args = dict(preset_name=preset_name, preset=preset, seed=seed, impl=impl, until=until, workers=workers)
    spec.write_bytes(pickle.dumps(args))
    peers = {}
    for w in range(1, workers):
        with open(root / f"worker{w}.log", "w") as log:
            cmd = [sys.executable, "-m", "rftf_jax.pipeline", str(spec), str(w)]
            peers[w] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    return peers


def _worker_main(spec: str, worker: str) -> int:
    import pickle

    from rftf_jax import jaxcache, pipeline  # this file runs as __main__: use the module's own classes

    jaxcache.enable()
    args = pickle.loads(Path(spec).read_bytes())
    pipeline.run(out=Path(spec).parent.parent, worker=int(worker), **args)
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(_worker_main(*sys.argv[1:]))


def _protocol(preset: Preset, preset_name: str, root: Path, r: Runner, seed: int, impl, progress: bool, mesh):
    import jax
    import jax.numpy as jnp

    from rftf_jax import data, demos, evaluate
    from rftf_jax.envs import PlaytableEnv, make_env

    t_start = time.perf_counter()

    # One env with all four scenes serves every step (demonstrations, evaluation, fine-tuning): the
    # scene is data, so compiled functions are shared between ABC and D. Evaluations run as one
    # batch of n_eval chains; MJX Warp sizes its contact buffer for the largest batch of any step.
    n_eval = max(preset.eval_sequences * len(preset.eval_seeds), preset.task_episodes * _num_startable())
    largest = max(preset.demo_batch, preset.ppo.num_envs, n_eval)
    env = make_env("ABCD", impl=impl, batch=largest)

    # -- demonstrations ------------------------------------------------------------------------
    def demo_step(scenes: str, episodes: int, seed_offset: int):
        cfg = demos.DemoConfig(
            scenes=scenes,
            episodes=episodes,
            batch=preset.demo_batch,  # one batch shape (one compile) for both datasets
            horizon=preset.demo_horizon,
            chains=preset.demo_chains,
            seed=seed * 1000 + seed_offset,
            impl=impl,
            expert=preset.demo_expert,
            exec_noise=preset.demo_exec_noise,
            single_program=preset.demo_single_program,
        )
        path = root / "demos" / scenes
        r.step(f"demos-{scenes}", cfg, lambda: demos.generate(cfg, path, overwrite=True, env=env))
        return path

    data_abc = demo_step(TRAIN_SCENES, preset.demo_episodes, 0)
    data_d = demo_step(EVAL_SCENE, preset.demo_episodes_d, 1)

    # -- base policy and budget curve ------------------------------------------------------------
    def bc_step(name: str, cfg: bc.BCConfig):
        path = root / name
        r.step(name, cfg, lambda: bc.train_bc(cfg, data_abc, path, progress=progress), deps=("demos-ABC",))
        return path

    bc_path = bc_step("bc", preset.bc)
    budget_paths = {
        k: bc_step(f"bc-k{k}", dataclasses.replace(preset.bc, demos_per_task=k)) for k in preset.bc_budgets
    }

    # -- value model -------------------------------------------------------------------------------
    value_path = root / "value"

    def value_fn():
        init, _ = bc.load_policy(bc_path)
        return value_train.train_value(
            preset.value, data_abc, value_path, init_params=init, progress=progress
        )

    r.step("value", preset.value, value_fn, deps=("demos-ABC", "bc"))

    def value_check():
        params, vcfg = value_train.load_value(value_path)
        table = jax.device_put(_embedding_table())
        out = {}
        for label, path in (("ABC-val", data_abc), ("D", data_d)):
            ds = data.Dataset.open(path, allow_actions=False)
            scorer = value_train.EpisodeScorer(preset.value, table, int(ds.lengths.max()) + 1)
            splits = ("val",) if label == "ABC-val" else ("train", "val")
            parts = [value_train.evaluate_ordering(params, ds, s, scorer) for s in splits]
            n = sum(p["episodes"] for p in parts)
            out[label] = {
                "ordering_accuracy": float(
                    sum(p["ordering_accuracy"] * p["episodes"] for p in parts) / max(n, 1)
                ),
                "spearman": float(np.nanmean([p["spearman"] for p in parts])) if n else float("nan"),
                "episodes": n,
                "examples": _value_examples(params, ds, scorer, 3),
            }
        return out

    r.step("value-check", {"examples": 3}, value_check, deps=("value", "demos-D"))

    mcfg = preset.bc.model
    policy_fn = lambda params: bc.greedy_policy(params, mcfg)  # noqa: E731

    # One compiled evaluator for everything: CALVIN chains, and single-task episodes as chains of
    # length 1 padded to the same batch.
    chain_eval = evaluate.make_chain_evaluator(env, policy_fn, preset.eval_max_steps)

    def single_task(name: str, ckpt: Path, scenes: str, split: str, deps: tuple[str, ...]):
        def fn():
            params, _ = bc.load_policy(ckpt)
            ids = [PlaytableEnv.scene_id(s) for s in scenes]
            setups = evaluate.task_setups(
                jax.random.PRNGKey(seed + 17), preset.task_episodes, ids, split=split
            )
            t0 = time.perf_counter()
            out = evaluate.single_task_success(
                chain_eval, params, jax.random.PRNGKey(seed + 18), setups, pad_to=n_eval, progress=progress
            )
            out["success"] = [int(x) for x in out["success"]]  # per episode: paired comparisons
            return out | {"scenes": scenes, "phrasings": split, "wall_s": round(time.perf_counter() - t0, 1)}

        cfg = {
            "episodes_per_task": preset.task_episodes,
            "horizon": preset.eval_max_steps,
            "scenes": scenes,
            "split": split,
            "seed": seed,
        }
        return r.step(name, cfg, fn, deps=deps)

    # -- evaluation in D -------------------------------------------------------------------------------
    setups = evaluate.eval_setups(preset.eval_sequences, EVAL_SCENE)
    evals = {}

    def chain_step(label: str, path: Path, dep: str):

        def eval_fn(path=path, label=label):
            # The seeds' replicas of the N chains run as one batch of S * N envs (on a GPU this costs
            # far less than S runs); replica r draws its resets and phrasings from PRNGKey(seeds[r])
            # as `eval.py --seeds` does.
            params, _ = bc.load_policy(path)
            reps = len(preset.eval_seeds)
            n_pad = n_eval - reps * preset.eval_sequences  # length-0 rows: the batch all evaluations share
            tile = lambda x: jnp.concatenate([x] * reps + [x[:1].repeat(n_pad, 0)])  # noqa: E731
            keys = jnp.concatenate(
                [
                    evaluate.chain_keys(jax.random.PRNGKey(s), preset.eval_sequences)[0]
                    for s in preset.eval_seeds
                ]
                + [jax.random.split(jax.random.PRNGKey(0), n_pad)]
            )
            lengths = (jnp.arange(n_eval) < reps * preset.eval_sequences).astype(
                jnp.int32
            ) * evaluate.CHAIN_LENGTH
            t0 = time.perf_counter()
            if progress:
                print(f"  {label}: {reps} x {preset.eval_sequences} chains in {EVAL_SCENE}")
            done, diverged = chain_eval(
                params, keys, *(tile(x) for x in setups), progress=progress, lengths=lengths,
                with_diverged=True,
            )  # fmt: skip
            done, diverged = np.asarray(done), np.asarray(diverged)
            wall = round(time.perf_counter() - t0, 1)
            per_seed = []
            for r_, s in enumerate(preset.eval_seeds):
                part = slice(r_ * preset.eval_sequences, (r_ + 1) * preset.eval_sequences)
                res = evaluate.summarize(done[part], np.asarray(setups[2]))
                per_seed.append(res | {"seed": s, "diverged": int(diverged[part].sum())})
            # seed-major (seed 0's N chains, then seed 1's: per_seed's slices); every policy runs the
            # same chains, so differences pair
            lengths = done[: reps * preset.eval_sequences].astype(int).tolist()
            return {"per_seed": per_seed, "wall_s": wall, "chain_lengths": lengths, **_mean_std(per_seed)}

        cfg = {
            "sequences": preset.eval_sequences,
            "seeds": preset.eval_seeds,
            "max_steps": preset.eval_max_steps,
        }
        evals[label] = r.step(f"eval-{label}", cfg, eval_fn, deps=(dep,))

    # the budget runs' single-task scores first: once scored, their checkpoints need not travel
    budget_tasks = {}
    if preset.task_episodes:
        for k, path in budget_paths.items():
            name = f"tasks-bc-k{k}-D"
            budget_tasks[f"bc-k{k}-D"] = single_task(name, path, EVAL_SCENE, "eval", (f"bc-k{k}",))

    # -- fine-tuning ---------------------------------------------------------------------------------
    ppo_paths = {}
    ft_seed = seed if preset.finetune_seed is None else preset.finetune_seed
    for scenes, reward in ppo_runs(preset):
        name = f"ppo-{scenes}-{reward}"
        path = root / "ppo" / f"{scenes}-{reward}"
        cfg = dataclasses.replace(preset.ppo, dense=reward == "dense")
        iterations = max(1, -(-preset.ppo_episodes // cfg.num_envs))

        def ppo_fn(cfg=cfg, path=path, scenes=scenes, iterations=iterations, ft_seed=ft_seed):
            policy, _ = bc.load_policy(bc_path)
            value, _ = value_train.load_value(value_path)
            ids = [PlaytableEnv.scene_id(s) for s in scenes]
            path.parent.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            rows = finetune.train_ppo(
                env, cfg, mcfg, ids, policy, value, path, iterations,
                seed=ft_seed, progress=progress, mesh=mesh,
            )  # fmt: skip
            wall = time.perf_counter() - t0
            return {
                "iterations": iterations,
                "episodes": iterations * cfg.num_envs,
                "wall_s": round(wall, 1),
                "last": rows[-1] if rows else None,
            }

        r.step(
            name,
            {"cfg": cfg, "iterations": iterations, "scenes": scenes, "seed": ft_seed},
            ppo_fn,
            deps=("bc", "value"),
        )
        ppo_paths[name] = path

    # The CALVIN chains (the paper's tables) before the single-task evaluations (diagnostics): a GPU
    # run cut short by its device time has the tables first.
    chain_step("base", bc_path, "bc")
    for name, path in ppo_paths.items():
        chain_step(name, path, name)

    tasks = {}
    if preset.task_episodes:
        tasks["bc-all-D"] = single_task("tasks-bc-all-D", bc_path, EVAL_SCENE, "eval", ("bc",))
        tasks["bc-all-ABC"] = single_task("tasks-bc-all-ABC", bc_path, TRAIN_SCENES, "train", ("bc",))
        tasks |= budget_tasks
        for name, path in ppo_paths.items():
            tasks[f"{name}-D"] = single_task(f"tasks-{name}-D", path, EVAL_SCENE, "eval", (name,))

    if r.worker > 0:  # worker 0 writes the summary
        return {"worker": r.worker, "wall_s": r.wall}
    r.collect()
    # the other workers' steps returned None above: their results come from their stamps
    evals = {k: r.results[f"eval-{k}"] for k in evals}
    tasks = {k: r.results[f"tasks-{k}"] for k in tasks}
    r.wall = {k: r.wall[k] for k in step_names(preset) if k in r.wall}
    wall = time.perf_counter() - t_start
    summary = _summary(
        preset_name,
        preset,
        r,
        root,
        evals,
        tasks,
        ppo_paths,
        wall,
        _machines(r.devices) or _device(),
        jax.default_backend() if len(r.skipped) < len(r.wall) else FROM_STAMPS,
    )
    try:
        from rftf_jax import plots

        summary["figures"] = plots.plot_run(root)
    except ImportError as err:  # matplotlib is the optional `plot` extra
        summary["figures"] = []
        if progress:
            print(f"no figures ({err}); pip install -e '.[plot]' and run again to draw them")
    _write_json(root / "summary.json", summary)
    (root / "summary.md").write_text(render_markdown(summary))
    if progress:
        print(render_markdown(summary))
    return summary


def report(out: str | os.PathLike, progress: bool = True) -> dict:
    """The summary of what a run has finished so far, read from its stamps (`<out>/stages/*.json`),
    without running anything: `summary.json`, `summary.md` and the figures, with the steps still to run
    listed under "missing" and their table rows marked 'not run'. For a run split over sessions
    (`train.py --stage report`); a finished run's summary is the one `run` writes.
    """
    root = Path(out)
    if not (root / "preset.json").exists() or not list((root / "stages").glob("*.json")):
        raise FileNotFoundError(f"no run under {root} (it needs preset.json and stages/*.json)")
    saved = json.loads((root / "preset.json").read_text())
    preset = types.SimpleNamespace(
        bc=types.SimpleNamespace(demos_per_task=saved["bc"].get("demos_per_task")),
        finetune_seed=saved.get("finetune_seed"),
        ppo_scenes=tuple(saved.get("ppo_scenes", PPO_SCENES)),
        bc_budgets=tuple(saved["bc_budgets"]),
        task_episodes=saved["task_episodes"],
        eval_sequences=saved["eval_sequences"],
        eval_seeds=tuple(saved["eval_seeds"]),
        eval_max_steps=saved["eval_max_steps"],
    )
    names = step_names(preset)
    stamps = {n: json.loads(p.read_text()) for n in names if (p := root / "stages" / f"{n}.json").exists()}
    r = types.SimpleNamespace(
        results={n: st["result"] for n, st in stamps.items()},
        wall={n: st["wall_s"] for n, st in stamps.items()},
        devices={n: st.get("device", "not recorded") for n, st in stamps.items()},
        spans={
            n: (st["started_unix"], st["finished_unix"]) for n, st in stamps.items() if "started_unix" in st
        },
        skipped=[],
    )
    ppo_paths = {f"ppo-{a}-{b}": root / "ppo" / f"{a}-{b}" for a, b in PPO_RUNS}
    ppo_paths = {n: p for n, p in ppo_paths.items() if n in stamps}
    evals = {n[len("eval-") :]: r.results[n] for n in names if n.startswith("eval-") and n in stamps}
    tasks = {n[len("tasks-") :]: r.results[n] for n in names if n.startswith("tasks-") and n in stamps}
    # a run split over calls may have used several machines: each stamp names its own
    summary = _summary(
        saved["preset"], preset, r, root, evals, tasks, ppo_paths, sum(r.wall.values()), _machines(r.devices),
        FROM_STAMPS,
    )  # fmt: skip
    summary["missing"] = [n for n in names if n not in stamps]
    try:
        from rftf_jax import plots

        summary["figures"] = plots.plot_run(root)
    except ImportError:
        summary["figures"] = []
    _write_json(root / "summary.json", summary)
    (root / "summary.md").write_text(render_markdown(summary))
    if progress:
        print(render_markdown(summary))
    return summary


def _num_startable() -> int:
    from rftf_jax.tasks import symbolic

    return int(np.asarray(symbolic.initial_applicability_table()).any(axis=0).sum())


def _embedding_table():
    from rftf_jax.tasks import instructions

    return instructions.embedding_table()


def _value_examples(params, ds, scorer, n: int) -> list[dict]:
    """Per-episode min-max normalised values of the first n successful episodes (any split)."""
    from rftf_jax import plots
    from rftf_jax.tasks import symbolic

    out = []
    for i in np.flatnonzero(np.asarray(ds.success))[:n]:
        ep = ds.episode(int(i), with_actions=False)
        v = plots.normalized(scorer(params, ep, int(ds.phrasing_ids[i])))
        out.append(
            {
                "episode": int(i),
                "task": symbolic.TASK_NAMES[int(ds.task_ids[i])],
                "values": [round(float(x), 4) for x in v],
            }
        )
    return out


def _summary(name, preset, r: Runner, root: Path, evals, tasks, ppo_paths, wall, device, backend) -> dict:
    curves = {}
    for n, path in ppo_paths.items():
        rows = checkpoint.read_log(checkpoint.run_log(path))
        # iteration_s: a resumed run's stamp times only its last process, its iterations' sum all of
        # them (trim_log keeps one row per iteration); logs before it have none
        keys = ("episodes", "success_rate", "kl", "mean_reward", "iteration_s")
        curves[n] = [{k: row[k] for k in keys if k in row} for row in rows]
    value_rows = checkpoint.read_log(checkpoint.run_log(root / "value"))
    demos_res = {k: r.results[k] for k in ("demos-ABC", "demos-D") if k in r.results}
    return {
        "preset": name,
        "device": device,
        "backend": backend,
        "wall_s_total": round(wall, 1),
        # where every step has its times: how long some step was running (the steps' sum overcounts
        # when workers overlap), and from the first step's start to the last one's end
        **_busy_span(r.spans, r.wall),
        "wall_s": r.wall,
        "step_devices": {k: r.devices[k] for k in r.wall if k in r.devices},
        "skipped": r.skipped,
        "demos": {
            k: {f: v.get(f) for f in ("episodes", "steps", "expert_success", "impl")}
            for k, v in demos_res.items()
        },
        "bc": {k: r.results[k]["metrics"] for k in r.results if k == "bc" or k.startswith("bc-k")},
        # the base's demonstration budget (None: every demonstration), for the tables' labels
        "base_demos_per_task": preset.bc.demos_per_task,
        # None: fine-tuning took the run's seed, as every stage does
        "finetune_seed": preset.finetune_seed,
        "ppo_scenes": list(preset.ppo_scenes),
        "value": {"epochs": value_rows, "check": r.results.get("value-check")},
        "finetune": {n: r.results[n] for n in ppo_paths if n in r.results} | {"curves": curves},
        "eval": {
            "scene": EVAL_SCENE,
            "sequences": preset.eval_sequences,
            "seeds": list(preset.eval_seeds),
            "max_steps": preset.eval_max_steps,
            "policies": {k: _without(v, "chain_lengths") for k, v in evals.items()},
        },
        "single_task": {k: _without(v, "success") for k, v in tasks.items()},
        "paired": {
            "avg_len": _paired(
                {k: v.get("chain_lengths") for k, v in evals.items()}, replicas=len(preset.eval_seeds)
            ),
            "single_task_D": _paired({p: tasks.get(_task_key(p), {}).get("success") for p in _POLICIES}),
        },
    }


def _busy_span(spans: dict[str, tuple[float, float]], wall: dict[str, float]) -> dict:
    if not wall or any(n not in spans for n in wall):
        return {}
    intervals = [spans[n] for n in wall]
    first, last = min(a for a, _ in intervals), max(b for _, b in intervals)
    return {"wall_s_busy": round(busy_seconds(intervals), 1), "wall_s_span": round(last - first, 1)}


def _machines(devices: dict[str, str]) -> str:
    """The machines a run's steps ran on, as the summary names them ("" for none)."""
    return " / ".join(sorted(set(devices.values())))


def _without(res: dict, key: str) -> dict:
    return {k: v for k, v in res.items() if k != key}


def _task_key(policy: str) -> str:
    """A policy's single-task evaluation in D (`tasks-<key>` step) by its chain evaluation's name."""
    return "bc-all-D" if policy == "base" else f"{policy}-D"


def comparisons() -> list[tuple[str, str]]:
    """The pairs the paper's claims compare: each fine-tuned policy against the base, dense against
    sparse in each setting (Table 3), adaptation in D against generalisation in ABC (Table 2)."""
    runs = [f"ppo-{s}-{r}" for s, r in PPO_RUNS]
    return (
        [(n, "base") for n in runs]
        + [(f"ppo-{s}-dense", f"ppo-{s}-sparse") for s in ("ABC", "D")]
        + [(f"ppo-D-{r}", f"ppo-ABC-{r}") for r in ("dense", "sparse")]
    )


_POLICIES = ["base"] + [f"ppo-{s}-{r}" for s, r in PPO_RUNS]


def _paired(items: dict[str, list | None], replicas: int = 1) -> dict:
    """Mean and standard error of the per-item differences a - b for each of `comparisons()` whose
    two policies were scored on the same items ([replicas * N] each, replica-major); stamps made
    before the per-item lists were kept have none and give no entry. The replicas of an item (the
    evaluation seeds of one CALVIN sequence) are averaged first: they share the sequence, so the
    error is over the N items, and n counts those."""
    out = {}
    for a, b in comparisons():
        xa, xb = items.get(a), items.get(b)
        if xa is None or xb is None or len(xa) != len(xb) or len(xa) < 2 * replicas:
            continue
        d = (np.asarray(xa, float) - np.asarray(xb, float)).reshape(replicas, -1).mean(0)
        out[f"{a} - {b}"] = {
            "mean": float(d.mean()),
            "se": float(d.std(ddof=1) / np.sqrt(d.size)),
            "n": int(d.size),
        }
    return out


def _row(label: str, res: dict | None) -> str:
    if res is None:  # a partial report (`report`): the step has not run
        return f"| {label} | " + " | ".join(["not run"] * len(LEVELS)) + " |"
    cells = [f"{res[k]['mean']:.3f} ± {res[k]['std']:.3f}" for k in LEVELS]
    return f"| {label} | " + " | ".join(cells) + " |"


def render_markdown(s: dict) -> str:
    """The summary as the paper's three tables plus the value model, fine-tuning and timing."""
    ev = s["eval"]["policies"]
    head = "| | L1 | L2 | L3 | L4 | L5 | Avg. Len. |\n|---|---|---|---|---|---|---|"
    budget = s.get("base_demos_per_task")
    base_data = "ABC" if budget is None else f"ABC, {budget} demonstrations a task"
    n, seeds = s["eval"]["sequences"], len(s["eval"]["seeds"])
    lines = [
        f"# RFTF protocol, preset `{s['preset']}`",
        "",
        f"Device: {s['device']} ({s['backend']}); total wall-clock {s['wall_s_total']:.0f} s"
        + (f" (skipped, done before: {', '.join(s['skipped'])})" if s["skipped"] else "")
        + (
            f"; the steps' sum {sum(s['wall_s'].values()):.0f} s, some step running for "
            f"{s['wall_s_busy']:.0f} s of the {s['wall_s_span']:.0f} s from the first one's start to the "
            "last one's end"
            if "wall_s_busy" in s
            else ""
        )
        + ".",
    ]
    if s.get("missing"):
        lines += [
            "",
            f"**Partial report: {len(s['missing'])} steps not run yet** ({', '.join(s['missing'])}); "
            "their rows read 'not run'.",
            "",
        ]
    lines += [
        f"Evaluation: {n} CALVIN chains in scene {s['eval']['scene']}, {s['eval']['max_steps']} steps per "
        f"subtask, evaluation phrasings; mean ± std over {seeds} evaluation seeds (one training run each"
        + (f"; fine-tuning seed {s['finetune_seed']}" if s.get("finetune_seed") is not None else "")
        + ")."
        + (
            f" Fine-tuned in {' and '.join(s['ppo_scenes'])} only: the other setting's rows read 'not run'."
            if len(s.get("ppo_scenes", PPO_SCENES)) < len(PPO_SCENES)
            else ""
        ),
        "",
        "## Table 1: generalisation (fine-tuned in A, B, C; evaluated in D)",
        "",
        head,
        _row(f"base policy (BC on {base_data})", ev.get("base")),
        _row("RFTF (ABC)", ev.get("ppo-ABC-dense")),
        "",
        "## Table 2: adaptation (evaluated in D)",
        "",
        head,
        _row("no fine-tuning", ev.get("base")),
        _row("RFTF in ABC", ev.get("ppo-ABC-dense")),
        _row("RFTF in D", ev.get("ppo-D-dense")),
        "",
        "## Table 3: temporal-feedback (dense) vs sparse success reward",
        "",
        head,
        _row("ABC, sparse", ev.get("ppo-ABC-sparse")),
        _row("ABC, RFTF", ev.get("ppo-ABC-dense")),
        _row("D, sparse", ev.get("ppo-D-sparse")),
        _row("D, RFTF", ev.get("ppo-D-dense")),
        "",
    ]
    paired = s.get("paired", {})
    if paired.get("avg_len") or paired.get("single_task_D"):

        def cell(r: dict | None, ran: bool) -> str:
            if r:
                return f"{r['mean']:+.3f} ± {r['se']:.3f} ({r['n']})"
            return "no per-item data (older stamps)" if ran else "not run"

        lines += [
            "## Paired differences",
            "",
            "Each pair of policies ran the same chains (and the same single-task episodes): mean ± standard",
            "error of the per-chain difference (averaged over the evaluation seeds, which replay the same",
            "sequences) and of the per-episode difference, and how many; one training run each.",
            "",
            "| comparison | Avg. Len. | single-task success in D |",
            "|---|---|---|",
        ]
        for a, b in comparisons():
            k = f"{a} - {b}"
            chains = cell(paired["avg_len"].get(k), bool(ev.get(a) and ev.get(b)))
            single = cell(
                paired["single_task_D"].get(k),
                bool(s["single_task"].get(_task_key(a)) and s["single_task"].get(_task_key(b))),
            )
            lines.append(f"| {k} | {chains} | {single} |")
        lines.append("")
    lines += ["## Value model", ""]
    if s["value"]["epochs"]:
        lines += ["| epoch | val ordering accuracy (ABC) | val Spearman |", "|---|---|---|"]
        lines += [
            f"| {e['epoch']} | {e['ordering_accuracy']:.3f} | {e['spearman']:.3f} |"
            for e in s["value"]["epochs"]
        ]
    else:  # a run started from another's value model (FROM=) without its training log
        lines.append("No per-epoch log (value.metrics.jsonl) in this run's directory.")
    chk = s["value"]["check"]
    if chk:
        lines += [
            "",
            f"Final model: ordering accuracy {chk['ABC-val']['ordering_accuracy']:.3f} on ABC validation "
            f"({chk['ABC-val']['episodes']} episodes), {chk['D']['ordering_accuracy']:.3f} on scene D "
            f"demonstrations ({chk['D']['episodes']} episodes, never trained on).",
        ]
    lines += [
        "",
        "## Fine-tuning",
        "",
        "Success is the sampled policy's on each iteration's new setups, which every run draws alike from",
        "its seed: iterations differ by their setups as much as by the policy (an unchanged policy rises",
        "as much, docs/results.md, session 29); the single-task and chain evaluations compare policies.",
        "",
        "The step's wall-clock is its last process's (a run resumed in a later call counts only that",
        "part); the iterations' time adds every iteration's logged seconds, the first one's compile",
        "included, and episodes/s divides the episodes by it.",
        "",
        "| run | episodes | step wall (s) | iterations' time (s) | episodes/s | success at first / last"
        " iteration | last KL |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in (f"ppo-{a}-{b}" for a, b in PPO_RUNS):
        curve = s["finetune"]["curves"].get(name) or []
        res = s["finetune"].get(name)
        if curve and res:
            its = sum(row["iteration_s"] for row in curve) if all("iteration_s" in r for r in curve) else None
            timed = f"{its:.1f} | {res['episodes'] / its:.1f}" if its else "- | -"
            lines.append(
                f"| {name} | {res['episodes']} | {res['wall_s']} | {timed} | "
                f"{curve[0]['success_rate']:.3f} / {curve[-1]['success_rate']:.3f} | {curve[-1]['kl']:.4f} |"
            )
    if s["single_task"]:
        lines += ["", "## Single-task success (mean over tasks)", ""]
        if budget is not None:  # the step names say "all" for the base whatever its budget
            lines += [f"bc-all is the base policy, trained on {budget} demonstrations a task.", ""]
        lines += ["| policy | scenes | phrasings | success |", "|---|---|---|---|"]
        for k, v in s["single_task"].items():
            lines.append(f"| {k} | {v['scenes']} | {v['phrasings']} | {v['mean_task_success']:.3f} |")
    lines += ["", "## Demonstrations", ""]
    for k, v in s["demos"].items():
        lines.append(
            f"- {k}: {v['episodes']} episodes, {v['steps']} steps, expert success {v['expert_success']:.3f}"
        )
    if s.get("figures"):
        lines += ["", "## Figures", ""] + [f"![{Path(f).stem}]({f})" for f in s["figures"]]
    lines += ["", "## Wall-clock per step (s)", ""]
    devices = s.get("step_devices", {})
    mixed = len(set(devices.values())) > 1  # a run continued from another's steps (FROM=) or machine
    lines += ["| step | wall (s) | device |" if mixed else "| step | wall (s) |"]
    lines += ["|---|---|---|" if mixed else "|---|---|"]
    lines += [
        f"| {k} | {v} |" + (f" {devices.get(k, 'not recorded')} |" if mixed else "")
        for k, v in s["wall_s"].items()
    ]
    return "\n".join(lines) + "\n"
