"""Cart-pole environments: dm-control's MuJoCo cart-pole and gymnasium's CartPole-v1.

dm-control's cart-pole episodes last 1000 control steps and end by truncation, never by
termination; per-step reward is in [0, 1]. CartPole-v1 (the chapter's "balance bar") terminates
when the pole falls and is truncated at 500 steps.
"""

from __future__ import annotations

import functools

import torch
from torchrl.data import Bounded, Categorical, Composite
from torchrl.envs import (
    CatTensors,
    Compose,
    DMControlEnv,
    DoubleToFloat,
    FrameSkipTransform,
    GymEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    Transform,
    TransformedEnv,
)

from envs._batched import TensorStepTransformedEnv
from envs.cartpole_v1 import BatchedCartPoleEnv
from envs.mujoco_cartpole import MujocoCartpoleEnv, check_action_repeat
from envs.registry import DMC_TASKS


class DiscreteActions(Transform):
    """Turn a one-dimensional bounded continuous action into ``num_actions`` categorical choices.

    Choice ``k`` applies force level ``low + k * (high - low) / (num_actions - 1)``: evenly spaced
    levels including both bounds (for [-1, 1] and 3 choices: -1, 0, +1). The outside action is an
    int64 index with a ``Categorical`` spec, which ``QValueActor`` accepts.

    TorchRL's own ``ActionDiscretizer`` produces a ``MultiCategorical`` spec that ``QValueActor``
    rejects (torchrl issue 2615; ``tests/test_envs.py`` shows it), and places levels at bin
    midpoints, so it never applies the full force.
    """

    def __init__(self, num_actions: int) -> None:
        if num_actions < 2:
            raise ValueError(f"discrete_actions must be an int >= 2, got {num_actions}")
        super().__init__(in_keys_inv=["action"], out_keys_inv=["action"])
        self.num_actions = num_actions
        self.register_buffer("levels", torch.zeros(num_actions))
        self._levels_set = False

    def _inv_apply_transform(self, action: torch.Tensor) -> torch.Tensor:
        if not self._levels_set and self.parent is not None:
            # TorchRL runs transform_input_spec when the specs are first read: a step before
            # that (env.step on a fresh env) would otherwise apply zero force.
            self._set_levels(self.parent.full_action_spec["action"])
        return self.levels[action.long()].unsqueeze(-1)

    def _set_levels(self, continuous: object) -> None:
        if not isinstance(continuous, Bounded) or continuous.shape[-1] != 1:
            raise ValueError(
                f"DiscreteActions needs a bounded one-dimensional action, got {continuous}"
            )
        low = float(continuous.space.low.flatten()[0])
        high = float(continuous.space.high.flatten()[0])
        self.levels = torch.linspace(
            low, high, self.num_actions, dtype=continuous.dtype, device=continuous.device
        )
        self._levels_set = True

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        continuous = input_spec["full_action_spec", "action"]
        self._set_levels(continuous)
        input_spec["full_action_spec", "action"] = Categorical(
            self.num_actions,
            shape=continuous.shape[:-1],
            dtype=torch.int64,
            device=continuous.device,
        )
        return input_spec


