"""record_video(): a real headless MuJoCo render to GIF, every k-th frame, and the GL fallback path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from modhub.errors import ConfigError, MissingDependency
from modhub.eval import RandomPolicy, record_video
from modhub.eval import video as video_mod

pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")
PIL = pytest.importorskip("PIL.Image")


def _policy() -> RandomPolicy:
    return RandomPolicy([-1.0] * 3, [1.0] * 3)


def _record(tmp_path, **kw):
    try:
        return record_video(_policy(), "Hopper-v5", tmp_path / "ep.gif", seed=0, width=64, height=64, **kw)
    except MissingDependency as exc:
        pytest.skip(f"no OpenGL backend available for MuJoCo here: {exc}")


def test_gif_is_written_with_every_kth_frame(tmp_path) -> None:
    res = _record(tmp_path, every=3, max_steps=10)
    assert 1 <= res.steps <= 10  # the random hopper may fall before 10 steps
    assert res.frames == 1 + math.ceil(res.steps / 3)
    with PIL.open(tmp_path / "ep.gif") as im:
        assert im.n_frames == res.frames and im.size == (64, 64)
        im.seek(im.n_frames - 1)
        frame = np.asarray(im.convert("RGB"))
    assert frame.std() > 5, "a rendered frame has a scene in it, not a flat colour"
    assert res.backend in ("egl", "osmesa", "glfw")


def test_same_seed_same_episode(tmp_path) -> None:
    a = _record(tmp_path, every=50)
    b = _record(tmp_path, every=50)
    assert a.episode_return == b.episode_return and a.steps == b.steps


def test_falls_back_to_a_subprocess_backend(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> list[np.ndarray]:
        raise RuntimeError("simulated GL failure")

    monkeypatch.setattr(video_mod, "render_states", broken)
    monkeypatch.setattr(video_mod, "_current_backend", lambda: "glfw")
    try:
        res = record_video(_policy(), "Hopper-v5", tmp_path / "fb.gif", seed=0, every=4, width=48, height=48,
                           max_steps=8)
    except MissingDependency as exc:
        pytest.skip(f"neither EGL nor OSMesa works in a subprocess here: {exc}")
    assert res.backend in ("egl", "osmesa")
    with PIL.open(tmp_path / "fb.gif") as im:
        assert im.n_frames == res.frames


def test_no_backend_is_a_clear_error(tmp_path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> list[np.ndarray]:
        raise RuntimeError("simulated GL failure")

    monkeypatch.setattr(video_mod, "render_states", broken)
    monkeypatch.setattr(video_mod, "GL_BACKENDS", ())
    monkeypatch.setattr(video_mod, "_IN_PROCESS_FAILED", {})  # keep the simulated failure out of later tests
    with pytest.raises(MissingDependency, match=r"no OpenGL backend.*simulated GL failure.*libosmesa6"):
        record_video(_policy(), "Hopper-v5", tmp_path / "x.gif", max_steps=2)
    assert not (tmp_path / "x.gif").exists()


def test_bad_arguments() -> None:
    with pytest.raises(ConfigError):
        record_video(_policy(), "Hopper-v5", "x.gif", every=0)
    with pytest.raises(ConfigError, match="MuJoCo"):
        record_video(lambda o: np.zeros((1, 1), np.float32), "Pendulum-v1", "x.gif")
