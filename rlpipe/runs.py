"""A run directory loaded back: its env, its trained policy, and its critic or Q-values.

    from rlpipe.runs import load_run
    run = load_run("runs/ppo-cartpole-swingup-20261215-120000", checkpoint="best")
    env = run.make_env(num_envs=4, seed=0)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        env.rollout(500, run.policy)

A run directory holds ``config.json`` (the recipe and its options), ``env.json`` (the
``envs.make_env`` arguments of its evaluation env), ``checkpoint.pt`` (the last state) and
``best.pt`` (the state of its best evaluation). The networks are rebuilt from ``config.json``
with the builders the recipes use (``rlpipe.models``) and filled from the checkpoint, so nothing
here imports a recipe, and a recipe written outside the repository loads the same way: what
is rebuilt follows the checkpoint's state (``POLICY_STATES``), not the recipe's name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

import envs
from rlpipe.models import make_critic, make_policy, make_q_network, make_q_table

CHECKPOINTS = {"last": "checkpoint.pt", "best": "best.pt"}
POLICY_STATES = (
    "a 'model' with an actor (actor.*, and a critic.* where there is one: make_policy, "
    "make_critic)",
    "a 'qnet' (make_q_network, or make_q_table on the maze)",
)
"""What a checkpoint's state must hold for ``load_run`` to rebuild its policy."""


@dataclass
class LoadedRun:
    """What ``load_run`` rebuilt. ``policy`` samples under exploration and acts greedily (the
    distribution's mode, or the argmax of Q) under ``ExplorationType.DETERMINISTIC``;
    ``critic`` writes ``state_value`` (actor-critic runs with a critic, else None)."""

    dir: Path
    recipe: str
    config: dict[str, Any]
    env_spec: dict[str, Any]
    policy: TensorDictModuleBase
    critic: TensorDictModuleBase | None
    frames: int
    checkpoint: str

    @property
    def env_id(self) -> str:
        return str(self.env_spec["env_id"])

    def make_env(self, *, num_envs: int = 1, seed: int | None = None, **overrides: Any) -> EnvBase:
        """``num_envs`` envs of the run's kind; ``overrides`` replace ``env.json``'s options
        (``backend="mujoco"``, ``max_steps=100``)."""
        return envs.make_env(num_envs=num_envs, seed=seed, **{**self.env_spec, **overrides})


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ValueError(
            f"{path.parent}: no {path.name} (a run directory holds config.json, env.json and "
            "checkpoint.pt; runs of rlpipe older than env.json have none)"
        )
    data: dict[str, Any] = json.loads(path.read_text())
    return data


def _prefixed(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix)}


def _q_policy(
    env: EnvBase, state: dict[str, torch.Tensor], hidden: tuple[int, ...], dueling: bool
) -> TensorDictModuleBase:
    """The Q-table or the Q-network whose state ``state`` is, filled from it."""
    table = make_q_table(env)
    if _same_shapes(table.state_dict(), state):
        table.load_state_dict(state)
        return table
    qnet = make_q_network(env, hidden=hidden, dueling=dueling)
    qnet.load_state_dict(state)
    return qnet


def _same_shapes(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(a[k].shape == b[k].shape for k in a)


def load_run(run_dir: str | Path, *, checkpoint: str = "last") -> LoadedRun:
    """Rebuild the policy of the run in ``run_dir`` from its ``checkpoint``: ``last``
    (``checkpoint.pt``) or ``best`` (``best.pt``, the best periodic evaluation's)."""
    run_dir = Path(run_dir)
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint must be one of {', '.join(CHECKPOINTS)}, got {checkpoint!r}")
    if not run_dir.is_dir():
        raise ValueError(f"run directory {str(run_dir)!r} does not exist")
    config = _read_json(run_dir / "config.json")
    recipe = config.get("recipe")
    spec = _read_json(run_dir / "env.json")
    path = run_dir / CHECKPOINTS[checkpoint]
    if not path.is_file():
        raise ValueError(
            f"{run_dir}: no {path.name} yet (best.pt is written at the first periodic "
            "evaluation, checkpoint.pt at --checkpoint-every and at the end of the run)"
        )
    payload = torch.load(path, weights_only=True, map_location="cpu")
    state = payload["state"]
    model = state.get("model")
    has_actor = isinstance(model, dict) and any(key.startswith("actor.") for key in model)
    if not has_actor and "qnet" not in state:
        raise ValueError(
            f"{run_dir}: recipe {recipe!r} leaves no policy to load: its checkpoint holds "
            f"{', '.join(sorted(state))}, where a policy is {' or '.join(POLICY_STATES)}"
        )
    env = envs.make_env(num_envs=1, **spec)
    hidden = tuple(config.get("hidden", (64, 64)))
    critic: TensorDictModuleBase | None = None
    policy: TensorDictModuleBase
    if has_actor:
        assert isinstance(model, dict)
        actor = make_policy(env, hidden=hidden)
        actor.load_state_dict(_prefixed(model, "actor."))
        policy = actor
        critic_state = _prefixed(model, "critic.")
        if critic_state:
            critic = make_critic(env, hidden=hidden)
            critic.load_state_dict(critic_state)
    else:
        policy = _q_policy(env, state["qnet"], hidden, bool(config.get("dueling", False)))
    env.close()
    return LoadedRun(
        dir=run_dir,
        recipe=str(recipe),
        config=config,
        env_spec=spec,
        policy=policy.eval(),
        critic=None if critic is None else critic.eval(),
        frames=int(payload["frames"]),
        checkpoint=checkpoint,
    )