def make_dmc_cartpole(
    task: str,
    *,
    num_envs: int,
    device: torch.device | str,
    max_steps: int | None = None,
    backend: str = "mujoco",
    threads: int | None = None,
    discrete_actions: int | None = None,
    action_repeat: int = 1,
) -> TransformedEnv:
    """dm-control's cart-pole ``task``, batch ``[num_envs]``.

    Keys: dm-control's ``position`` (3) and ``velocity`` (2) in float64 as they are, a float32
    ``observation`` (the two concatenated), float32 ``action`` in [-1, 1] (or an int64 index with
    ``discrete_actions=K``) and float32 ``reward``.

    Args:
        backend: ``"mujoco"`` steps all envs in one ``mujoco.batch.Batch`` (``MujocoCartpoleEnv``,
            the same physics, much faster; it also maps ``discrete_actions`` itself);
            ``"dm_control"`` runs TorchRL's ``DMControlEnv`` per env in a ``SerialEnv``, with
            ``DiscreteActions`` for ``discrete_actions``.
        threads: MuJoCo threads for the ``mujoco`` backend (default 1; 0: one per CPU).
        action_repeat: apply each action for this many 10 ms control steps and sum their
            rewards (it must divide the 1000-step episode); ``max_steps`` counts these longer
            steps. The ``dm_control`` backend repeats with TorchRL's ``FrameSkipTransform``.
    """
    if task not in DMC_TASKS:
        raise ValueError(f"unknown cart-pole task {task!r}; known: {', '.join(DMC_TASKS)}")
    if backend == "mujoco":
        return TensorStepTransformedEnv(
            MujocoCartpoleEnv(
                task,
                num_envs=num_envs,
                threads=1 if threads is None else threads,
                max_steps=max_steps,
                action_repeat=action_repeat,
                discrete_actions=discrete_actions,
                device=device,
            )
        )
    if backend != "dm_control":
        raise ValueError(f"backend must be 'mujoco' or 'dm_control', got {backend!r}")
    if threads is not None:
        raise ValueError("threads applies to backend='mujoco' only, not 'dm_control'")
    check_action_repeat(action_repeat)
    make_one = functools.partial(DMControlEnv, "cartpole", task, device=device)
    env = TransformedEnv(
        SerialEnv(num_envs, make_one),
        Compose(
            CatTensors(["position", "velocity"], "observation", del_keys=False),
            DoubleToFloat(in_keys=["observation", "reward"], in_keys_inv=["action"]),
        ),
    )
    if action_repeat > 1:
        env.append_transform(FrameSkipTransform(action_repeat))
    add_episode_counters(env, max_steps)
    if discrete_actions is not None:
        env.append_transform(DiscreteActions(discrete_actions))
    return env


def add_episode_counters(env: TransformedEnv, max_steps: int | None) -> TransformedEnv:
    """Append TorchRL's ``StepCounter`` (truncating at ``max_steps``) and ``RewardSum``."""
    env.append_transform(StepCounter(max_steps=max_steps))
    env.append_transform(RewardSum())
    return env


def make_gym_cartpole(
    *,
    num_envs: int,
    device: torch.device | str,
    max_steps: int | None = None,
    backend: str = "numpy",
) -> TransformedEnv:
    """Gymnasium's CartPole-v1, batch ``[num_envs]``.

    ``backend="numpy"`` (default): ``envs.cartpole_v1.BatchedCartPoleEnv``, gymnasium's
    equations on all states at once; ``"gymnasium"``: one gymnasium env per row through TorchRL's
    ``GymEnv`` in a ``SerialEnv`` (far slower). ``action`` is an int64 index
    (0 push left, 1 push right); ``observation`` float32 ``[4]``.
    """
    if backend == "numpy":
        return TensorStepTransformedEnv(
            BatchedCartPoleEnv(num_envs=num_envs, max_steps=max_steps, device=device)
        )
    if backend != "gymnasium":
        raise ValueError(f"backend must be 'numpy' or 'gymnasium', got {backend!r}")
    make_one = functools.partial(
        GymEnv, "CartPole-v1", categorical_action_encoding=True, device=device
    )
    return add_episode_counters(TransformedEnv(SerialEnv(num_envs, make_one)), max_steps)


def cartpole_observations(
    angle: torch.Tensor,
    angular_velocity: torch.Tensor,
    *,
    cart_position: float = 0.0,
    cart_velocity: float = 0.0,
) -> torch.Tensor:
    """dm-control cart-pole observations ``[..., 5]`` (cart position, cos, sin of the pole
    angle, cart velocity, angular velocity) for pole ``angle`` (radians, 0 upright) and
    ``angular_velocity`` (broadcast together), cart position and velocity fixed."""
    angle, angular_velocity = torch.broadcast_tensors(angle, angular_velocity)
    return torch.stack(
        [
            torch.full_like(angle, cart_position),
            angle.cos(),
            angle.sin(),
            torch.full_like(angle, cart_velocity),
            angular_velocity,
        ],
        dim=-1,
    ).float()
