"""The playtable environment: `make_env(scenes="ABCD", impl=None)`."""

from rftf_jax.envs.layouts import SCENES, layout, parse_scenes
from rftf_jax.envs.playtable import (
    SURFACES,
    EnvConfig,
    EnvState,
    Observation,
    PlaytableEnv,
    SceneInfo,
)


def warp_available() -> bool:
    """Whether MJX's Warp implementation (the `warp` extra) can be imported."""
    try:
        import mujoco_warp  # noqa: F401
    except ImportError:
        try:
            import warp  # noqa: F401
            from mujoco.mjx.third_party import mujoco_warp  # noqa: F401
        except ImportError:
            return False
    return True


def default_impl() -> str:
    """The MJX implementation to use here, chosen by measurement (docs/benchmarks.md): on a CPU,
    Warp when installed (4 envs: 169 ms vs 875 ms a control step, and a 5x faster compile); on a GPU,
    the JAX implementation. The environment variable RFTF_MJX_IMPL ("jax" or "warp") overrides."""
    import os

    import jax

    forced = os.environ.get("RFTF_MJX_IMPL")
    if forced:
        return forced
    if jax.default_backend() == "cpu" and warp_available():
        return "warp"
    return "jax"


def make_env(
    scenes: str = "ABCD",
    impl: str | None = None,
    config: EnvConfig | None = None,
    batch: int | None = None,
) -> PlaytableEnv:
    """Builds the playtable for a subset of "ABCD" with MJX implementation `impl` ("jax" or "warp";
    None picks `default_impl()`). `batch`: the most envs it will step in one vmapped call, which
    sizes Warp's shared contact buffer (`EnvConfig.for_batch`); None keeps `config`'s."""
    config = config or EnvConfig()
    if batch is not None:
        config = config.for_batch(batch)
    return PlaytableEnv(scenes, impl or default_impl(), config)


__all__ = [
    "SCENES",
    "SURFACES",
    "EnvConfig",
    "EnvState",
    "Observation",
    "PlaytableEnv",
    "SceneInfo",
    "default_impl",
    "warp_available",
    "layout",
    "make_env",
    "parse_scenes",
]
