"""Policy and value model: our small stand-in for GR-MG / Seer, with the same anatomy.

    tokens  = encoders(instruction, robot_obs, scene_obs, layout)         # [B, 1 + T H, D]
    feats   = backbone([tokens, query tokens])                             # pre-LN transformer
    policy  : action tokens -> action head -> mean [B, 6] (tanh, in [-1, 1]), log_std [B, 6]
              (squashed into [log_std_min, log_std_max]), gripper_logit [B]
    value   : value tokens  -> value head  -> value [B]

Per frame (H frames of history, oldest first, the last one is the current step) the encoders
make six tokens: robot state, fixtures (slider, drawer, button, switch, lightbulb, LED), one per
block (red, blue, pink) and one for the layout (the four handle positions; with
`ModelConfig.handle_tokens` one per handle, T = 9 tokens a frame instead of 6); the instruction
embedding adds one token. With `ModelConfig.ee_relative` (the default) the block and layout tokens
also see their positions relative to the tcp. Angles (the tcp euler robot_obs[3:6] and each block's euler
scene_obs[6+6k+3 : 6+6k+6]) enter as (sin, cos), so a roll near +-pi, which wraps, is a smooth
input. Each token gets a learned token-type embedding and, for per-frame tokens, a learned frame
embedding.

Attention mask: context tokens attend only to context tokens, query tokens (action or value)
attend to everything. So the context features do not depend on which head reads them, and a
value model initialised from the policy computes exactly the policy's context features.

Parameters are a plain nested dict with four top-level groups, so freezing and copying are a
filter on the first key::

    policy params: {"encoders", "backbone", "action": {"tokens", "head"}}
    value params:  {"encoders", "backbone", "value":  {"tokens", "head"}}

Why Flax linen and not NNX: the params of linen are plain nested dicts from the first line on
(``module.init`` returns one), which is exactly the pure pytree the fine-tuning loop carries
through ``jax.jit`` / ``lax.scan`` and the layout Orbax saves; the four groups are four separate
modules applied one after the other, so there is no ``nnx.split`` / ``nnx.merge`` and no
``nnx.State`` to convert to and from pure dicts, and the apply functions are plain
``f(params, inputs)``. The modules hold no state other than params (no dropout, no batch norm),
so nothing is lost. Linen's API is unchanged between flax 0.12.8 and 0.12.10.

Freezing: differentiate only the trainable groups (style.md) and, as the second guard, build the
optimiser with `freeze_optimizer`. NOTE: ``optax.masked(tx, mask)`` alone does NOT freeze: it
passes the raw gradient of masked-out leaves through unchanged, so ``optax.apply_updates``
would still move them by the gradient. `freeze_optimizer` zeroes them explicitly.

The apply functions take the `ModelConfig` the params were made with (default `ModelConfig()`);
shape-bearing fields are checked against the params (`check_params`), the others
(``log_std_min``/``log_std_max``/``log_std_init``) are not visible in the params, so pass the
same config everywhere (it is saved with the checkpoint).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from rftf_jax.distributions import ARM_DIMS

Array = jax.Array
Params = dict[str, Any]

INSTRUCTION_DIM = 384
ROBOT_OBS_DIM = 15
SCENE_OBS_DIM = 24
LAYOUT_DIM = 12
NUM_HANDLES = LAYOUT_DIM // 3  # drawer handle, slider handle, button, switch handle (x, y, z each)
NUM_BLOCKS = 3
NUM_FIXTURES = 6  # slider, drawer, button, switch, lightbulb, LED: scene_obs[0:6]
BLOCK_FEATURES = 9  # per block: pos (3), sin/cos euler (6); `block_features`
# Metres -> input units of the tcp-relative positions: a grasp needs ~1 cm, which becomes 0.1.
REL_SCALE = 10.0

GROUPS: tuple[str, ...] = ("encoders", "backbone", "action", "value")
# Token types (the learned type embedding of each token): the instruction, then a frame's tokens in
# order (robot, fixtures, the blocks, the layout or one per handle); `ModelConfig.tokens_per_frame`.
_INSTR, _ROBOT = 0, 1


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Model sizes. Defaults are a small model for one GPU; `tiny` is for CPU tests.

    Attributes:
      width: token width D.
      num_layers: transformer blocks.
      num_heads: attention heads (width % num_heads == 0).
      mlp_ratio: MLP hidden width = mlp_ratio * width.
      history: H, frames of history per input (the last is the current one).
      num_action_tokens: learned query tokens read by the action head.
      num_value_tokens: learned query tokens read by the value head.
      log_std_min, log_std_max: range of the arm log-std (a smooth squash, see `ActionHead`).
      log_std_init: log-std at initialisation (head output near zero).
      ee_relative: also give each block token and the layout token the positions relative to the
        tcp, scaled by `REL_SCALE` (see `Encoders`). Checkpoints saved before this field existed
        load with False (`from_dict`).
      absolute_xy: show the network where things are on the table (x, y of the tcp, the blocks and
        the fixture handles). False zeroes those inputs, so that only the tcp-relative positions
        (needs `ee_relative`) and heights remain: a policy that cannot see where the desk's fixtures
        sit cannot learn their places in the training layouts, which is how an ABC policy misses
        them in D. Same parameter shapes either way.
      joint_angles: show the arm's joint angles (robot_obs[7:14]); they also give the tcp's place
        away. False zeroes them.
      handle_tokens: one token per fixture handle (the four of the layout, one shared Dense, told
        apart by their type embeddings) instead of one token for all four. A scene whose handles
        each sit where some training scene has them, in a combination none has (CALVIN's D against
        A, B, C), then gives tokens seen in training, where the single token is a new input.
        Different parameter shapes (`check_params`); checkpoints saved before the field load False.
        On the CPU, BC in ABC scored in D on three fixture tasks: 0.82 against 0.29 over two seeds
        (docs/results.md, session 27); the `paper-handles` preset.
    """

    width: int = 128
    num_layers: int = 4
    num_heads: int = 4
    mlp_ratio: int = 4
    history: int = 1
    num_action_tokens: int = 2
    num_value_tokens: int = 1
    log_std_min: float = -5.0
    log_std_max: float = 1.0
    log_std_init: float = -1.0
    ee_relative: bool = True
    absolute_xy: bool = True
    joint_angles: bool = True
    handle_tokens: bool = False

    @property
    def tokens_per_frame(self) -> int:
        """Context tokens per frame: robot, fixtures, one per block, the layout (or one per handle)."""
        return 2 + NUM_BLOCKS + (NUM_HANDLES if self.handle_tokens else 1)

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} is not a multiple of num_heads {self.num_heads}")
        if not self.log_std_min < self.log_std_init < self.log_std_max:
            raise ValueError("need log_std_min < log_std_init < log_std_max")
        for name in ("width", "num_layers", "num_heads", "mlp_ratio", "history"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.num_action_tokens < 1 or self.num_value_tokens < 1:
            raise ValueError("need at least one action token and one value token")
        if not (self.absolute_xy or self.ee_relative):
            raise ValueError("absolute_xy=False needs ee_relative (the network would see no positions)")

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """The config saved in a checkpoint's config.json (JSON lists back to tuples; unknown keys
        dropped). A config without `ee_relative` predates it: those params were made without."""
        names = {f.name for f in dataclasses.fields(cls)}
        d = {"ee_relative": False, **d}
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in names})

    @classmethod
    def tiny(cls, **overrides) -> ModelConfig:
        """A CPU-test size: width 32, 2 layers, 2 heads."""
        return cls(**{"width": 32, "num_layers": 2, "num_heads": 2, "mlp_ratio": 2, **overrides})


