"""Environment creation and checks: any Gymnasium env with a bounded Box or a Discrete action
space.

Box: the policy acts in [−1, 1]; Gymnasium's ``RescaleAction`` wrapper maps that affinely onto
the environment's own bounds (asymmetric bounds such as [−2, 3] included), ALGORITHMS.md §0.3.
Discrete(n, start): the policy picks an index in 0..n−1; a ``start`` other than 0 is added by a
wrapper, so the agent (and the warm-up's uniform sampling) always see Discrete(n).
"""

from __future__ import annotations

import copy
import functools
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import RescaleAction

from stqe.errors import StqeError

EnvSpec = str | gym.Env | Callable[[], gym.Env]


def _make_raw(env: EnvSpec) -> gym.Env:
    if isinstance(env, str):
        try:
            return gym.make(env)
        except gym.error.Error as exc:  # NameNotFound, VersionNotFound, NamespaceNotFound, ...
            hint = ""
            if any(
                k in env
                for k in (
                    "Cheetah",
                    "Hopper",
                    "Walker",
                    "Ant",
                    "Humanoid",
                    "Swimmer",
                    "Reacher",
                    "Inverted",
                )
            ):
                hint = "; MuJoCo tasks need `pip install 'stqe[mujoco]'`"
            raise StqeError(f"unknown environment id '{env}': {exc}{hint}") from None
        except (ImportError, gym.error.DependencyNotInstalled) as exc:
            raise StqeError(f"environment '{env}' needs a missing dependency: {exc}") from None
    if isinstance(env, gym.Env):
        return env
    if callable(env):
        made = env()
        if not isinstance(made, gym.Env):
            raise StqeError(f"the env factory returned {type(made).__name__}, not a gymnasium.Env")
        return made
    raise StqeError(
        f"env must be a Gymnasium id, a gymnasium.Env or a factory, got {type(env).__name__}"
    )


class Spaces(NamedTuple):
    """What the agent is built for: observation width, action width and the action kind."""

    obs_dim: int
    act_dim: int  # Box: action dimensions; Discrete: the number of actions n
    discrete: bool

    @property
    def act_width(self) -> int:
        """Floats per stored action: the Box's dimensions, or 1 (the index) for Discrete."""
        return 1 if self.discrete else self.act_dim

    def describe(self) -> str:
        kind = (
            f"{self.act_dim} discrete actions" if self.discrete else f"{self.act_dim}-d Box actions"
        )
        return f"{self.obs_dim}-d observations, {kind}"


def check_spaces(env: gym.Env) -> Spaces:
    """Return the env's :class:`Spaces` or raise a StqeError naming the unsupported space."""
    act = env.action_space
    discrete = isinstance(act, gym.spaces.Discrete)
    if isinstance(act, gym.spaces.Discrete):
        if int(act.n) < 1:
            raise StqeError(f"action space {act} has no actions")
        n_act = int(act.n)
    elif not isinstance(act, gym.spaces.Box):
        raise StqeError(
            f"action space {act} is not supported: stqe needs a bounded Box action space "
            "(continuous control) or a Discrete one (MultiDiscrete, MultiBinary, Tuple and Dict "
            "action spaces are not supported)"
        )
    else:
        if not (np.all(np.isfinite(act.low)) and np.all(np.isfinite(act.high))):
            raise StqeError(
                f"action space {act} is unbounded: stqe needs a bounded Box action "
                "space (finite low and high)"
            )
        if np.any(act.high <= act.low):
            raise StqeError(f"action space {act} has high <= low in some dimension")
        check_box_action(act)
        n_act = int(np.prod(act.shape))
    obs = env.observation_space
    if not isinstance(obs, gym.spaces.Box):
        raise StqeError(
            f"observation space {obs} is not supported: stqe needs a Box "
            "observation space (flatten dict observations with "
            "gymnasium.wrappers.FlattenObservation)"
        )
    check_box_observation(obs)
    return Spaces(int(np.prod(obs.shape)), n_act, discrete)


def check_box_action(act: gym.spaces.Box) -> None:
    """A Box action space must be float and 1-D: the policy's actions in [−1, 1] are rescaled
    affinely onto its bounds, which an integer dtype would truncate (NaN/inf actions)."""
    if not np.issubdtype(act.dtype, np.floating):
        raise StqeError(
            f"action space {act} has dtype {act.dtype}: stqe needs a float Box action space "
            "(continuous control); use Discrete for integer actions, or declare the Box "
            "with dtype=np.float32"
        )
    if len(act.shape) != 1:
        raise StqeError(
            f"action space {act} has shape {act.shape}: stqe needs a 1-d Box action space; "
            "reshape the env's actions to one dimension"
        )


def check_box_observation(obs: gym.spaces.Box) -> None:
    """A Box observation space must be 1-D; a multi-dimensional one is not flattened silently
    (Gymnasium's FlattenObservation wrapper does it, said in the message)."""
    if len(obs.shape) != 1:
        raise StqeError(
            f"observation space {obs} has shape {obs.shape}: stqe needs a 1-d Box observation "
            "space; wrap the env in gymnasium.wrappers.FlattenObservation(env) to flatten it"
        )


def stored_spaces(data: dict[str, Any]) -> Spaces:
    """The spaces a checkpoint or model file was trained with (files from before discrete
    actions have no ``discrete`` key: they were Box)."""
    return Spaces(int(data["obs_dim"]), int(data["act_dim"]), bool(data.get("discrete", False)))


