"""Gymnasium's CartPole-v1 stepped in batches: the same equations on N states at once.

Through TorchRL's ``GymEnv`` (one gymnasium env per batch row, in a ``SerialEnv``) nearly all of
CartPole-v1's step is per-step wrapper overhead: the physics is a few float operations. This
env keeps ``[N, 4]`` float64 states in NumPy and applies gymnasium's ``CartPoleEnv.step`` to
all of them at once: the constants are read from a gymnasium ``CartPoleEnv`` instance, the
integrator is its Euler step, reset draws each state from U(-0.05, 0.05), reward is 1 on every
step (the terminating one included), termination at |x| > 2.4 or |theta| > 12 degrees,
truncation after 500 steps (``CartPole-v1``'s ``max_episode_steps``).

``tests/test_cartpole_v1.py`` checks trajectories against gymnasium's own env, step for step.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from envs._batched import (
    TensorStepEnv,
    check_max_steps,
    done_spec,
    reward_spec,
    step_flags,
)


class BatchedCartPoleEnv(TensorStepEnv):
    """``num_envs`` CartPole-v1 instances; batch size ``[num_envs]``.

    Keys as ``envs.make_env("CartPole-v1", backend="gymnasium")`` gives: float32
    ``observation`` ``[4]`` (x, x_dot, theta, theta_dot), int64 ``action`` (0 push left, 1 push
    right), float32 ``reward`` ``[1]``, int64 ``step_count`` and float32 ``episode_reward``.
    """

    def __init__(
        self,
        *,
        num_envs: int = 1,
        max_steps: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        check_max_steps(max_steps)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        reference = CartPoleEnv()
        if reference.kinematics_integrator != "euler":
            raise RuntimeError(f"unexpected integrator {reference.kinematics_integrator!r}")
        self.physics = {
            name: float(getattr(reference, name))
            for name in (
                "gravity",
                "masspole",
                "total_mass",
                "length",
                "polemass_length",
                "force_mag",
                "tau",
                "x_threshold",
                "theta_threshold_radians",
            )
        }
        spec = gym.spec("CartPole-v1")
        limit = int(spec.max_episode_steps or 500)
        self.time_limit_steps = limit if max_steps is None else min(limit, max_steps)
        self._state = np.zeros((num_envs, 4))
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._returns = np.zeros(num_envs, dtype=np.float64)
        self._rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))

        shape = (num_envs,)
        self.full_observation_spec = Composite(
            observation=Unbounded(shape=(*shape, 4), dtype=torch.float32),
            step_count=Bounded(0, self.time_limit_steps, shape=(*shape, 1), dtype=torch.int64),
            episode_reward=Unbounded(shape=(*shape, 1), dtype=torch.float32),
            shape=shape,
            device=self.device,
        )
        self.full_action_spec = Composite(
            action=Categorical(2, shape=shape, dtype=torch.int64),
            shape=shape,
            device=self.device,
        )
        self.full_reward_spec = reward_spec(num_envs, self.device)
        self.full_done_spec = done_spec(num_envs, self.device)

    def _observation(self) -> dict[str, np.ndarray]:
        return {
            "observation": self._state.astype(np.float32),
            "step_count": self._steps[:, None].copy(),
            "episode_reward": self._returns[:, None].astype(np.float32),
        }

    def reset_numpy(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        self._state[ids] = self._rng.uniform(-0.05, 0.05, size=(len(ids), 4))
        self._steps[ids] = 0
        self._returns[ids] = 0.0
        return self._observation()

    def step_numpy(self, action: np.ndarray) -> dict[str, np.ndarray]:
        p = self.physics
        actions = np.asarray(action).reshape(-1)
        right = actions == 1
        if not (right | (actions == 0)).all():
            copy = int(np.flatnonzero(~(right | (actions == 0)))[0])
            raise ValueError(
                f"CartPole-v1 copy {copy} of {len(actions)}: the action is {actions[copy]}, "
                "not 0 (push left) or 1 (push right)"
            )
        x, x_dot, theta, theta_dot = self._state.T
        force = np.where(right, p["force_mag"], -p["force_mag"])
        costheta, sintheta = np.cos(theta), np.sin(theta)
        temp = (force + p["polemass_length"] * np.square(theta_dot) * sintheta) / p["total_mass"]
        thetaacc = (p["gravity"] * sintheta - costheta * temp) / (
            p["length"] * (4.0 / 3.0 - p["masspole"] * np.square(costheta) / p["total_mass"])
        )
        xacc = temp - p["polemass_length"] * thetaacc * costheta / p["total_mass"]
        tau = p["tau"]
        self._state = np.stack(
            (
                x + tau * x_dot,
                x_dot + tau * xacc,
                theta + tau * theta_dot,
                theta_dot + tau * thetaacc,
            ),
            axis=-1,
        )
        x, theta = self._state[:, 0], self._state[:, 2]
        terminated = (np.abs(x) > p["x_threshold"]) | (np.abs(theta) > p["theta_threshold_radians"])
        np.add(self._steps, 1, out=self._steps)
        np.add(self._returns, 1.0, out=self._returns)
        truncated = self._steps >= self.time_limit_steps
        return {
            **self._observation(),
            "reward": np.ones((len(actions), 1), dtype=np.float32),
            **step_flags(terminated, truncated),
        }

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def state(self, index: int) -> np.ndarray:
        """A copy of environment ``index``'s state (x, x_dot, theta, theta_dot)."""
        return self._state[index].copy()

    def set_state(self, index: int, state: np.ndarray) -> None:
        """Put environment ``index`` in ``state`` (x, x_dot, theta, theta_dot), as after a reset."""
        self._state[index] = state
        self._steps[index] = 0
        self._returns[index] = 0.0