@struct.dataclass
class PolicyInput:
    """A batch of model inputs.

    Attributes:
      instruction: [B, 384] float32 sentence embedding (a row of `tasks.instructions.embedding_table`).
      robot_obs: [B, H, 15] tcp pos (3), tcp euler (3), gripper width, arm joints (7), last gripper.
      scene_obs: [B, H, 24] fixtures (6), then red, blue, pink block each pos (3) + euler (3).
      layout: [B, H, 12] world positions of the four handles.

    Frames are in time order; index H-1 is the current step. Use `single_frame` for H = 1.
    """

    instruction: Array
    robot_obs: Array
    scene_obs: Array
    layout: Array

    @classmethod
    def single_frame(cls, instruction: Array, robot_obs: Array, scene_obs: Array, layout: Array):
        """From per-step arrays [B, 384], [B, 15], [B, 24], [B, 12] (adds H = 1)."""
        return cls(instruction, robot_obs[:, None], scene_obs[:, None], layout[:, None])

    @classmethod
    def flatten_frames(cls, instruction: Array, robot_obs: Array, scene_obs: Array, layout: Array):
        """B sequences of T frames -> B*T single-frame inputs: instruction [B, 384] (repeated over each
        sequence's frames), obs fields [B, T, d]."""
        b, t = robot_obs.shape[:2]
        flat = lambda x: x.reshape(b * t, 1, x.shape[-1])
        return cls(jnp.repeat(instruction, t, axis=0), flat(robot_obs), flat(scene_obs), flat(layout))

    @property
    def batch_size(self) -> int:
        return self.instruction.shape[0]

    @property
    def history(self) -> int:
        return self.robot_obs.shape[1]

    def check(self) -> None:
        """chex-asserts the shapes (trace-time, free under jit)."""
        b, h = self.robot_obs.shape[:2]
        chex.assert_shape(self.instruction, (b, INSTRUCTION_DIM))
        chex.assert_shape(self.robot_obs, (b, h, ROBOT_OBS_DIM))
        chex.assert_shape(self.scene_obs, (b, h, SCENE_OBS_DIM))
        chex.assert_shape(self.layout, (b, h, LAYOUT_DIM))


