"""The four desk layouts A, B, C, D as data.

Fixture joint origins come from CALVIN's desk (shared/design/calvin_facts.md), given there in the desk's
own frame and scaled here by 0.8 into world metres. Everything that differs between scenes is in this
file: fixture mount positions (set as `mocap_pos` per env), block half-sizes (set as `geom_size` per
env), the table's colour and the block spawn regions. `scenes/playtable.xml` holds scene A's values so
a plain MjModel shows scene A.

Choices not fixed by CALVIN (written down in docs/scenes.md):
- block sizes of scenes B and C (CALVIN's configs give them; our fact sheet only names A and D);
- table spawn regions of B and C (A's and D's are CALVIN's; B and C keep clear of their button);
- shelf spawn regions of B and C move with their cabinet, which CALVIN places by the slider origin.
"""

from __future__ import annotations

import dataclasses

import numpy as np

SCENES = "ABCD"
DESK_SCALE = 0.8

# Order of the mocap bodies in `Layout.mounts`; names match scenes/playtable.xml.
MOUNTS = (
    "button_mount",
    "switch_mount",
    "slider_mount",
    "drawer_mount",
    "led_mount",
    "lightbulb_mount",
)
# The mount that carries each handle of the observation's layout (`PlaytableEnv`'s `layout`: drawer
# handle, slider handle, button, switch handle).
HANDLE_MOUNTS = ("drawer_mount", "slider_mount", "button_mount", "switch_mount")
BLOCKS = ("red", "blue", "pink")
# Half extents (x = length, y = depth, z = height) of the block sizes, world metres (0.8 x CALVIN's).
_LENGTH = {"small": 0.05, "middle": 0.07, "big": 0.10}
_DEPTH = 0.05


def _half_size(size: str) -> tuple[float, float, float]:
    return (
        0.5 * DESK_SCALE * _LENGTH[size],
        0.5 * DESK_SCALE * _DEPTH,
        0.5 * DESK_SCALE * _DEPTH,
    )


# Joint origins in the desk frame (unscaled), from calvin_facts.md: button, switch, slider, drawer,
# LED, lightbulb.
_DESK_ORIGINS = {
    "A": ((-0.35, -0.15, 0.575), (0.375, 0.076, 0.619), (-0.125, 0.094, 0.669),
          (0.125, 0.0, 0.4), (-0.35, 0.2, 0.81), (0.375, 0.165, 0.81)),
    "B": ((0.35, -0.15, 0.575), (-0.4, 0.076, 0.619), (0.11, 0.094, 0.669),
          (0.225, 0.0, 0.4), (0.35, 0.2, 0.81), (-0.4, 0.17, 0.81)),
    "C": ((-0.15, -0.15, 0.575), (-0.4, 0.076, 0.619), (0.075, 0.094, 0.669),
          (0.125, 0.0, 0.4), (-0.15, 0.2, 0.81), (-0.4, 0.165, 0.81)),
    "D": ((-0.15, -0.15, 0.575), (0.375, 0.076, 0.619), (-0.125, 0.094, 0.669),
          (0.225, 0.0, 0.4), (-0.15, 0.2, 0.81), (0.375, 0.165, 0.81)),
}  # fmt: skip
_BLOCK_SIZES = {
    "A": ("middle", "big", "small"),
    "B": ("small", "middle", "big"),
    "C": ("big", "small", "middle"),
    "D": ("middle", "small", "big"),
}
_TABLE_RGBA = {
    "A": (0.62, 0.47, 0.33, 1.0),
    "B": (0.36, 0.25, 0.18, 1.0),
    "C": (0.55, 0.55, 0.57, 1.0),
    "D": (0.85, 0.82, 0.76, 1.0),
}
# Table spawn region x range (world); y is [-0.15, -0.03] everywhere.
_TABLE_X = {"A": (-0.2, 0.35), "B": (-0.25, 0.2), "C": (0.0, 0.35), "D": (0.0, 0.35)}
# Shelf regions for scenes A and D, whose cabinet stands at slider x = -0.1 (world).
_SHELF_LEFT_X = (-0.32, -0.16)
_SHELF_RIGHT_X = (-0.05, 0.13)
_SHELF_Y = (0.05, 0.12)
_REFERENCE_SLIDER_X = -0.125 * DESK_SCALE

TABLE_TOP_Z = 0.46
SHELF_TOP_Z = 0.47

# Spawn region order; matches the symbolic locations a block may start in.
REGIONS = ("table", "slider_right", "slider_left")


@dataclasses.dataclass(frozen=True)
class Layout:
    """One scene's layout, world metres.

    Attributes:
      name: "A".."D".
      mounts: [6, 3] positions of the mocap bodies in `MOUNTS` order (= the joint origins).
      block_half_sizes: [3, 3] half extents of the red, blue, pink blocks.
      table_rgba: [4] table colour.
      regions: [3, 5] spawn regions in `REGIONS` order as (x_lo, x_hi, y_lo, y_hi, surface_z).
    """

    name: str
    mounts: np.ndarray
    block_half_sizes: np.ndarray
    table_rgba: np.ndarray
    regions: np.ndarray


def layout(scene: str) -> Layout:
    """The layout of one scene; raises ValueError for an unknown scene."""
    if scene not in _DESK_ORIGINS:
        raise ValueError(f"unknown scene {scene!r}: choose one of {', '.join(SCENES)}")
    mounts = DESK_SCALE * np.asarray(_DESK_ORIGINS[scene], dtype=np.float64)
    shift = mounts[2, 0] - _REFERENCE_SLIDER_X
    regions = np.array(
        [
            (*_TABLE_X[scene], -0.15, -0.03, TABLE_TOP_Z),
            (_SHELF_RIGHT_X[0] + shift, _SHELF_RIGHT_X[1] + shift, *_SHELF_Y, SHELF_TOP_Z),
            (_SHELF_LEFT_X[0] + shift, _SHELF_LEFT_X[1] + shift, *_SHELF_Y, SHELF_TOP_Z),
        ]
    )
    return Layout(
        name=scene,
        mounts=mounts,
        block_half_sizes=np.array([_half_size(s) for s in _BLOCK_SIZES[scene]]),
        table_rgba=np.array(_TABLE_RGBA[scene]),
        regions=regions,
    )


def parse_scenes(scenes: str) -> str:
    """Validates a scene subset such as "ABC" or "D" and returns it in canonical order."""
    if not scenes or any(s not in SCENES for s in scenes) or len(set(scenes)) != len(scenes):
        raise ValueError(f"scenes must be a non-empty subset of {SCENES!r} without repeats, got {scenes!r}")
    return "".join(s for s in SCENES if s in scenes)


def handle_mounts(scene: str) -> np.ndarray:
    """[4, 3] world positions of the mounts under the layout's four handles (`HANDLE_MOUNTS` order) in
    one scene. The desks differ only by where these mounts sit, so a handle's position in another
    scene, at the same joint position, is its position here plus the difference of the two mounts."""
    mounts = layout(scene).mounts
    return np.stack([mounts[MOUNTS.index(m)] for m in HANDLE_MOUNTS])
