"""The GPU machine's shell scripts (scripts/, bench/): they parse, and gpu_ft_seeds.sh's job loop,
run here against a stand-in for scripts/gpu_paper.sh (no simulation)."""

import io
import shutil
import subprocess
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted([*ROOT.glob("scripts/*.sh"), *ROOT.glob("bench/*.sh")])


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_script_parses(script):
    out = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


# Stands in for scripts/gpu_paper.sh: logs its settings, writes a state file, and ends as it does
# ("exit CODE after N s"), cut (124) for seed 2 while runs/cut-seed2 exists.
STUB = """echo "$FT_SEED $PPO_SCENES $RES $FROM $WORKERS $BUDGET" >> runs/calls
echo state > "$OUT/paper_state.tar.partaa" && echo log > "$OUT/paper.log"
if [ "$FT_SEED" = 2 ] && [ -f runs/cut-seed2 ]; then echo "exit 124 after 9 s"
else echo "exit 0 after 1 s"; fi
"""


def test_gpu_ft_seeds_skips_finished_jobs_resumes_the_cut_one_and_bundles_the_logs(tmp_path):
    (tmp_path / "scripts").mkdir()
    shutil.copy(ROOT / "scripts" / "gpu_ft_seeds.sh", tmp_path / "scripts")
    (tmp_path / "scripts" / "gpu_paper.sh").write_text(STUB)
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "cut-seed2").touch()

    def call(budget=500, min_left=90):
        out = tmp_path / f"out{len(list(tmp_path.glob('out*')))}"
        out.mkdir()
        env = {"PATH": "/usr/bin:/bin", "OUT": str(out), "JOBS": "1:D 2:D 1:ABC,D", "BUDGET": str(budget)}
        env |= {"MIN_LEFT": str(min_left), "PRESET": "paper-k20", "FROM": "runs/paper-k20"}
        res = subprocess.run(
            ["bash", "scripts/gpu_ft_seeds.sh"], cwd=tmp_path, env=env, capture_output=True, text=True
        )
        assert res.returncode == 0, res.stderr
        parts = sorted(out.glob("calls.tar.part*"))
        assert [p.name for p in out.iterdir()] == [p.name for p in parts]  # one bundle, nothing else
        with tarfile.open(fileobj=io.BytesIO(b"".join(p.read_bytes() for p in parts))) as tar:
            names = set(tar.getnames())
        return res.stdout, names

    stdout, names = call()
    # every job ran, seed 2's cut; each job's logs and state came back in the bundle
    assert "s1-D: exit 0" in stdout and "s2-D: exit 124" in stdout and "s1-ABCD: exit 0" in stdout
    assert {"jobs/s1-D/gpu_paper.out", "jobs/s2-D/paper_state.tar.partaa", "jobs/s1-ABCD/paper.log"} <= names
    calls = (tmp_path / "runs" / "calls").read_text().splitlines()
    assert [c.split()[:4] for c in calls] == [
        ["1", "D", "runs/k20-ft1", "runs/paper-k20"],
        ["2", "D", "runs/k20-ft2", "runs/paper-k20"],
        ["1", "ABC,D", "runs/k20-ft1", "runs/paper-k20"],
    ]
    assert all(c.split()[4] == "2" and int(c.split()[5]) <= 500 for c in calls)  # two workers, the budget
    # the next call: the finished jobs are skipped, the cut one runs again
    (tmp_path / "runs" / "cut-seed2").unlink()
    stdout, names = call()
    assert "s1-D: finished in an earlier call" in stdout and "s1-ABCD: finished in an earlier call" in stdout
    assert "s2-D: exit 0" in stdout
    assert {n for n in names if n.endswith(".out")} == {"jobs/s2-D/gpu_paper.out"}  # only what ran
    assert len((tmp_path / "runs" / "calls").read_text().splitlines()) == 4
    # no job starts with less than MIN_LEFT seconds left
    (tmp_path / "runs" / "done-s2-D").unlink()
    stdout, _ = call(budget=50, min_left=60)
    assert "s2-D: not started" in stdout and len((tmp_path / "runs" / "calls").read_text().splitlines()) == 4