def dummy_input(cfg: ModelConfig, batch_size: int = 1) -> PolicyInput:
    """Zeros of the right shapes (for init and tests)."""
    h = cfg.history
    z = lambda *s: jnp.zeros((batch_size, *s), jnp.float32)
    return PolicyInput(z(INSTRUCTION_DIM), z(h, ROBOT_OBS_DIM), z(h, SCENE_OBS_DIM), z(h, LAYOUT_DIM))


def _sincos(angles: Array) -> Array:
    """[..., k] -> [..., 2k]: (sin, cos) of each angle."""
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def robot_features(robot_obs: Array) -> Array:
    """[..., 15] -> [..., 18]: pos (3), sin/cos euler (6), gripper width, joints (7), last gripper."""
    return jnp.concatenate([robot_obs[..., :3], _sincos(robot_obs[..., 3:6]), robot_obs[..., 6:]], axis=-1)


def block_features(scene_obs: Array) -> Array:
    """[..., 24] -> [..., 3, 9]: per block pos (3) and sin/cos euler (6)."""
    blocks = scene_obs[..., NUM_FIXTURES:].reshape(*scene_obs.shape[:-1], NUM_BLOCKS, 6)
    return jnp.concatenate([blocks[..., :3], _sincos(blocks[..., 3:])], axis=-1)


# 1 where an input stays with `absolute_xy=False`: robot features (pos, sin/cos euler, width, joints,
# last gripper) lose the tcp's x, y; blocks (pos, sin/cos euler) and the four handles of the layout
# (x, y, z each) lose x, y. With `joint_angles=False` the robot features lose the joints.
_ROBOT_XY_MASK = np.asarray([0, 0] + [1] * 16, np.float32)
_ROBOT_JOINT_MASK = np.asarray([1] * 10 + [0] * 7 + [1], np.float32)
_BLOCK_XY_MASK = np.asarray([0, 0, 1] + [1] * 6, np.float32)
_HANDLE_XY_MASK = np.asarray([0, 0, 1], np.float32)


def relative_positions(points: Array, robot_obs: Array) -> Array:
    """points [..., K, 3], robot_obs [..., 15] -> [..., K, 3]: (point - tcp) * REL_SCALE."""
    return (points - robot_obs[..., None, :3]) * REL_SCALE


