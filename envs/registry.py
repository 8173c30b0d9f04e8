"""One record per environment id: what the rest of the code asks about an env without building it
(its family, the backends that step it, its default force levels, its episode limit, the return
its runs aim for, its control rate and the backend it is drawn with). Standard library only, so
that a recipe checks its options against these records before torch is imported;
``envs.make_env`` builds the envs themselves."""

from __future__ import annotations

from dataclasses import dataclass

CONTROL_STEPS = 1000
"""Control steps of a dm-control cart-pole episode: its 10 s time limit over the 10 ms step."""

CARTPOLE_CONTROL_HZ = 100.0
"""dm-control's cart-pole acts every 10 ms of simulated time."""

DMC_TASKS: tuple[str, ...] = ("balance", "balance_sparse", "swingup", "swingup_sparse")
"""dm-control's cart-pole tasks, each the env id ``cartpole-<task>``."""

MAZE_MAX_STEPS = 100
"""Recipes truncate maze episodes here: a poor policy could otherwise wander for ever."""

GYM_IDS: dict[str, str] = {task: f"rlpipe/cartpole-{task}-v0" for task in DMC_TASKS}
"""The gymnasium id of each cart-pole task (``gymnasium.make`` after ``import envs``)."""

GYM_ID = "rlpipe/Maze-v0"
"""The maze's gymnasium id."""


@dataclass(frozen=True)
class EnvRecord:
    """What is known of env ``env_id`` before it is built."""

    env_id: str
    family: str
    """``cartpole`` for the four dm-control tasks, else the id itself."""
    backends: tuple[str, ...]
    """What may step it (``--backend``), the default first; empty: one implementation only."""
    make_options: tuple[str, ...]
    """The per-env keyword options ``envs.make_env`` accepts for it."""
    episode_steps: int
    """The most steps of an episode in a recipe, at one control step per action."""
    discrete_actions: int | None = None
    """The force levels a cart-pole task acts with by default (None: not a cart-pole task)."""
    goal: float | None = None
    """The evaluation return a run counts as having reached its goal at (None: judged
    otherwise, the maze by its exact solution)."""
    control_hz: float = 1.0
    """Control steps per second of the simulated time (a video at this rate, one frame per
    step, plays in real time; the maze's is a pace to watch, it has no clock)."""
    render_backend: str | None = None
    """The backend ``envs.render`` draws it with (None: the env draws itself)."""


_MAZE_OPTIONS = ("layout", "slip", "step_reward", "goal_reward", "pit_reward", "start")
_DMC_OPTIONS = ("backend", "threads", "discrete_actions", "action_repeat")

ENVS: dict[str, EnvRecord] = {
    "maze": EnvRecord("maze", "maze", (), _MAZE_OPTIONS, MAZE_MAX_STEPS, control_hz=4.0),
    **{
        f"cartpole-{task}": EnvRecord(
            f"cartpole-{task}",
            "cartpole",
            ("mujoco", "dm_control"),
            _DMC_OPTIONS,
            CONTROL_STEPS,
            discrete_actions=5 if "swingup" in task else 3,
            goal=850.0 if "swingup" in task else 950.0,
            control_hz=CARTPOLE_CONTROL_HZ,
            render_backend="mujoco",
        )
        for task in DMC_TASKS
    },
    "CartPole-v1": EnvRecord(
        "CartPole-v1",
        "CartPole-v1",
        ("numpy", "gymnasium"),
        ("backend",),
        500,
        goal=475.0,
        control_hz=50.0,
        render_backend="numpy",
    ),
}
"""Every env id's record."""

ENV_IDS: tuple[str, ...] = tuple(ENVS)


def env_record(env_id: str) -> EnvRecord:
    """The record of ``env_id``; a ValueError naming the known ids for any other."""
    try:
        return ENVS[env_id]
    except KeyError:
        raise ValueError(f"unknown env id {env_id!r}; known ids: {', '.join(ENV_IDS)}") from None


GOALS: dict[str, float] = {env_id: r.goal for env_id, r in ENVS.items() if r.goal is not None}
"""Evaluation return a run counts as having reached its goal at (``time_to_goal_s``)."""


def register_gymnasium() -> None:
    """Register the maze's and the cart-pole tasks' gymnasium ids (idempotent); their classes
    are imported when an env is made."""
    import gymnasium as gym

    if GYM_ID not in gym.registry:
        gym.register(id=GYM_ID, entry_point="envs.maze_gym:MazeGymEnv")
    for task, env_id in GYM_IDS.items():
        if env_id not in gym.registry:
            gym.register(
                id=env_id,
                entry_point="envs.cartpole_gym:CartpoleGymEnv",
                vector_entry_point="envs.cartpole_gym:CartpoleVectorEnv",
                kwargs={"task": task},
                disable_env_checker=False,
            )
