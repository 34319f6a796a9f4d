"""Making gymnasium MuJoCo environments, and the record that says exactly which one was used.

Every dataset, checkpoint and evaluation in modhub names the environment it came from by an
:class:`EnvSpec`: the gymnasium id and keyword arguments (enough to rebuild it), the gymnasium and
MuJoCo versions (physics drifts between MuJoCo releases) and the spaces (so the composer can refuse a
guidance module trained for other dimensions or action bounds without building anything).

gymnasium and MuJoCo are an optional extra (``pip install 'modhub[gym]'``); they are imported lazily
so the rest of modhub works without them, and a missing install is a :class:`MissingDependency`
with the command to fix it, never a bare ``ImportError``.
"""

from __future__ import annotations

import importlib
import os
import re
import sys
from typing import Any

from pydantic import Field, field_validator

from modhub.config import FrozenConfig, canonical_json
from modhub.errors import ConfigError, MissingDependency, ShapeMismatch

GYM_INSTALL_HINT = "pip install 'modhub[gym]'  (gymnasium[mujoco]==1.4.0, mujoco==4.0.1)"

_VERSION_RE = re.compile(r"-v(\d+)$")


def prefer_headless_gl() -> None:
    """Default ``MUJOCO_GL`` to ``egl`` on a Linux machine without a display, before MuJoCo loads.

    MuJoCo picks its OpenGL backend once, when ``mujoco`` is first imported; without a display the
    default (GLFW) fails at the first render. EGL works headless with Mesa's software rasteriser
    (checked on Debian 12's Mesa 22.3 llvmpipe). An explicit ``MUJOCO_GL`` is always respected, and
    nothing is changed once MuJoCo is loaded (it would have no effect, only confuse).
    """
    if "mujoco" in sys.modules or "MUJOCO_GL" in os.environ or not sys.platform.startswith("linux"):
        return
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    os.environ["MUJOCO_GL"] = "egl"


def import_gymnasium() -> Any:
    """Import gymnasium (and prepare headless GL first), or raise MissingDependency with a hint."""
    prefer_headless_gl()
    try:
        return importlib.import_module("gymnasium")
    except ImportError as exc:
        raise MissingDependency(f"gymnasium is not installed ({exc}); install it with: {GYM_INSTALL_HINT}") from exc


def _package_version(name: str) -> str | None:
    module = sys.modules.get(name)
    if module is None:
        try:
            module = importlib.import_module(name)
        except ImportError:
            return None
    return str(getattr(module, "__version__", "unknown"))


def make_env(env_id: str, *, render_mode: str | None = None, **kwargs: Any) -> Any:
    """``gymnasium.make(env_id, **kwargs)`` with clear errors, for MuJoCo v5 and any registered id.

    The passive environment checker is off (it costs ~7 % per step and only warns); every other
    gymnasium default, including the TimeLimit wrapper (1000 steps for the locomotion tasks), stays.
    """
    gym = import_gymnasium()
    _register_for(gym, env_id)
    try:
        return gym.make(env_id, render_mode=render_mode, disable_env_checker=True, **kwargs)
    except (gym.error.DependencyNotInstalled, ImportError) as exc:
        raise MissingDependency(f"cannot make {env_id!r}: {exc}; {_install_hint(env_id)}") from exc
    except (gym.error.NameNotFound, gym.error.VersionNotFound, gym.error.UnregisteredEnv) as exc:
        raise ConfigError(f"unknown gymnasium environment {env_id!r}: {exc}") from exc
    except TypeError as exc:
        raise ConfigError(f"bad keyword arguments for {env_id!r} {sorted(kwargs)}: {exc}") from exc


ROBOTICS_INSTALL_HINT = "pip install 'modhub[gym]'  (adds gymnasium-robotics==1.4.2 for AntMaze and Adroit)"
_ROBOTICS_PREFIXES = ("AntMaze_", "PointMaze_", "AdroitHand", "D4RLAntMaze_")