class Encoders(nn.Module):
    """PolicyInput -> context tokens [B, 1 + T H, D] (instruction first, then frame by frame; T =
    `ModelConfig.tokens_per_frame`, 6, or 9 with `handle_tokens`)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x: PolicyInput) -> Array:
        d, h = self.cfg.width, self.cfg.history
        b = x.batch_size
        instr = nn.Dense(d, name="instruction")(x.instruction)[:, None]  # [B, 1, D]
        robot_in = robot_features(x.robot_obs)  # [B, H, 18]
        block_feats = block_features(x.scene_obs)  # [B, H, 3, 9]
        handles = x.layout.reshape(*x.layout.shape[:-1], NUM_HANDLES, 3)  # [B, H, 4, 3]
        block_in, handle_in = block_feats, handles
        if not self.cfg.joint_angles:
            robot_in = robot_in * _ROBOT_JOINT_MASK
        if not self.cfg.absolute_xy:  # the relative positions below still come from the full inputs
            robot_in = robot_in * _ROBOT_XY_MASK
            block_in = block_in * _BLOCK_XY_MASK
            handle_in = handle_in * _HANDLE_XY_MASK
        robot = nn.Dense(d, name="robot")(robot_in)  # [B, H, D]
        fixtures = nn.Dense(d, name="fixtures")(x.scene_obs[..., :NUM_FIXTURES])  # [B, H, D]
        handle_rel = None
        if self.cfg.ee_relative:
            # A grasp needs the block's offset from the tcp to about a centimetre; from absolute
            # positions the network would have to subtract two tokens' features across attention.
            block_in = jnp.concatenate([block_in, relative_positions(block_feats[..., :3], x.robot_obs)], -1)
            handle_rel = relative_positions(handles, x.robot_obs)  # [B, H, 4, 3]
        blocks = nn.Dense(d, name="block")(block_in)  # [B, H, 3, D], shared
        if self.cfg.handle_tokens:
            per_handle = handle_in if handle_rel is None else jnp.concatenate([handle_in, handle_rel], -1)
            layout = nn.Dense(d, name="handle")(per_handle)  # [B, H, 4, D], shared
        else:  # one token: all positions, then all relative positions (the saved checkpoints' order)
            parts = [handle_in] if handle_rel is None else [handle_in, handle_rel]
            layout_in = jnp.concatenate([a.reshape(*a.shape[:-2], LAYOUT_DIM) for a in parts], -1)
            layout = nn.Dense(d, name="layout")(layout_in)[:, :, None]  # [B, H, 1, D]
        frame = jnp.concatenate([robot[:, :, None], fixtures[:, :, None], blocks, layout], axis=2)
        t = self.cfg.tokens_per_frame
        types = self.param("type_embedding", nn.initializers.normal(0.02), (1 + t, d))
        frames = self.param("frame_embedding", nn.initializers.normal(0.02), (h, d))
        frame = frame + types[None, None, _ROBOT:] + frames[None, :, None]  # [B, H, T, D]
        instr = instr + types[_INSTR]
        tokens = jnp.concatenate([instr, frame.reshape(b, h * t, d)], axis=1)
        return nn.LayerNorm(name="norm")(tokens)


class Block(nn.Module):
    """Pre-LN transformer block: x + MHA(LN(x)), then x + MLP(LN(x))."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x: Array, mask: Array) -> Array:
        y = nn.LayerNorm(name="ln_attn")(x)
        y = nn.MultiHeadDotProductAttention(num_heads=self.cfg.num_heads, name="attn")(y, y, mask=mask)
        x = x + y
        y = nn.LayerNorm(name="ln_mlp")(x)
        y = nn.Dense(self.cfg.mlp_ratio * self.cfg.width, name="mlp_in")(y)
        y = nn.Dense(self.cfg.width, name="mlp_out")(nn.gelu(y))
        return x + y


