"""MetaWorld v3 tasks: the paper's task sets, env construction, observation keys, experts.

Facts about MetaWorld 3.x this module is built around:
- the goal-observable classes with `_freeze_rand_vec = False` and `seeded_rand_vec = True`
  give a fresh layout per reset, drawn from the env's RNG; `env.seed(s)` sets that RNG
  (`reset(seed=)` is ignored). The `metaworld.ML45` benchmark objects hide the goal and
  freeze the layout, and the scripted experts then fail;
- `terminated` is always False; success is `info["success"]`; `truncated` comes at step
  500 and step 501 raises;
- the scripted experts warn "Constant(s) may be too high" every few steps;
- env classes cannot be pickled: build them inside worker processes.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import numpy as np

# Headless machines render offscreen with EGL (Mesa's software EGL without a GPU); it must be
# chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

MAX_EPISODE_STEPS = 500
ACTION_DIM = 4

# The paper's ML45 split (from the v2 benchmark): 45 training tasks, 5 held out for 5-shot.
ML45_TEST = ("box-close", "disassemble", "hand-insert", "pick-place-wall", "stick-pull")

# Observation keys: the full 39-d state, or the 8-d robot state (hand xyz + gripper opening,
# this frame and the previous one: entries 0:4 and 18:22 of the state).
OBS_KEYS: dict[str, tuple[int, ...]] = {"obs_gt": (39,), "robot_state": (8,)}


def _quiet() -> None:
    warnings.filterwarnings("ignore", message=".*Constant\\(s\\) may be too high.*")
    warnings.filterwarnings("ignore", category=DeprecationWarning, module="gymnasium")


def all_tasks() -> list[str]:
    """The 50 MetaWorld task names, without the '-v3' suffix."""
    import metaworld

    names = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
    return sorted(n.removesuffix("-v3-goal-observable") for n in names)


def task_set(name_or_list: str | list[str] | tuple[str, ...]) -> list[str]:
    """'ml45' (the 45 training tasks), 'ml45-test' (the 5 held out), 'mt50', or names."""
    known = all_tasks()
    if isinstance(name_or_list, str):
        if name_or_list == "mt50":
            return known
        if name_or_list == "ml45":
            return [t for t in known if t not in ML45_TEST]
        if name_or_list == "ml45-test":
            return list(ML45_TEST)
        name_or_list = [t for t in name_or_list.split(",") if t]
    tasks = [t.removesuffix("-v3") for t in name_or_list]
    unknown = [t for t in tasks if t not in known]
    if unknown:
        raise ValueError(
            f"unknown MetaWorld task(s) {unknown}; task sets: ml45, ml45-test, mt50, or names "
            f"among {known}"
        )
    return tasks


def make_env(task: str, seed: int, obs_keys: tuple[str, ...] = (), image_size: int = 128) -> Any:
    """A goal-observable v3 env whose every reset draws a new layout from `seed`'s RNG,
    with a renderer for each `<camera>_rgb` key among `obs_keys`."""
    _quiet()
    import metaworld

    key = f"{task}-v3-goal-observable"
    if key not in metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE:
        raise ValueError(f"unknown MetaWorld task {task!r}")
    env = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[key](seed=seed)
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    env.seed(seed)
    env.observation_space = env.sawyer_observation_space
    for key in obs_keys:
        if key not in OBS_KEYS:
            add_camera(env, camera_of(key), image_size)
    return env


CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")


def camera_of(key: str) -> str:
    """The camera of an image key `<camera>_rgb`."""
    camera = key.removesuffix("_rgb")
    if not key.endswith("_rgb") or camera not in CAMERAS:
        raise ValueError(
            f"unknown MetaWorld observation key {key!r}: use {sorted(OBS_KEYS)} or "
            f"<camera>_rgb with a camera among {CAMERAS}"
        )
    return camera


def obs_shape(key: str, image_size: int = 128) -> tuple[int, ...]:
    if key in OBS_KEYS:
        return OBS_KEYS[key]
    camera_of(key)
    return (3, image_size, image_size)


def add_camera(env: Any, camera: str, size: int = 128) -> None:
    """Make `render_camera(env, camera)` give (3, size, size) uint8 images.

    Shadows and anti-aliasing are off: with Mesa's software EGL that renders 20-30 frames/s
    at 128x128 instead of ~6."""
    if camera not in CAMERAS:
        raise ValueError(f"unknown MetaWorld camera {camera!r}; known: {CAMERAS}")
    from gymnasium.envs.mujoco.mujoco_rendering import MujocoRenderer

    env.model.vis.quality.shadowsize = 0
    env.model.vis.quality.offsamples = 0
    env.render_mode = "rgb_array"
    renderers = getattr(env, "_skillquest_renderers", {})
    renderers[camera] = MujocoRenderer(
        env.model, env.data, width=size, height=size, camera_name=camera
    )
    env._skillquest_renderers = renderers


def render_camera(env: Any, camera: str) -> np.ndarray:
    image = env._skillquest_renderers[camera].render("rgb_array")
    if camera == "corner2":  # it renders upside down
        image = image[::-1, ::-1]
    elif camera == "corner4":  # upside down too; flipped, it equals the authors' images
        image = image[::-1]
    return np.ascontiguousarray(image.transpose(2, 0, 1))


def close(env: Any) -> None:
    """Free the renderers before the interpreter exits (EGL complains when it frees them)."""
    for renderer in getattr(env, "_skillquest_renderers", {}).values():
        renderer.close()
    env._skillquest_renderers = {}
    env.close()


def reset(env: Any, seed: int) -> np.ndarray:
    """Reset to the layout of `seed` (the same seed always gives the same layout)."""
    env.seed(seed)
    obs, _ = env.reset()
    return obs


def layout(env: Any) -> np.ndarray:
    """The current episode's initial layout vector (object and goal positions)."""
    return np.asarray(env._last_rand_vec, dtype=np.float64)


def expert(task: str) -> Any:
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[f"{task}-v3"]()


def observe(env: Any, state: np.ndarray, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """One step's observations: state keys cut from the (39,) state, `<camera>_rgb` keys
    rendered as (3, H, W) uint8."""
    out = {}
    for key in keys:
        if key == "obs_gt":
            out[key] = state.astype(np.float32)
        elif key == "robot_state":
            out[key] = np.concatenate([state[0:4], state[18:22]]).astype(np.float32)
        else:
            out[key] = render_camera(env, camera_of(key))
    return out
