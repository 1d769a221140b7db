"""Regenerates CALVIN's 1000 evaluation chains (rftf_jax.tasks.chains.generate_eval_sequences, ~10 s)
and writes the shipped rftf_jax/tasks/data/eval_sequences_1000.npz, or the path given. Needed only
after a change to the symbolic state keys, task names or the generator; tests/test_chains.py fails
until the shipped file matches the generator again."""

import sys
from pathlib import Path

from rftf_jax.tasks import chains

if __name__ == "__main__":
    print(chains.write_shipped(Path(sys.argv[1]) if len(sys.argv) > 1 else chains.SHIPPED_PATH))