class Backbone(nn.Module):
    """(context [B, N, D], queries [B, Q, D]) -> query features [B, Q, D] (after a final LayerNorm).

    Context tokens attend to context tokens only; queries attend to everything.

    This module defines the backbone's parameters and is the reference for its output; the apply
    functions run the same layers split at the mask (`encode_context`, then `query_features`),
    which skips the work whose result no query reads and lets fine-tuning reuse the context.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, context: Array, queries: Array) -> Array:
        n, q = context.shape[1], queries.shape[1]
        is_query = jnp.arange(n + q) >= n
        mask = (~is_query[None, :]) | is_query[:, None]  # [n+q, n+q], row = attending token
        x = jnp.concatenate([context, queries], axis=1)
        for i in range(self.cfg.num_layers):
            x = Block(self.cfg, name=f"block_{i}")(x, mask[None, None])
        return nn.LayerNorm(name="ln_final")(x[:, n:])


class ActionHead(nn.Module):
    """Action-token features [B, Q, D] -> (mean [B, 6], log_std [B, 6], gripper_logit [B]).

        mean    = tanh(m)
        log_std = lo + (hi - lo) * sigmoid(s + s0),  s0 such that s = 0 gives log_std_init

    The log-std is squashed smoothly into [lo, hi] rather than hard-clipped, so its gradient never
    vanishes exactly. The last layer starts small, so at init mean ~ 0, log_std ~ log_std_init.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, feats: Array) -> tuple[Array, Array, Array]:
        cfg = self.cfg
        y = feats.reshape(feats.shape[0], -1)
        y = nn.gelu(nn.Dense(cfg.width, name="hidden")(y))
        out = nn.Dense(2 * ARM_DIMS + 1, kernel_init=nn.initializers.normal(1e-3), name="out")(y)
        mean = jnp.tanh(out[:, :ARM_DIMS])
        lo, hi = cfg.log_std_min, cfg.log_std_max
        frac = (cfg.log_std_init - lo) / (hi - lo)
        offset = jnp.log(frac / (1.0 - frac))
        log_std = lo + (hi - lo) * jax.nn.sigmoid(out[:, ARM_DIMS : 2 * ARM_DIMS] + offset)
        return mean, log_std, out[:, 2 * ARM_DIMS]


class ValueHead(nn.Module):
    """Value-token features [B, Q, D] -> value [B] (unbounded score)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, feats: Array) -> Array:
        y = feats.reshape(feats.shape[0], -1)
        y = nn.gelu(nn.Dense(self.cfg.width, name="hidden")(y))
        return nn.Dense(1, name="out")(y)[:, 0]


def _query_tokens(key: Array, num: int, width: int) -> Array:
    return 0.02 * jax.random.normal(key, (num, width), jnp.float32)


@struct.dataclass
class Context:
    """What query tokens read of a batch of inputs: each layer's attention keys and values of the
    context tokens, keys and values [B, L, N, heads, width // heads] (L = num_layers, N = 1 + T H
    context tokens). It depends on the encoders and the backbone only, so while those are frozen a
    batch's context serves any action (or value) tokens and heads: fine-tuning computes it once per
    iteration for the policy, the base policy and every PPO minibatch (`encode_context`)."""

    keys: Array
    values: Array


def _layer_norm(p: Params, x: Array) -> Array:
    return nn.LayerNorm().apply({"params": p}, x)


def _heads(p: Params, x: Array) -> Array:
    """[..., D] -> [..., heads, head_dim]: a query, key or value projection of
    `nn.MultiHeadDotProductAttention`."""
    return jnp.einsum("...d,dhk->...hk", x, p["kernel"]) + p["bias"]


def _attention_out(attn: Params, q_in: Array, keys: Array, values: Array) -> Array:
    """x [B, S, D] attending to keys, values [B, K, heads, head_dim] -> [B, S, D] (before the residual)."""
    out = nn.dot_product_attention(_heads(attn["query"], q_in), keys, values)
    return jnp.einsum("...hk,hkd->...d", out, attn["out"]["kernel"]) + attn["out"]["bias"]


def _mlp_residual(p: Params, x: Array) -> Array:
    y = _layer_norm(p["ln_mlp"], x)
    y = nn.gelu(y @ p["mlp_in"]["kernel"] + p["mlp_in"]["bias"])
    return x + y @ p["mlp_out"]["kernel"] + p["mlp_out"]["bias"]


def encode_context(params: Params, x: PolicyInput, cfg: ModelConfig = ModelConfig()) -> Context:
    """The encoders and the backbone on the context tokens alone (needs "encoders", "backbone").

    `Backbone` with its mask, split in two: context tokens attend only to each other, so their
    path through the layers is the same whatever queries follow, and a query needs of it only each
    layer's keys and values (`query_features`). The last layer's MLP on the context is never read.
    """
    x.check()
    check_params(params, cfg, x.history)
    h = Encoders(cfg).apply({"params": params["encoders"]}, x)  # [B, N, D]
    keys, values = [], []
    for i in range(cfg.num_layers):
        p = params["backbone"][f"block_{i}"]
        y = _layer_norm(p["ln_attn"], h)
        k, v = _heads(p["attn"]["key"], y), _heads(p["attn"]["value"], y)
        keys.append(k)
        values.append(v)
        if i + 1 < cfg.num_layers:
            h = _mlp_residual(p, h + _attention_out(p["attn"], y, k, v))
    return Context(jnp.stack(keys, axis=1), jnp.stack(values, axis=1))


def query_features(backbone: Params, ctx: Context, queries: Array, cfg: ModelConfig = ModelConfig()) -> Array:
    """Query tokens [Q, D] through the backbone's layers, each attending to the batch's context
    (`encode_context`) and to the queries -> features [B, Q, D] (after the final LayerNorm), as
    `Backbone` computes them. Only the Q query rows are computed, and without a gradient path into
    the context when `ctx` is held fixed: PPO's minibatch differentiates Q = 2 tokens, not 2 + N."""
    b = ctx.keys.shape[0]
    xq = jnp.broadcast_to(queries[None], (b, *queries.shape))
    for i in range(cfg.num_layers):
        p = backbone[f"block_{i}"]
        y = _layer_norm(p["ln_attn"], xq)
        keys = jnp.concatenate([ctx.keys[:, i], _heads(p["attn"]["key"], y)], axis=1)
        values = jnp.concatenate([ctx.values[:, i], _heads(p["attn"]["value"], y)], axis=1)
        xq = _mlp_residual(p, xq + _attention_out(p["attn"], y, keys, values))
    return _layer_norm(backbone["ln_final"], xq)


