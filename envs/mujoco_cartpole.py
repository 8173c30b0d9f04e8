"""dm-control's cart-pole stepped in batches directly with MuJoCo: same physics, far faster
(``benchmarks/results/throughput.md``).

TorchRL's ``DMControlEnv`` spends nearly all of its time outside the physics. This env steps N
copies of dm-control's own cart-pole model (``dm_control.suite.cartpole.get_model_and_assets``)
with ``mujoco.batch.Batch``, which runs a thread pool over one state row per simulation and is
bit-identical to a loop over one ``MjData`` each. Everything else is dm-control's, vectorised:

- reset: ``mj_resetData``, the task's initial-state distribution, then ``mj_forward``
  (``Physics.reset_context``);
- step: ``ctrl = action``, then ``mj_step`` (the same ``qpos`` and ``qvel`` as dm-control's
  legacy ``Physics.step``, ``mj_step2`` then ``mj_step1``);
- observations: ``position`` = (cart position, pole angle cosine, sine), ``velocity`` =
  ``qvel``. dm-control reads the cosine and sine from the pole's ``xmat``, which needs the
  position stage after every step (a share of the step's physics); here they are
  ``cos`` and ``sin`` of the hinge's ``qpos``, the same values to 2e-16;
- rewards: ``Balance.get_reward`` through dm-control's own ``tolerance``;
- episodes: truncated (never terminated) after ``time_limit / timestep`` = 1000 steps;
- ``action_repeat=K``: each step applies the action for K of those control steps and returns
  the sum of their rewards, so an episode is 1000 / K steps and its return is still in
  [0, 1000] (the "action repeat" of PlaNet and DrQ on the Control Suite);
- ``discrete_actions=K``: the action is an index into K evenly spaced force levels, as
  ``envs.DiscreteActions`` gives on the dm-control backend.

It also counts steps, sums the episode's reward and maps discrete actions itself
(``step_count``, ``episode_reward``), so ``envs.make_env`` adds no transform to it: a TorchRL
transform costs more a step than the physics (``benchmarks/throughput.py`` measures one).

``tests/test_mujoco_cartpole.py`` checks observations and rewards against ``dm_control.suite``
for 1000 steps of every task.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np
import torch
from dm_control.utils import rewards
from mujoco import batch as mujoco_batch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from envs._batched import (
    TensorStepEnv,
    check_max_steps,
    done_spec,
    reward_spec,
    step_flags,
)
from envs.registry import CONTROL_STEPS

_TASKS: dict[str, tuple[bool, bool]] = {
    "balance": (False, False),
    "balance_sparse": (False, True),
    "swingup": (True, False),
    "swingup_sparse": (True, True),
}


def _suite_dir() -> Path:
    spec = importlib.util.find_spec("dm_control")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("envs needs dm-control: pip install dm-control")
    return Path(spec.submodule_search_locations[0]) / "suite"


_SUITE = _suite_dir()
_CART_RANGE = (-0.25, 0.25)
_ANGLE_COSINE_RANGE = (0.995, 1)
"""dm_control.suite.cartpole.Balance's sparse bounds (tests/test_mujoco_cartpole.py compares)."""


def model_and_assets() -> tuple[bytes, dict[str, bytes]]:
    """``dm_control.suite.cartpole.get_model_and_assets()``: the model XML and the suite's
    common assets, read from dm-control's package files without importing ``dm_control.suite``
    (which imports every domain of the suite, a large part of each process's start)."""
    assets = {
        f"./common/{name}": (_SUITE / "common" / name).read_bytes()
        for name in ("materials.xml", "skybox.xml", "visual.xml")
    }
    return (_SUITE / "cartpole.xml").read_bytes(), assets


_GAUSSIAN_SCALE = np.sqrt(-2 * np.log(0.1))
"""dm-control's gaussian ``tolerance`` scale for its default value 0.1 at the margin."""


def _gaussian_tolerance(x: np.ndarray, margin: float) -> np.ndarray:
    """``rewards.tolerance(x, margin=margin)``: 1 at x = 0, 0.1 at |x| = margin."""
    return np.exp(-0.5 * (np.abs(x) / margin * _GAUSSIAN_SCALE) ** 2)


def check_action_repeat(action_repeat: object) -> None:
    """A ValueError unless ``action_repeat`` is an int >= 1 that divides ``CONTROL_STEPS``."""
    if not isinstance(action_repeat, int) or action_repeat < 1 or CONTROL_STEPS % action_repeat:
        raise ValueError(
            f"action_repeat must be an int >= 1 that divides the {CONTROL_STEPS}-step time "
            f"limit (1, 2, 4, 5, 8, 10...), got {action_repeat!r}"
        )


