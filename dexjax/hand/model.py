"""Loading dexjax's hand and scene MJCF from assets/ as C MuJoCo models.

Files (all in the repository's ``assets/`` folder; ``dexjax/assets`` links to it, so a wheel ships
them inside the package, where ``ASSETS_DIR`` finds them in a checkout and an installed copy
alike):
    hand.xml    the Faive-like right hand on a fixed base (palm frame = world frame).
    scene.xml   the pick-and-place scene: hand on a mocap-welded floating wrist, handle cube, goal.
    cube.xml    the handle cube alone; hand_*.xml are the parts both models include.
    data/       REAL_SEQUENCE, real hand keypoints (data/README.md: source and licence).
"""

from __future__ import annotations

from pathlib import Path

import mujoco

ASSETS_DIR = Path(__file__).resolve().parents[1] / "assets"
"""dexjax/assets: the repository's assets/ folder (a link to it in a checkout)."""

HAND_XML = "hand.xml"
SCENE_XML = "scene.xml"
CUBE_XML = "cube.xml"
REAL_SEQUENCE = "data/human_hand_right_mediapipe_621x21x3.npy"
"""[621, 21, 3] float64: a real right hand from MediaPipe, metres, in the hand's own frame."""

PALM_BODY = "palm"
CUBE_BODY = "cube"
MOCAP_BODY = "wrist_mocap"
GOAL_SITE = "goal"
PALM_JOINT = "palm_free"
CUBE_JOINT = "cube_free"


def asset_path(name: str) -> Path:
    """Path of an asset file, e.g. ``asset_path("scene.xml")``.

    Raises:
        ValueError: if there is no such file in assets/ (the message lists the files there).
    """
    path = ASSETS_DIR / name
    if not path.is_file():
        known = sorted(p.relative_to(ASSETS_DIR).as_posix() for p in ASSETS_DIR.rglob("*")
                       if p.is_file())
        raise ValueError(f"no asset named {name!r} in {ASSETS_DIR}; expected one of {known}")
    return path


def load_hand_mjmodel() -> mujoco.MjModel:
    """The hand on a fixed base (hand.xml): palm body at the world origin, no gravity."""
    return mujoco.MjModel.from_xml_path(str(asset_path(HAND_XML)))


def load_scene_mjmodel() -> mujoco.MjModel:
    """The pick-and-place scene (scene.xml)."""
    return mujoco.MjModel.from_xml_path(str(asset_path(SCENE_XML)))