class ShiftDiscrete(gym.ActionWrapper):
    """Discrete(n, start) seen as Discrete(n): the agent's index i is the env's action start + i."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        assert isinstance(env.action_space, gym.spaces.Discrete)
        self.start = int(env.action_space.start)
        self.action_space = gym.spaces.Discrete(int(env.action_space.n))

    def action(self, action: Any) -> Any:
        return self.start + int(action)


def time_limit(env: gym.Env) -> int | None:
    """The env's episode step limit: its spec's ``max_episode_steps``, else that of a
    ``TimeLimit`` wrapper anywhere in its wrapper chain; None if it has neither."""
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    if limit:
        return int(limit)
    e: Any = env
    while e is not None:
        if isinstance(e, gym.wrappers.TimeLimit):
            return int(e._max_episode_steps)
        e = getattr(e, "env", None)
    return None


def warn_no_time_limit(env: gym.Env, calibrated: bool) -> None:
    """Episodes of an env without a time limit end only when it terminates. Checkpoints
    describe episode ends (docs/checkpoints.md) and the calibrator runs at episode ends
    (ALGORITHMS.md §5), so say so up front instead of silently never doing either."""
    if time_limit(env) is not None:
        return
    what = "checkpoints and the drop-count calibration" if calibrated else "checkpoints"
    warnings.warn(
        "the training env has no time limit (no max_episode_steps and no TimeLimit wrapper): "
        f"its episodes end only when it terminates, and {what} happen only at episode ends; "
        "wrap it in gymnasium.wrappers.TimeLimit(env, max_episode_steps=N) if it may run "
        "for long without terminating",
        stacklevel=3,
    )


def make_env(env: EnvSpec) -> gym.Env:
    """Create (or wrap) an environment so the agent acts in [−1, 1] (Box) or 0..n−1 (Discrete)."""
    raw = _make_raw(env)
    check_spaces(raw)  # Discrete or a bounded Box, else a StqeError
    act = raw.action_space
    if isinstance(act, gym.spaces.Discrete):
        return ShiftDiscrete(raw) if int(act.start) != 0 else raw
    assert isinstance(act, gym.spaces.Box)
    lo = np.full(act.shape, -1.0, dtype=act.dtype)
    return RescaleAction(raw, lo, -lo)


@functools.cache
def spaces_of(env_id: str) -> Spaces:
    """The :class:`Spaces` of a registered env id (made once per process, then closed)."""
    env = make_env(env_id)
    try:
        return check_spaces(env)
    finally:
        env.close()


def make_eval_env(env: EnvSpec, train_env: gym.Env) -> gym.Env:
    """A separate instance for evaluation and bias probes (never the training env itself).

    An env instance is deep-copied, so evaluation runs with the same constructor arguments
    and wrappers as training (``gym.make("Pendulum-v1", g=2.0)`` evaluates with g = 2, a
    ``TimeLimit(50)`` wrapper stays); a factory is called again; an id is made again."""
    if isinstance(env, gym.Env):
        try:
            return make_env(copy.deepcopy(env))
        except Exception as exc:
            raise StqeError(
                "cannot make a separate evaluation copy of this env instance "
                f"({type(exc).__name__}: {exc}); pass a factory (e.g. lambda: MyEnv()) instead"
            ) from None
    return make_env(env)


def env_source(env: EnvSpec) -> str:
    """How the env was given: ``id`` (re-creatable from the config) or ``instance``/``factory``
    (only the user can re-create it: loading such a run needs ``env=``)."""
    if isinstance(env, str):
        return "id"
    return "instance" if isinstance(env, gym.Env) else "factory"


def import_env_module(env_id: str) -> str:
    """For a ``module:Name-v0`` id the user gave: import its module (which registers the env)
    and return ``Name-v0``; a module that does not import is a StqeError naming it. Never call
    this with an id read from a file (stqe.rundir.check_file_env)."""
    import importlib

    module, _, name = env_id.partition(":")
    try:
        importlib.import_module(module)
    except Exception as exc:
        raise StqeError(
            f"environment '{env_id}': its module '{module}' does not import "
            f"({type(exc).__name__}: {' '.join(str(exc).split())[:200]})"
        ) from None
    return name


def is_registered(env_id: str) -> bool:
    """Whether ``gym.make(env_id)`` can find the id; a ``module:Name-v0`` id (given by the
    user) imports its module first, and a module that does not import is a StqeError."""
    if ":" in env_id:
        env_id = import_env_module(env_id)
    try:
        gym.spec(env_id)
    except gym.error.Error:
        return False
    return True


def env_name(env: EnvSpec) -> str:
    """A short name for run directories and logs (and the check that ``env`` is an env)."""
    if isinstance(env, str):
        return env
    if not isinstance(env, gym.Env) and not callable(env):
        raise StqeError(
            "env must be a Gymnasium id (e.g. 'Pendulum-v1'), a gymnasium.Env or a factory, "
            f"got {env!r} ({type(env).__name__})"
        )
    spec = getattr(env, "spec", None)
    if spec is not None:
        return str(spec.id)
    return type(env).__name__ if isinstance(env, gym.Env) else getattr(env, "__name__", "env")