def init_policy(key: Array, cfg: ModelConfig = ModelConfig()) -> Params:
    """Fresh policy params {"encoders", "backbone", "action": {"tokens", "head"}} (jitted)."""
    return _init_policy(key, cfg)


@functools.partial(jax.jit, static_argnums=1)
def _init_policy(key: Array, cfg: ModelConfig) -> Params:
    k_enc, k_bb, k_tok, k_head = jax.random.split(key, 4)
    x = dummy_input(cfg)
    enc = Encoders(cfg).init(k_enc, x)["params"]
    context = Encoders(cfg).apply({"params": enc}, x)
    tokens = _query_tokens(k_tok, cfg.num_action_tokens, cfg.width)
    bb = Backbone(cfg).init(k_bb, context, tokens[None])["params"]
    head = ActionHead(cfg).init(k_head, jnp.zeros((1, cfg.num_action_tokens, cfg.width)))["params"]
    return {"encoders": enc, "backbone": bb, "action": {"tokens": tokens, "head": head}}


def init_value_head(key: Array, cfg: ModelConfig = ModelConfig()) -> Params:
    """Fresh value group {"tokens", "head"} (jitted)."""
    return _init_value_head(key, cfg)


@functools.partial(jax.jit, static_argnums=1)
def _init_value_head(key: Array, cfg: ModelConfig) -> Params:
    k_tok, k_head = jax.random.split(key)
    tokens = _query_tokens(k_tok, cfg.num_value_tokens, cfg.width)
    head = ValueHead(cfg).init(k_head, jnp.zeros((1, cfg.num_value_tokens, cfg.width)))["params"]
    return {"tokens": tokens, "head": head}


def init_value_from_policy(key: Array, policy_params: Params, cfg: ModelConfig = ModelConfig()) -> Params:
    """Value params {"encoders", "backbone", "value"}: the policy's encoders and backbone (copied
    into new buffers, so donating one never invalidates the other) and fresh value tokens and head.
    """
    check_params(policy_params, cfg)
    trunk = _copy({"encoders": policy_params["encoders"], "backbone": policy_params["backbone"]})
    return {**trunk, "value": init_value_head(key, cfg)}


@jax.jit
def _copy(tree):
    # An op per leaf, so jit cannot forward the input buffers to the outputs.
    return jax.tree.map(lambda a: a + jnp.zeros((), a.dtype), tree)


