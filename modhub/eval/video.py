"""``record_video``: one seeded episode to a GIF, rendered headless.

Why it is built this way:

* MuJoCo chooses its OpenGL backend once, when ``mujoco`` is first imported (``MUJOCO_GL``), so a
  process cannot switch from EGL to OSMesa after a failure. The episode is therefore rolled out
  first, keeping only the MuJoCo state (qpos, qvel) of every k-th step; the states are then
  rendered, in this process with its backend (EGL by default, see
  :func:`modhub.eval.envs.prefer_headless_gl`), and if that fails in a fresh subprocess with
  ``MUJOCO_GL=egl`` and then ``osmesa``. If none works, :class:`MissingDependency` lists each
  backend's error and the packages to install.
* Shadows and reflections are switched off: on Mesa's software rasteriser they cost 8x
  (7.5 -> 60 frames/s at 240x240 with ``mujoco.Renderer`` on Mesa's llvmpipe, measured on this
  project's machine) and a GIF does not need them.
* The camera tracks the robot's torso with the environment's own default camera distance and
  elevation, so a hopper that moves forward stays in the picture.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from modhub.config import FrozenConfig
from modhub.errors import ConfigError, MissingDependency, ShapeMismatch
from modhub.eval.envs import EnvSpec, is_mujoco_env, make_env, resolve_env
from modhub.eval.policy import Policy

GL_BACKENDS = ("egl", "osmesa")
GL_INSTALL_HINT = "apt-get install libegl1 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa)"


class VideoResult(FrozenConfig):
    """What :func:`record_video` wrote."""

    path: str
    frames: int
    steps: int
    episode_return: float
    seed: int
    every: int
    width: int
    height: int
    backend: str


def _camera(mujoco: Any, model: Any, config: dict[str, Any] | None) -> Any:
    """A tracking camera following body 1 (or the env's ``trackbodyid``) at the env's distance/elevation."""
    cam = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(model, cam)
    cfg = dict(config or {})
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    cam.trackbodyid = int(cfg.pop("trackbodyid", 1 if model.nbody > 1 else 0))
    cfg.pop("lookat", None)  # a tracking camera computes lookat from the body
    cfg.pop("type", None)
    for key, value in cfg.items():
        if hasattr(cam, key):
            setattr(cam, key, value)
    return cam


def render_states(env_id: str, env_kwargs: dict[str, Any], qpos: np.ndarray, qvel: np.ndarray, width: int,
                  height: int) -> list[np.ndarray]:
    """Render MuJoCo states of ``env_id`` to (H, W, 3) uint8 frames with the current GL backend."""
    import mujoco

    env = make_env(env_id, **env_kwargs)
    try:
        base = env.unwrapped
        model, data = base.model, mujoco.MjData(base.model)
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        renderer_cfg = getattr(getattr(base, "mujoco_renderer", None), "default_cam_config", None)
        cam = _camera(mujoco, model, renderer_cfg)
        renderer = mujoco.Renderer(model, height=height, width=width)
        try:
            frames = []
            for qp, qv in zip(qpos, qvel, strict=True):
                data.qpos[:] = qp
                data.qvel[:] = qv
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera=cam)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                frames.append(renderer.render().copy())
        finally:
            renderer.close()
    finally:
        env.close()
    return frames


def write_gif(frames: list[np.ndarray], path: Path, frame_ms: int) -> None:
    """Write frames as a looping GIF with Pillow (imageio's GIF writer is Pillow underneath)."""
    try:
        from PIL import Image
    except ImportError as exc:
        raise MissingDependency(f"writing a GIF needs Pillow ({exc}); pip install pillow") from exc
    images = [Image.fromarray(f) for f in frames]
    path.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(path, save_all=True, append_images=images[1:], duration=max(frame_ms, 20), loop=0)


#: Set once an in-process render failed: a second GLFW attempt without a display can abort the process.
_IN_PROCESS_FAILED: dict[str, str] = {}


def _current_backend() -> str:
    """The GL backend MuJoCo actually loaded in this process (fixed at ``import mujoco``)."""
    import mujoco.rendering.classic.gl_context as gl_context

    module = getattr(getattr(gl_context, "GLContext", None), "__module__", "") or ""
    for name in ("egl", "osmesa", "glfw", "cgl", "wgl"):
        if module.startswith(f"mujoco.{name}"):
            return name
    return os.environ.get("MUJOCO_GL", "glfw").lower() or "glfw"


def _in_process_usable(backend: str) -> bool:
    if backend in _IN_PROCESS_FAILED:
        return False
    if backend == "glfw" and sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def _render_in_subprocess(backend: str, states: Path, out: Path, args: dict[str, Any]) -> dict[str, Any]:
    env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend)
    cmd = [sys.executable, "-m", "modhub.eval._render_worker", str(states), str(out), json.dumps(args)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(tail[0])
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def record_video(
    policy: Policy,
    env_id: str | EnvSpec,
    path: str | os.PathLike[str],
    seed: int = 0,
    *,
    every: int = 4,
    width: int = 240,
    height: int = 240,
    max_steps: int | None = None,
    fps: float | None = None,
    env_kwargs: dict[str, Any] | None = None,
) -> VideoResult:
    """Roll out one episode from ``seed`` and write every ``every``-th frame to the GIF at ``path``.

    The GIF plays in real time by default (frame time = ``every`` x the environment's ``dt``);
    ``fps`` overrides it. ``max_steps`` stops the episode early (the video, not the env, is cut).
    """
    if every < 1 or width < 16 or height < 16:
        raise ConfigError(f"need every >= 1 and a size of at least 16x16, got every={every}, {width}x{height}")
    out = Path(path)
    env_id, kwargs = resolve_env(env_id, env_kwargs)
    env = make_env(env_id, **kwargs)
    try:
        if not is_mujoco_env(env):
            raise ConfigError(f"record_video renders MuJoCo environments; {env_id!r} is not one")
        base = env.unwrapped
        act_dim = int(env.action_space.shape[0])
        low, high = env.action_space.low, env.action_space.high
        obs, _ = env.reset(seed=seed)
        hook = getattr(policy, "on_episode_start", None)
        if hook is not None:
            hook(np.zeros(1, dtype=np.int64), np.array([seed], dtype=np.int64))
        qpos, qvel = [base.data.qpos.copy()], [base.data.qvel.copy()]
        total, steps, done = 0.0, 0, False
        while not done and (max_steps is None or steps < max_steps):
            act = np.asarray(policy(np.asarray(obs, dtype=np.float32)[None]), dtype=np.float32)
            if act.shape != (1, act_dim):
                raise ShapeMismatch(f"policy returned actions of shape {act.shape}; expected (1, {act_dim})")
            obs, rew, term, trunc, _ = env.step(np.clip(act[0], low, high))
            total += float(rew)
            steps += 1
            done = bool(term or trunc)
            if steps % every == 0 or done or steps == max_steps:
                qpos.append(base.data.qpos.copy())
                qvel.append(base.data.qvel.copy())
        dt = float(base.dt)
    finally:
        env.close()
    frame_ms = round(1000.0 / fps) if fps else round(1000.0 * dt * every)
    qp, qv = np.asarray(qpos), np.asarray(qvel)
    errors: dict[str, str] = {}
    backend = _current_backend()
    used: str | None = None
    if _in_process_usable(backend):
        try:
            frames = render_states(env_id, kwargs, qp, qv, width, height)
            used = backend
        except MissingDependency:
            raise
        except Exception as exc:  # any GL failure (FatalError, ImportError, OpenGL errors): try the next backend
            _IN_PROCESS_FAILED[backend] = errors[backend] = f"{type(exc).__name__}: {exc}"
    else:
        errors[backend] = _IN_PROCESS_FAILED.get(backend, "no display for GLFW")
    if used is not None:
        write_gif(frames, out, frame_ms)
    else:
        used = _fallback(env_id, kwargs, qp, qv, width, height, out, frame_ms, errors, tried=backend)
    return VideoResult(path=str(out), frames=len(qp), steps=steps, episode_return=total, seed=seed, every=every,
                       width=width, height=height, backend=used)


def _fallback(env_id: str, kwargs: dict[str, Any], qpos: np.ndarray, qvel: np.ndarray, width: int, height: int,
              out: Path, frame_ms: int, errors: dict[str, str], tried: str) -> str:
    args = {"env_id": env_id, "env_kwargs": kwargs, "width": width, "height": height, "frame_ms": frame_ms}
    with tempfile.TemporaryDirectory(prefix="modhub-render-") as tmp:
        states = Path(tmp) / "states.npz"
        np.savez(states, qpos=qpos, qvel=qvel)
        for backend in GL_BACKENDS:
            if backend == tried:
                continue
            try:
                _render_in_subprocess(backend, states, out, args)
                return backend
            except (RuntimeError, subprocess.SubprocessError, ValueError) as exc:
                errors[backend] = str(exc)
    detail = "; ".join(f"{k}: {v}" for k, v in errors.items())
    raise MissingDependency(f"no OpenGL backend could render {env_id} ({detail}); install one: {GL_INSTALL_HINT}")