class MujocoCartpoleEnv(TensorStepEnv):
    """``num_envs`` dm-control cart-poles stepped together by MuJoCo; batch size ``[num_envs]``.

    Keys as ``envs.make_env`` gives on the ``dm_control`` backend: dm-control's float64
    ``position`` (3) and ``velocity`` (2), float32 ``observation`` (the two concatenated),
    float32 ``action`` in [-1, 1] (``[1]``), float32 ``reward`` (``[1]``), int64 ``step_count``
    and float32 ``episode_reward`` (``[1]`` each). Environments whose episode ended reset on
    their own through TorchRL's ``_reset`` mask. ``step_numpy`` and ``reset_numpy`` do the same on
    NumPy arrays (``envs._batched.TensorStepEnv``).

    Args:
        task: balance, balance_sparse, swingup or swingup_sparse.
        num_envs: number of cart-poles stepped together.
        threads: MuJoCo threads stepping the batch (0: one per CPU). Results do not depend on it.
        max_steps: truncate episodes after this many steps, if earlier than dm-control's time
            limit (None: the time limit, 1000 / ``action_repeat`` steps).
        action_repeat: control steps (10 ms each) per step, with the same action; their
            rewards are summed. It must divide the 1000-step time limit.
        discrete_actions: if given (>= 2), the action is an int64 index ``k`` with a
            ``Categorical`` spec, applying force ``low + k (high - low) / (K - 1)``; the same
            float32 levels as ``envs.DiscreteActions``.
        device: where the returned tensors live (the physics runs on the CPU).
    """

    def __init__(
        self,
        task: str,
        *,
        num_envs: int = 1,
        threads: int = 1,
        max_steps: int | None = None,
        action_repeat: int = 1,
        discrete_actions: int | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if task not in _TASKS:
            raise ValueError(f"unknown cart-pole task {task!r}; known: {', '.join(_TASKS)}")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if not isinstance(threads, int) or threads < 0:
            raise ValueError(f"threads must be an int >= 0 (0: one per CPU), got {threads!r}")
        check_max_steps(max_steps)
        if discrete_actions is not None and (
            not isinstance(discrete_actions, int) or discrete_actions < 2
        ):
            raise ValueError(f"discrete_actions must be an int >= 2, got {discrete_actions!r}")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.task = task
        self._swing_up, self._sparse = _TASKS[task]
        xml, assets = model_and_assets()
        self.mj_model = mujoco.MjModel.from_xml_string(xml, assets)
        check_action_repeat(action_repeat)
        self.action_repeat = action_repeat
        self.time_limit_steps = CONTROL_STEPS // action_repeat
        if max_steps is not None:
            self.time_limit_steps = min(self.time_limit_steps, max_steps)
        self._batch = mujoco_batch.Batch(self.mj_model, nsim=num_envs, nthread=threads)
        self._qpos = self._batch.bind("qpos")
        self._qvel = self._batch.bind("qvel")
        self._ctrl = self._batch.bind("ctrl")
        self._substeps = {
            "qpos": np.zeros((num_envs, action_repeat, self.mj_model.nq)),
            "qvel": np.zeros((num_envs, action_repeat, self.mj_model.nv)),
        }
        """``qpos`` and ``qvel`` after each control step of the current step (the reward reads
        them), written by ``Batch.rollout``."""
        self._steps = np.zeros(num_envs, dtype=np.int64)
        self._returns = np.zeros(num_envs, dtype=np.float64)
        self._rng = np.random.default_rng(int(torch.randint(0, 2**62, ()).item()))

        shape = (num_envs,)
        low, high = self.mj_model.actuator_ctrlrange[0]
        self.full_observation_spec = Composite(
            position=Unbounded(shape=(*shape, 3), dtype=torch.float64),
            velocity=Unbounded(shape=(*shape, 2), dtype=torch.float64),
            observation=Unbounded(shape=(*shape, 5), dtype=torch.float32),
            step_count=Bounded(0, self.time_limit_steps, shape=(*shape, 1), dtype=torch.int64),
            episode_reward=Unbounded(shape=(*shape, 1), dtype=torch.float32),
            shape=shape,
            device=self.device,
        )
        self._levels: np.ndarray | None = None
        action: Bounded | Categorical
        if discrete_actions is None:
            action = Bounded(float(low), float(high), shape=(*shape, 1), dtype=torch.float32)
        else:
            levels = torch.linspace(float(low), float(high), discrete_actions, dtype=torch.float32)
            self._levels = levels.numpy()
            action = Categorical(discrete_actions, shape=shape, dtype=torch.int64)
        self.full_action_spec = Composite(action=action, shape=shape, device=self.device)
        self.full_reward_spec = reward_spec(num_envs, self.device)
        self.full_done_spec = done_spec(num_envs, self.device)

    def _initial_state(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``Balance.initialize_episode`` for ``count`` envs: qpos ``[count, 2]``, qvel."""
        rng, nv = self._rng, self.mj_model.nv
        qpos = np.empty((count, self.mj_model.nq))
        if self._swing_up:
            qpos[:, 0] = 0.01 * rng.standard_normal(count)
            qpos[:, 1] = np.pi + 0.01 * rng.standard_normal(count)
        else:
            qpos[:, 0] = rng.uniform(-0.1, 0.1, count)
            qpos[:, 1] = rng.uniform(-0.034, 0.034, count)
        qvel = 0.01 * rng.standard_normal((count, nv))
        return qpos, qvel

    def _reward(
        self, cart: np.ndarray, angle: np.ndarray, pole_velocity: np.ndarray, force: np.ndarray
    ) -> np.ndarray:
        """``Balance._get_reward`` for every env and control step at once (``[K, N]`` float64
        from ``[K, N]`` states and the ``[N]`` forces applied; or ``[T, K, N]`` and ``[T, 1,
        N]``): dm-control's ``rewards.tolerance`` calls written out for bounds (0, 0), the same
        operations on the same values (bit-identical, tested), without its per-call argument
        checks."""
        cosine = np.cos(angle)
        if self._sparse:
            cart_in_bounds = rewards.tolerance(cart, _CART_RANGE)
            angle_in_bounds = rewards.tolerance(cosine, _ANGLE_COSINE_RANGE)
            return np.asarray(cart_in_bounds * angle_in_bounds)
        upright = (cosine + 1) / 2
        centered = (1 + _gaussian_tolerance(cart, margin=2)) / 2
        force = np.abs(force)
        control = np.where(force < 1, 1 - force**2, 0.0)
        small_control = (4 + control) / 5
        small_velocity = (1 + _gaussian_tolerance(pole_velocity, margin=5)) / 2
        return np.asarray(upright * small_control * small_velocity * centered)

    def _state(self) -> np.ndarray:
        """``[N, 5]`` float64: cart position, pole angle cosine and sine, cart and pole velocity."""
        state = np.empty((self.batch_size[0], 5))
        state[:, 0] = self._qpos[:, 0]
        np.cos(self._qpos[:, 1], out=state[:, 1])
        np.sin(self._qpos[:, 1], out=state[:, 2])
        state[:, 3:] = self._qvel
        return state

    def _observation(self) -> dict[str, np.ndarray]:
        state = self._state()
        return {
            "position": state[:, :3],
            "velocity": state[:, 3:],
            "observation": state.astype(np.float32),
            "step_count": self._steps[:, None].copy(),
            "episode_reward": self._returns[:, None].astype(np.float32),
        }

    def _reset_physics(self, ids: np.ndarray) -> None:
        if len(ids):
            self._batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
            self._qpos[ids], self._qvel[ids] = self._initial_state(len(ids))
            self._batch.forward(ids)
            self._steps[ids] = 0
            self._returns[ids] = 0.0

    def reset_numpy(self, ids: np.ndarray) -> dict[str, np.ndarray]:
        self._reset_physics(ids)
        return self._observation()

    def _apply(self, action: np.ndarray) -> None:
        """Set ``ctrl`` to ``action`` (``[N, 1]``: forces, or level indices)."""
        if self._levels is None:
            if not np.isfinite(action).all():
                copy = int(np.flatnonzero(~np.isfinite(action).reshape(-1))[0])
                raise ValueError(
                    f"cart-pole copy {copy} of {len(action)}: the action (force) is "
                    f"{action.reshape(-1)[copy]}, not a finite number; MuJoCo would reset that "
                    "copy (dm-control raises PhysicsError on it)"
                )
            self._ctrl[:] = action
        else:
            self._ctrl[:] = self._levels[action]

    def _advance(self, action: np.ndarray) -> np.ndarray:
        """Apply ``action`` (``[N, 1]``: forces, or level indices) for ``action_repeat`` control
        steps; count the step and its reward. The step's reward, ``[N]`` float64."""
        self._apply(action)
        # The K control steps in one call into MuJoCo, recording the states the reward reads.
        substeps = self._batch.rollout(
            self.action_repeat, record=("qpos", "qvel"), out=self._substeps
        )
        qpos, qvel = substeps["qpos"], substeps["qvel"]
        rewards = self._reward(qpos[..., 0].T, qpos[..., 1].T, qvel[..., 1].T, self._ctrl[:, 0])
        # Summed as C-ordered [K, N] rows: in the order of the control steps, whatever K is.
        reward = np.ascontiguousarray(rewards).sum(0)
        # In place: ``self._steps += 1`` would go through nn.Module.__setattr__ on every step.
        np.add(self._steps, 1, out=self._steps)
        np.add(self._returns, reward, out=self._returns)
        return reward

    def step_numpy(self, action: np.ndarray) -> dict[str, np.ndarray]:
        reward = self._advance(np.asarray(action).reshape(self.batch_size[0], 1))
        truncated = self._steps >= self.time_limit_steps
        return {
            **self._observation(),
            "reward": reward[:, None].astype(np.float32),
            **step_flags(np.zeros_like(truncated), truncated),
        }

    def step_arrays(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The gymnasium step (``envs.CartpoleVectorEnv``): the new float32 ``observation``
        ``[N, 5]``, float32 ``reward`` ``[N]`` and ``truncated`` ``[N]``, the values
        ``step_numpy`` gives, without the entries gymnasium does not use (taking them from
        ``step_numpy`` is slower). ``action``: ``[N]`` or
        ``[N, 1]``, float forces or (with ``discrete_actions``) integer levels."""
        reward = self._advance(np.asarray(action).reshape(self.batch_size[0], 1))
        truncated = self._steps >= self.time_limit_steps
        return self._state().astype(np.float32), reward.astype(np.float32), truncated

    def step_returns(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        observation, _, done = self.step_arrays(action)
        return observation, self._returns.astype(np.float32), done

    def returns_numpy(
        self, act: Callable[[np.ndarray], np.ndarray], observation: np.ndarray, steps: int
    ) -> np.ndarray | None:
        """``TensorStepEnv.returns_numpy``: each step records its control steps' states and
        its forces, and every reward is computed in one call at the end, with the operations
        and the float64 sums of ``steps`` calls of ``step_returns``, in their order (the same
        returns, tested); None where an episode would end before the last step."""
        if (self._steps + steps > self.time_limit_steps).any():
            return None
        n, k = self.batch_size[0], self.action_repeat
        qpos = np.empty((steps, n, k, self.mj_model.nq))
        qvel = np.empty((steps, n, k, self.mj_model.nv))
        force = np.empty((steps, 1, n))
        for t in range(steps):
            self._apply(np.asarray(act(observation)).reshape(n, 1))
            force[t, 0] = self._ctrl[:, 0]
            self._batch.rollout(k, record=("qpos", "qvel"), out={"qpos": qpos[t], "qvel": qvel[t]})
            observation = self._state().astype(np.float32)
        rewards = self._reward(
            qpos[..., 0].transpose(0, 2, 1),
            qpos[..., 1].transpose(0, 2, 1),
            qvel[..., 1].transpose(0, 2, 1),
            force,
        )
        # As _advance sums and counts: each step's control steps in order, then the steps'.
        per_step = np.ascontiguousarray(rewards).sum(1)
        self._returns[:] = np.concatenate([self._returns[None], per_step]).cumsum(0)[-1]
        np.add(self._steps, steps, out=self._steps)
        return self._returns.astype(np.float32).astype(np.float64)

    def reset_arrays(self, ids: np.ndarray) -> np.ndarray:
        """Reset envs ``ids``; every env's float32 ``observation`` ``[N, 5]``, a new array."""
        return self.reset_numpy(ids)["observation"]

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def physics_state(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(qpos, qvel)`` copies of environment ``index``."""
        return self._qpos[index].copy(), self._qvel[index].copy()

    def set_physics_state(self, index: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put environment ``index`` in state ``(qpos, qvel)``, as after a reset to it."""
        self._batch.reset([index], stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[index], self._qvel[index] = qpos, qvel
        self._batch.forward([index])
        self._steps[index] = 0
        self._returns[index] = 0.0