def policy_apply(
    params: Params, x: PolicyInput, cfg: ModelConfig = ModelConfig()
) -> tuple[Array, Array, Array]:
    """Policy head outputs for a batch.

    Args:
      params: policy params (needs "encoders", "backbone", "action").
      x: PolicyInput with H = cfg.history.
      cfg: the config the params were made with (static; hashable).

    Returns:
      (mean [B, 6] in [-1, 1], log_std [B, 6] in [log_std_min, log_std_max], gripper_logit [B]);
      feed to `distributions.action_log_prob` / `sample_action` / `deterministic_action`.
    """
    return action_head_apply(params, encode_context(params, x, cfg), cfg)


def action_head_apply(
    params: Params, ctx: Context, cfg: ModelConfig = ModelConfig()
) -> tuple[Array, Array, Array]:
    """`policy_apply` on a batch's context (`encode_context`; needs "backbone", "action"): the
    same outputs, without running the encoders and the context again."""
    feats = query_features(params["backbone"], ctx, params["action"]["tokens"], cfg)
    return ActionHead(cfg).apply({"params": params["action"]["head"]}, feats)


def value_apply(params: Params, x: PolicyInput, cfg: ModelConfig = ModelConfig()) -> Array:
    """Value scores [B] (needs "encoders", "backbone", "value")."""
    feats = query_features(params["backbone"], encode_context(params, x, cfg), params["value"]["tokens"], cfg)
    return ValueHead(cfg).apply({"params": params["value"]["head"]}, feats)


def check_params(params: Params, cfg: ModelConfig, history: int | None = None) -> None:
    """Raise ValueError when params were not made with cfg's sizes (trace-time, free under jit)."""
    width = params["encoders"]["frame_embedding"].shape[1]
    h = params["encoders"]["frame_embedding"].shape[0]
    layers = sum(k.startswith("block_") for k in params["backbone"])
    rel = params["encoders"]["block"]["kernel"].shape[0] > BLOCK_FEATURES
    handle_tokens = "handle" in params["encoders"]
    got = {
        "width": width,
        "history": h,
        "num_layers": layers,
        "ee_relative": rel,
        "handle_tokens": handle_tokens,
    }
    want = {
        "width": cfg.width,
        "history": cfg.history,
        "num_layers": cfg.num_layers,
        "ee_relative": cfg.ee_relative,
        "handle_tokens": cfg.handle_tokens,
    }
    if got != want:
        raise ValueError(f"params do not match ModelConfig: params have {got}, config says {want}")
    if history is not None and history != cfg.history:
        raise ValueError(f"input has {history} frames of history, the model takes {cfg.history}")


def trainable_mask(params: Params, groups: Sequence[str] = ("action",)) -> Params:
    """Pytree of bools like params: True for leaves in the top-level `groups`.

    For ``optax.masked`` / ``optax.multi_transform`` (but see `freeze_optimizer`: masked alone
    does not freeze).
    """
    unknown = set(groups) - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown parameter groups {sorted(unknown)}; known: {GROUPS}")
    return {k: jax.tree.map(lambda _, t=k in groups: t, v) for k, v in params.items()}


def freeze_optimizer(tx: optax.GradientTransformation, params: Params, groups: Sequence[str] = ("action",)):
    """``tx`` on the leaves of `groups`, exact zero updates elsewhere (frozen).

        optax.multi_transform({"trainable": tx, "frozen": optax.set_to_zero()}, labels)

    The optimiser state holds moments only for the trainable leaves.
    """
    mask = trainable_mask(params, groups)
    labels = jax.tree.map(lambda t: "trainable" if t else "frozen", mask)
    return optax.multi_transform({"trainable": tx, "frozen": optax.set_to_zero()}, labels)


def split_trainable(params: Params, groups: Sequence[str] = ("action",)) -> tuple[Params, Params]:
    """(trainable, frozen) sub-dicts by top-level group; ``{**frozen, **trainable}`` is params.

    Differentiate a loss w.r.t. the first only: ``jax.grad(lambda t: loss({**frozen, **t}))(trainable)``.
    """
    trainable_mask(params, groups)  # validates the names
    return (
        {k: v for k, v in params.items() if k in groups},
        {k: v for k, v in params.items() if k not in groups},
    )
