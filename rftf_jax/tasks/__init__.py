"""CALVIN's 34 tasks: names, success rules, symbolic state, evaluation chains, instructions."""

from rftf_jax.tasks.chains import eval_sequences, eval_sequences_arrays
from rftf_jax.tasks.rules import achieved, success, symbolic_state
from rftf_jax.tasks.symbolic import (
    NUM_TASKS,
    STATE_KEYS,
    STATE_VALUES,
    TASK_CATEGORY,
    TASK_NAMES,
    applicable,
    apply_task,
    decode_state,
    encode_state,
    initial_state_codes,
    initial_states,
    sample_task_pairs,
)

__all__ = [
    "NUM_TASKS",
    "STATE_KEYS",
    "STATE_VALUES",
    "TASK_CATEGORY",
    "TASK_NAMES",
    "achieved",
    "applicable",
    "apply_task",
    "decode_state",
    "encode_state",
    "eval_sequences",
    "eval_sequences_arrays",
    "initial_state_codes",
    "initial_states",
    "sample_task_pairs",
    "success",
    "symbolic_state",
]
