"""Stable-Baselines3-style classes: ``AQE("Pendulum-v1").learn(20_000)``, predict, save, load."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from gymnasium import Env

from stqe.checkpoint import CHECKPOINT_FORMAT, load_file
from stqe.config import Config, as_int
from stqe.envs import EnvSpec, env_name, is_registered
from stqe.errors import StqeError
from stqe.presets import make_config
from stqe.rundir import check_file_env, env_component
from stqe.trainer import Trainer, load_agent_state


class Algorithm:
    """One preset of the shared agent; subclasses only name their preset.

    ``env``: a Gymnasium id, an env instance or a factory. ``overrides``: any config field by name
    (``utd=10``, ``drop=2``, ``warmup=1000`` ...). ``run_dir``: where CSV/TensorBoard logs,
    ``status.json``, ``checkpoint.pt`` and ``model.pt`` go (nothing is written when ``None``).
    """

    preset: ClassVar[str] = ""

    def __init__(
        self,
        env: EnvSpec = "Pendulum-v1",
        seed: int = 0,
        device: str = "auto",
        run_dir: str | os.PathLike[str] | None = None,
        tensorboard: bool = True,
        _config: Config | None = None,
        _trainer: Trainer | None = None,
        **overrides: Any,
    ) -> None:
        if _trainer is not None:
            self.config, self.trainer = _trainer.cfg, _trainer
            return
        if _config is None:
            env_id = env_name(env)
            _config = make_config(self.preset, env_id, seed=seed, device=device, **overrides)
            if not isinstance(env, str):
                _config.run.env = env_id
        self.config = _config
        self.trainer = Trainer(
            _config,
            env if not isinstance(env, str) else None,
            Path(run_dir) if run_dir is not None else None,
            tensorboard,
        )

    @property
    def agent(self) -> Any:
        return self.trainer.agent

    @property
    def num_timesteps(self) -> int:
        return self.trainer.env_step

    def learn(
        self, total_timesteps: int, callback: Any = None, progress_bar: bool = False
    ) -> Algorithm:
        """Train for ``total_timesteps`` more environment steps; repeated calls and loaded runs
        continue counting (SB3's ``reset_num_timesteps=False``). ``callback``: an SB3-shaped
        callback, a list of them or a function ``f(locals, globals) -> bool``; one returning
        False stops training (stqe/callbacks.py)."""
        from stqe.callbacks import as_callback

        cb = as_callback(callback)
        if cb is not None:
            cb.init_callback(self)
        self.trainer.learn(total_timesteps, progress_bar=progress_bar, callback=cb)
        return self

    def predict(
        self, observation: np.ndarray, deterministic: bool = True
    ) -> tuple[np.ndarray, None]:
        """Action in the environment's own bounds for one observation (or a batch), and
        ``None`` (SB3's recurrent-state slot). Discrete envs get integer actions (the env's own
        numbering, ``start`` included): the most probable one when ``deterministic``."""
        t = self.trainer
        try:
            obs = np.asarray(observation, dtype=np.float32)
        except (TypeError, ValueError):
            raise StqeError(
                f"predict: the observation must be numbers of shape {t.obs_shape}, got "
                f"{type(observation).__name__}"
            ) from None
        shape = t.obs_shape
        if obs.shape == shape:
            flat, single = obs.reshape(1, -1), True
        elif obs.ndim == len(shape) + 1 and obs.shape[1:] == shape and obs.shape[0] > 0:
            flat, single = obs.reshape(obs.shape[0], -1), False
        else:
            raise StqeError(
                f"predict: observation has shape {obs.shape}, expected {shape} or (n, "
                f"{', '.join(map(str, shape))}) for a batch"
            )
        if not np.isfinite(flat).all():
            rows = np.flatnonzero(~np.isfinite(flat).all(axis=1)).tolist()
            where = "" if single else f" in batch rows {rows[:5]}"
            raise StqeError(
                f"predict: the observation holds NaN or inf{where}; the policy's action for it "
                "would be meaningless (check the env or the observation's preprocessing)"
            )
        a = self.agent.act(flat, deterministic=deterministic)
        if t.spaces.discrete:  # indices 0..n−1 -> the env's own actions start..start+n−1
            idx = a.astype(np.int64) + t.action_start
            return (idx[0] if single else idx), None
        a = a.astype(np.float64)
        act = t.action_low + (a + 1.0) * 0.5 * (t.action_high - t.action_low)
        act = np.clip(act, t.action_low, t.action_high).astype(np.float32)
        return (act[0] if single else act), None

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write config, networks, optimisers and temperature to exactly ``path``, atomically
        (no replay buffer: the run directory's checkpoint.pt has the full training state)."""
        return self.trainer.save(Path(path))

    @classmethod
    def load(
        cls, path: str | os.PathLike[str], env: EnvSpec | None = None, device: str = "auto"
    ) -> Algorithm:
        """Rebuild a saved run or model.

        ``path``: a run directory (its ``checkpoint.pt``, else ``model.pt``), a checkpoint or a
        model file. From a checkpoint, ``learn`` continues the run exactly where it stopped,
        logging into its run directory; from a model file it starts a new training phase (empty
        buffer, with a warning). ``env`` defaults to the saved env id; an env of another shape
        is refused. ``AQE.load`` of another algorithm's file is an error (``stqe.load`` takes
        any)."""
        file, data = load_file(path)
        cfg = Config.from_dict(data["config"])
        if cls.preset and cfg.algo != cls.preset:
            raise StqeError(
                f"'{file}' holds a {_title(cfg.algo)} model, not {_title(cls.preset)}; load it "
                f"with {_title(cfg.algo)}.load or stqe.load"
            )
        source = data.get("env_source", "id")
        if env is None and source == "id":
            check_file_env(cfg.run.env, file)  # files are data: no module:Name import
        if env is None and (source != "id" or not is_registered(cfg.run.env)):
            raise StqeError(
                f"'{file}' was trained on a user-supplied environment ({cfg.run.env}); pass "
                "it again with load(path, env=...) (CLI: --env ID)"
            )
        if env is not None:
            _check_env_matches(env, data, file)
        target = _CLASSES.get(cfg.algo, Algorithm)
        if data["format"] == CHECKPOINT_FORMAT:
            trainer = Trainer.resume(file, env=env, device=device, tensorboard=True)
            return target(_trainer=trainer)
        cfg.run.device = device
        cfg.run.threads = 0  # a model file starts a new phase: this process's default threads
        if isinstance(env, str):
            cfg.run.env = env  # the id given replaces the saved one (e.g. a factory's name)
        model = target(env if env is not None else cfg.run.env, _config=cfg, tensorboard=False)
        load_agent_state(model.agent, data["agent"], f"'{file}'")
        model.trainer.env_step = int(data.get("env_step", 0))
        model.trainer.new_phase = True
        return model

    def evaluate(self, episodes: int = 10, seed: int | None = None) -> tuple[float, float]:
        """(mean, std) of the undiscounted return over deterministic episodes.

        The start states come from the evaluation stream of ``seed`` (default: the run's seed),
        so with the run's own ``eval_episodes`` this repeats the start states of eval.csv."""
        from stqe.evaluation import evaluate_policy

        episodes = as_int(episodes, "episodes")
        if episodes < 1:
            raise StqeError(f"episodes must be a positive integer, got {episodes}")
        if seed is not None:
            seed = as_int(seed, "seed")
            if seed < 0:
                raise StqeError(f"seed must be a non-negative integer, got {seed}")
        r, env = self.config.run, self.trainer.eval_env
        res = evaluate_policy(
            self.agent, env, r.seed if seed is None else seed, episodes, r.eval_max_steps
        )
        return res.mean, res.std

    def record_video(
        self,
        video_dir: str | os.PathLike[str],
        episodes: int = 1,
        seed: int | None = None,
        name_prefix: str | None = None,
    ) -> tuple[list[Path], float]:
        """Record deterministic evaluation episodes as MP4 files in ``video_dir`` (Gymnasium's
        ``RecordVideo`` on a fresh ``render_mode="rgb_array"`` instance of the run's env id,
        start states from the evaluation stream of ``seed``); returns the files and the mean
        return. Needs the ``video`` extra (moviepy; pygame renders the classic-control tasks)."""
        import gymnasium as gym
        from gymnasium.wrappers import RecordVideo

        from stqe.envs import make_env
        from stqe.evaluation import evaluate_policy

        episodes = as_int(episodes, "episodes")
        if episodes < 1:
            raise StqeError(f"episodes must be a positive integer, got {episodes}")
        try:
            import moviepy  # noqa: F401
        except ImportError:
            raise StqeError("recording video needs moviepy: pip install 'stqe[video]'") from None
        env_id, r = self.config.run.env, self.config.run
        if not is_registered(env_id):
            raise StqeError(
                f"cannot record video of '{env_id}': it is not a registered Gymnasium id "
                "(record a user env with gymnasium.wrappers.RecordVideo yourself)"
            )
        from stqe.fsio import check_output_dir

        out = check_output_dir(video_dir, "video_dir")
        prefix = name_prefix or f"{self.config.algo}_{env_component(env_id)}"
        try:
            raw = gym.make(env_id, render_mode="rgb_array")
        except Exception as exc:
            raise StqeError(
                f"cannot render '{env_id}' as rgb_array ({type(exc).__name__}: {exc}); its "
                "renderer may need an extra (pygame for classic control, mujoco for MuJoCo)"
            ) from None
        rec = RecordVideo(
            raw, str(out), episode_trigger=lambda _: True, name_prefix=prefix, disable_logger=True
        )
        env = make_env(rec)
        try:
            start = r.seed if seed is None else as_int(seed, "seed")
            res = evaluate_policy(self.agent, env, start, episodes, r.eval_max_steps)
        except (ImportError, gym.error.DependencyNotInstalled) as exc:
            raise StqeError(f"cannot render '{env_id}': {exc}") from None
        finally:
            env.close()
        return sorted(out.glob(f"{prefix}-episode-*.mp4")), res.mean

    def close(self) -> None:
        """Close the logs and release the run directory (also done when the object is freed)."""
        self.trainer.close()


def _title(preset: str) -> str:
    return {c.preset: c.__name__ for c in _CLASSES.values()}.get(preset, preset)


def _check_env_matches(env: EnvSpec, data: dict[str, Any], file: Path) -> None:
    """Refuse an env whose spaces differ from the ones the file was trained on."""
    from stqe.envs import check_spaces, make_env, stored_spaces

    probe = make_env(env if not isinstance(env, Env) else copy.deepcopy(env))
    try:
        have = check_spaces(probe)
    finally:
        probe.close()
    want = stored_spaces(data)
    if have != want:
        raise StqeError(
            f"env {env_name(env)} has {have.describe()}, but '{file}' was trained with "
            f"{want.describe()}"
        )


class SAC(Algorithm):
    """Soft Actor-Critic with automatic temperature (ALGORITHMS.md §1)."""

    preset = "sac"


class REDQ(Algorithm):
    """Randomized Ensembled Double Q-learning (ALGORITHMS.md §2)."""

    preset = "redq"


class AQE(Algorithm):
    """Aggressive Q-learning with Ensembles (ALGORITHMS.md §3)."""

    preset = "aqe"


class STQE(Algorithm):
    """Self-tuning Q-ensembles: AQE with the ACC drop-count calibrator (ALGORITHMS.md §6)."""

    preset = "stqe"


class STQEHonest(Algorithm):
    """STQE whose calibrator compares soft values with soft, tail-bootstrapped MC returns
    (``calib_soft_return`` and ``calib_tail = "bootstrap"``; ALGORITHMS.md §5 pitfalls 1–2)."""

    preset = "stqe-honest"


class TQC(Algorithm):
    """Truncated Quantile Critics (ALGORITHMS.md §4)."""

    preset = "tqc"


class ACCTQC(Algorithm):
    """TQC with ACC's online drop-count tuning (ALGORITHMS.md §5)."""

    preset = "acc-tqc"


_CLASSES: dict[str, type[Algorithm]] = {
    c.preset: c for c in (SAC, REDQ, AQE, STQE, STQEHonest, TQC, ACCTQC)
}


def algorithm_class(name: str) -> type[Algorithm]:
    from stqe.presets import canonical

    return _CLASSES[canonical(name)]


def load(
    path: str | os.PathLike[str], env: EnvSpec | None = None, device: str = "auto"
) -> Algorithm:
    """Load any saved model with its own class."""
    return Algorithm.load(path, env=env, device=device)