def _register_for(gym: Any, env_id: str) -> None:
    """Register what ``env_id`` needs: modhub's own envs, or gymnasium-robotics' (AntMaze, Adroit)."""
    from modhub.eval.antgoal import register_modhub_envs

    register_modhub_envs(gym)
    if env_id.startswith(_ROBOTICS_PREFIXES):
        try:
            robotics = importlib.import_module("gymnasium_robotics")
        except ImportError as exc:
            raise MissingDependency(f"{env_id} needs gymnasium-robotics ({exc}); install it with: "
                                    f"{ROBOTICS_INSTALL_HINT}") from exc
        gym.register_envs(robotics)
        from modhub.eval.antmaze import register_antmaze_envs

        register_antmaze_envs(gym)


def _install_hint(env_id: str) -> str:
    match = _VERSION_RE.search(env_id)
    if match and int(match.group(1)) < 4:
        return "MuJoCo v2/v3 environments need the unmaintained mujoco-py: use the -v5 id (e.g. Hopper-v5) instead"
    return f"install with: {GYM_INSTALL_HINT}"


class EnvSpec(FrozenConfig):
    """Which environment, exactly: enough to rebuild it and to check compatibility without building it."""

    env_id: str
    kwargs: dict[str, Any] = Field(default_factory=dict)
    gymnasium_version: str
    mujoco_version: str | None
    obs_dim: int
    act_dim: int
    action_low: list[float]
    action_high: list[float]
    max_episode_steps: int | None

    @field_validator("kwargs")
    @classmethod
    def _json_kwargs(cls, value: dict[str, Any]) -> dict[str, Any]:
        try:
            canonical_json(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"env kwargs must be JSON-serialisable to be recorded: {exc}") from exc
        return value

    @property
    def version(self) -> str | None:
        """The id's version suffix (``v5`` for ``Hopper-v5``), or None for an unversioned id."""
        match = _VERSION_RE.search(self.env_id)
        return f"v{match.group(1)}" if match else None

    def make(self, *, render_mode: str | None = None) -> Any:
        """A fresh environment built from this record."""
        return make_env(self.env_id, render_mode=render_mode, **self.kwargs)

    @classmethod
    def from_env(cls, env: Any, env_id: str, kwargs: dict[str, Any] | None = None) -> EnvSpec:
        """Read the record off a built environment (flat Box observation and action spaces only)."""
        gym = import_gymnasium()
        obs_space, act_space = env.observation_space, env.action_space
        for what, space in (("observation", obs_space), ("action", act_space)):
            if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
                raise ShapeMismatch(
                    f"{env_id}: modhub needs a flat Box {what} space, got {space}; "
                    "wrap the environment (e.g. gymnasium.wrappers.FlattenObservation) first"
                )
        spec = getattr(env, "spec", None)
        return cls(
            env_id=env_id,
            kwargs=dict(kwargs or {}),
            gymnasium_version=str(gym.__version__),
            mujoco_version=_package_version("mujoco") if is_mujoco_env(env) else None,
            obs_dim=int(obs_space.shape[0]),
            act_dim=int(act_space.shape[0]),
            action_low=[float(x) for x in act_space.low],
            action_high=[float(x) for x in act_space.high],
            max_episode_steps=getattr(spec, "max_episode_steps", None),
        )


def resolve_env(env_id: str | EnvSpec, env_kwargs: dict[str, Any] | None = None) -> tuple[str, dict[str, Any]]:
    """``(id, kwargs)`` from an id plus kwargs, or from an :class:`EnvSpec` (e.g. read from a manifest).

    Giving both a spec and kwargs is refused: which kwargs win would be a guess.
    """
    if isinstance(env_id, EnvSpec):
        if env_kwargs:
            raise ConfigError(f"got an EnvSpec for {env_id.env_id} and env_kwargs {sorted(env_kwargs)}; pass one")
        return env_id.env_id, dict(env_id.kwargs)
    if not isinstance(env_id, str) or not env_id:
        raise ConfigError(f"an environment is a gymnasium id string or an EnvSpec, got {env_id!r}")
    return env_id, dict(env_kwargs or {})


def is_mujoco_env(env: Any) -> bool:
    """True when the environment simulates with MuJoCo (it has an ``MjModel``)."""
    model = getattr(env.unwrapped, "model", None)
    return type(model).__module__.startswith("mujoco")


def env_spec(env_id: str, **kwargs: Any) -> EnvSpec:
    """Build the environment once, read its :class:`EnvSpec`, close it."""
    env = make_env(env_id, **kwargs)
    try:
        return EnvSpec.from_env(env, env_id, kwargs)
    finally:
        env.close()
