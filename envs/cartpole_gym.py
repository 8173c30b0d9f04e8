"""The batched MuJoCo cart-pole for gymnasium: ids ``rlpipe/cartpole-<task>-v0``.

After ``import envs``, ``gymnasium.make("rlpipe/cartpole-swingup-v0")`` gives one cart-pole of
``envs.MujocoCartpoleEnv`` (dm-control's physics, reward and initial states, to the bit) as a
gymnasium ``Env``, and ``gymnasium.make_vec(id, num_envs=N,
vectorization_mode="vector_entry_point")`` gives a ``VectorEnv`` whose N cart-poles step in one
batched MuJoCo call. The names are shimmy's (``dm_control/cartpole-swingup-v0``) in rlpipe's
namespace. Observation: float32 ``Box(5,)`` (cart position, pole angle cosine and sine, cart and
pole velocity: the order of ``envs.make_env``); action: float32 ``Box(-1, 1, (1,))``, or
``Discrete(K)`` with ``discrete_actions=K``; episodes are truncated (never terminated) after
1000 control steps, ``1000 / action_repeat`` steps. ``reset(seed=s)`` starts where
``envs.make_env("cartpole-<task>", seed=s)`` starts.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector.utils import batch_space

from envs.mujoco_cartpole import MujocoCartpoleEnv
from envs.registry import CARTPOLE_CONTROL_HZ

"""The gymnasium id of each cart-pole task."""

_CONTROL_HZ = int(CARTPOLE_CONTROL_HZ)


def _spaces(env: MujocoCartpoleEnv) -> tuple[gym.spaces.Box, gym.Space[Any]]:
    observation = gym.spaces.Box(-np.inf, np.inf, shape=(5,), dtype=np.float32)
    levels = env._levels
    action: gym.Space[Any]
    if levels is None:
        action = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    else:
        action = gym.spaces.Discrete(len(levels))
    return observation, action


def _action_array(env: MujocoCartpoleEnv, action: Any, num_envs: int) -> np.ndarray:
    """A batch of gymnasium actions as ``step_arrays`` takes them, with the dtype
    ``envs.make_env``'s action spec has (float32 forces, int64 levels)."""
    dtype = np.float32 if env._levels is None else np.int64
    return np.asarray(action, dtype=dtype).reshape(num_envs, 1)


def _check_render_mode(render_mode: str | None) -> None:
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


class CartpoleGymEnv(gym.Env[np.ndarray, Any]):
    """One dm-control cart-pole as a gymnasium ``Env`` (``rlpipe/cartpole-<task>-v0``).

    Args:
        task: balance, balance_sparse, swingup or swingup_sparse.
        action_repeat: control steps (10 ms each) per step, their rewards summed.
        discrete_actions: if given (>= 2), a ``Discrete(K)`` action: K force levels evenly
            spaced in [-1, 1].
        render_mode: None, or ``"rgb_array"``: ``render()`` draws the cart-pole off-screen
            with MuJoCo's renderer (EGL or OSMesa), as ``python -m rlpipe.play`` does.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": _CONTROL_HZ}  # noqa: RUF012

    def __init__(
        self,
        task: str,
        *,
        action_repeat: int = 1,
        discrete_actions: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        _check_render_mode(render_mode)
        self._env = MujocoCartpoleEnv(
            task, num_envs=1, action_repeat=action_repeat, discrete_actions=discrete_actions
        )
        self.observation_space, self.action_space = _spaces(self._env)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": _CONTROL_HZ // action_repeat}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._env._set_seed(seed)
        return self._env.reset_arrays(np.arange(1))[0], {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        observation, reward, truncated = self._env.step_arrays(_action_array(self._env, action, 1))
        return observation[0], float(reward[0]), False, bool(truncated[0]), {}

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from envs.render import frame

        return frame(self._env, 0)


class CartpoleVectorEnv(gym.vector.VectorEnv[np.ndarray, Any, Any]):
    """``num_envs`` dm-control cart-poles stepped in one batched MuJoCo call, as a gymnasium
    ``VectorEnv`` with gymnasium 1.x's ``NEXT_STEP`` autoreset: the step after an episode's end
    resets that env, ignoring its action, and returns its first observation with reward 0 and
    both flags False. Arguments as ``CartpoleGymEnv``'s, plus ``threads`` (MuJoCo threads; the
    results do not depend on them)."""

    metadata = {  # noqa: RUF012
        "render_modes": ["rgb_array"],
        "render_fps": _CONTROL_HZ,
        "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        task: str,
        num_envs: int = 1,
        *,
        action_repeat: int = 1,
        discrete_actions: int | None = None,
        threads: int = 1,
        render_mode: str | None = None,
    ) -> None:
        _check_render_mode(render_mode)
        self._env = MujocoCartpoleEnv(
            task,
            num_envs=num_envs,
            threads=threads,
            action_repeat=action_repeat,
            discrete_actions=discrete_actions,
        )
        self.num_envs = num_envs
        self.single_observation_space, self.single_action_space = _spaces(self._env)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = render_mode
        self._ended = np.zeros(num_envs, dtype=bool)

    def reset(
        self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if isinstance(seed, list):
            seed = seed[0]
        super().reset(seed=seed)
        if seed is not None:
            self._env._set_seed(seed)
        observation = self._env.reset_arrays(np.arange(self.num_envs))
        self._ended[:] = False
        return observation, {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        action = _action_array(self._env, actions, self.num_envs)
        observation, reward32, truncated = self._env.step_arrays(action)
        reward = reward32.astype(np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        if self._ended.any():
            ids = np.flatnonzero(self._ended)
            first = self._env.reset_arrays(ids)
            observation[ids], reward[ids], truncated[ids] = first[ids], 0.0, False
        self._ended = terminated | truncated
        return observation, reward, terminated, truncated, {}

    def render(self) -> tuple[np.ndarray, ...] | None:
        if self.render_mode != "rgb_array":
            return None
        from envs.render import frame

        return tuple(frame(self._env, i) for i in range(self.num_envs))
