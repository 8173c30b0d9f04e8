"""The grid maze: layout parsing, exact model, sampled dynamics, Gymnasium id, rendering."""

import gymnasium as gym
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from tensordict import TensorDict
from torchrl.data import Composite
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_env_specs

import envs
from envs.maze import ACTIONS, MazeEnv, MazeModel

UP, DOWN, LEFT, RIGHT = (ACTIONS.index(a) for a in ("up", "down", "left", "right"))


def test_default_layout_is_the_chapters_maze():
    model = MazeModel.from_layout()
    assert (model.width, model.height, model.num_states) == (4, 3, 11)
    assert model.kinds[model.index(4, 3)] == "goal"
    assert model.kinds[model.index(4, 2)] == "pit"
    with pytest.raises(ValueError, match=r"\(2, 2\) is not a cell"):
        model.index(2, 2)
    assert model.coords(model.index(3, 1)) == (3, 1)
    assert model.terminal.sum().item() == 2


def test_model_rewards_and_rows():
    model = MazeModel.from_layout(step_reward=-2.0, goal_reward=5.0, pit_reward=-7.0)
    goal, pit, free = model.index(4, 3), model.index(4, 2), model.index(1, 1)
    assert model.R[goal].tolist() == [5.0] * 4
    assert model.R[pit].tolist() == [-7.0] * 4
    assert model.R[free].tolist() == [-2.0] * 4
    assert model.P[model.terminal].abs().sum() == 0
    sums = model.P[~model.terminal].sum(-1)
    assert torch.allclose(sums, torch.ones_like(sums))


def test_slip_probabilities_by_hand():
    model = MazeModel.from_layout(slip=0.2)
    s = model.index(1, 1)
    # up: (1,2) with 0.8; slips left (border: stay) and right ((2,1)) with 0.1 each
    row = model.P[s, UP]
    assert row[model.index(1, 2)].item() == pytest.approx(0.8)
    assert row[s].item() == pytest.approx(0.1)
    assert row[model.index(2, 1)].item() == pytest.approx(0.1)
    # (3,2) right moves into the pit with 0.8
    assert model.P[model.index(3, 2), RIGHT, model.index(4, 2)].item() == pytest.approx(0.8)
    # (1,2) right is the wall at (2,2): stays with 0.8, slips up to (1,3) and down to (1,1)
    row = model.P[model.index(1, 2), RIGHT]
    assert row[model.index(1, 2)].item() == pytest.approx(0.8)
    assert row[model.index(1, 3)].item() == pytest.approx(0.1)
    assert row[model.index(1, 1)].item() == pytest.approx(0.1)


def test_sampled_transitions_match_p():
    slip, n = 0.3, 20_000
    model = MazeModel.from_layout(slip=slip)
    for s in range(model.num_states):
        if model.terminal[s]:
            continue
        env = MazeEnv(slip=slip, num_envs=n, start=model.coords(s))
        env.set_seed(s)
        env.reset()
        for a in range(4):
            env.reset()
            out = env.step(env.reset().set("action", torch.full((n,), a)))
            counts = torch.bincount(out["next", "cell"], minlength=model.num_states)
            freq = counts.double() / n
            tolerance = 5 * (model.P[s, a] * (1 - model.P[s, a]) / n).sqrt() + 1e-12
            assert ((freq - model.P[s, a]).abs() <= tolerance).all(), (s, a, freq, model.P[s, a])
            assert torch.all(out["next", "reward"] == -1.0)
            assert not out["next", "terminated"].any()


def test_the_gymnasium_maze_samples_p_with_the_same_dynamics():
    """MazeGymEnv steps with MazeEnv's MazeDynamics, one np_random draw a step."""
    slip, n = 0.3, 4000
    model = MazeModel.from_layout(slip=slip)
    s, a = model.index(1, 2), RIGHT
    env = gym.make(envs.GYM_ID, slip=slip, start=model.coords(s)).unwrapped
    env.reset(seed=0)
    counts = torch.zeros(model.num_states)
    for _ in range(n):
        env.reset()
        cell, reward, terminated, truncated, _ = env.step(a)
        counts[cell] += 1
        assert (reward, terminated, truncated) == (-1.0, False, False)
    freq = counts.double() / n
    tolerance = 5 * (model.P[s, a] * (1 - model.P[s, a]) / n).sqrt() + 1e-12
    assert ((freq - model.P[s, a]).abs() <= tolerance).all(), (freq, model.P[s, a])
    again = gym.make(envs.GYM_ID, slip=slip).unwrapped
    first = [again.reset(seed=5)[0], *(again.step(UP)[0] for _ in range(20))]
    assert first == [again.reset(seed=5)[0], *(again.step(UP)[0] for _ in range(20))]


def test_terminal_cells_exit_with_their_reward():
    env = MazeEnv(num_envs=4, start=(4, 3))
    td = env.reset().set("action", torch.tensor([UP, DOWN, LEFT, RIGHT]))
    out = env.step(td)["next"]
    assert out["reward"].squeeze(-1).tolist() == [10.0] * 4
    assert out["terminated"].all() and out["done"].all() and not out["truncated"].any()
    pit = MazeEnv(num_envs=1, start=(4, 2))
    out = pit.step(pit.reset().set("action", torch.tensor([UP])))["next"]
    assert out["reward"].item() == -10.0 and out["terminated"].item()


def test_walk_to_the_goal_collects_the_chapter_return():
    env = MazeEnv(start=(2, 1))
    td = env.reset()
    rewards = []
    for a in (RIGHT, UP, UP, RIGHT, RIGHT):
        td = env.step(td.set("action", torch.tensor([a])))
        rewards.append(td["next", "reward"].item())
        td = td["next"]
    assert rewards == [-1.0, -1.0, -1.0, -1.0, 10.0]
    assert td["terminated"].item()
    discounted = sum(r * 0.9**t for t, r in enumerate(rewards))
    assert discounted == pytest.approx(3.122, abs=1e-3)


def test_start_distribution():
    model = MazeModel.from_layout()
    env = MazeEnv(num_envs=11_000)
    env.set_seed(0)
    counts = torch.bincount(env.reset()["cell"], minlength=11)
    assert counts.min() > 850 and counts.max() < 1150
    nonterminal = MazeEnv(num_envs=1000, start="nonterminal").reset()["cell"]
    assert not model.terminal[nonterminal].any()
    with_s = MazeEnv(num_envs=50, layout="S..G\n.#.P").reset()["cell"]
    assert torch.all(with_s == 0)
    with pytest.raises(ValueError, match="start must be None"):
        MazeEnv(start="anywhere")
    with pytest.raises(ValueError, match="no 'S' cell"):
        MazeEnv(start="layout")


def test_partial_reset_leaves_other_envs_alone():
    env = MazeEnv(num_envs=2, start=(1, 1))
    td = env.reset()
    td = env.step(td.set("action", torch.tensor([UP, RIGHT])))["next"]
    moved = td["cell"].clone()
    reset = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    assert reset["cell"].tolist() == [env.model.index(1, 1), moved[1].item()]


def test_max_steps_truncates_and_counts():
    # the goal is 8 steps away, so 4 random steps can never terminate
    env = envs.make_env("maze", layout="S.......G", num_envs=3, max_steps=4, seed=0)
    rollout = env.rollout(4, break_when_any_done=False)
    assert rollout["next", "step_count"].squeeze(-1)[0].tolist() == [1, 2, 3, 4]
    assert rollout["next", "truncated"].squeeze(-1).sum(-1).tolist() == [1, 1, 1]
    assert rollout["next", "truncated"][:, -1].all() and rollout["next", "done"][:, -1].all()
    assert not rollout["next", "terminated"].any()


class _TransformedMaze(EnvBase):
    """The maze as it was built before it stepped on arrays: ``MazeDynamics`` on a TorchRL env
    with no counters, drawing from its generator as ``MazeEnv`` does; ``envs.make_env`` then
    added TorchRL's ``StepCounter`` and ``RewardSum``."""

    def __init__(self, num_envs, seed, **options):
        super().__init__(batch_size=torch.Size([num_envs]))
        maze = MazeEnv(num_envs=num_envs, **options)
        self.model, self._dynamics, self._starts = maze.model, maze._dynamics, maze._start_cells
        spec = maze.full_observation_spec
        self.full_observation_spec = Composite(
            observation=spec["observation"], cell=spec["cell"], shape=self.batch_size
        )
        self.full_action_spec = maze.full_action_spec
        self.full_reward_spec, self.full_done_spec = maze.full_reward_spec, maze.full_done_spec
        self._rng = torch.Generator().manual_seed(seed)
        self._cell = torch.zeros(num_envs, dtype=torch.int64)

    def _entries(self, **flags):
        one_hot = torch.nn.functional.one_hot(self._cell, self.model.num_states).float()
        flags = {
            "terminated": flags.get("terminated", torch.zeros(self.batch_size[0], 1, dtype=bool))
        }
        flags |= {"truncated": torch.zeros_like(flags["terminated"])}
        flags |= {"done": flags["terminated"].clone()}
        return TensorDict(
            {"cell": self._cell.clone(), "observation": one_hot, **flags}, self.batch_size
        )

    def _reset(self, tensordict=None, **kwargs):
        starts = self._starts[
            torch.randint(len(self._starts), self.batch_size, generator=self._rng)
        ]
        reset = None if tensordict is None else tensordict.get("_reset", None)
        self._cell = starts if reset is None else torch.where(reset.reshape(-1), starts, self._cell)
        return self._entries()

    def _step(self, tensordict):
        u = torch.rand(self.batch_size, generator=self._rng)
        self._cell, reward, exits = self._dynamics.step(self._cell, tensordict["action"], u)
        return self._entries(terminated=exits[:, None]).set("reward", reward[:, None])

    def _set_seed(self, seed):
        pass


@pytest.mark.parametrize(
    ("slip", "max_steps", "start"), [(0.0, 100, None), (0.2, 7, "uniform"), (0.3, None, None)]
)
def test_the_maze_steps_on_arrays_as_torchrls_counters_on_the_maze_would(slip, max_steps, start):
    """``MazeEnv`` counts steps and returns itself, so that it steps on arrays with no
    transform: TorchRL's ``Collector`` gives the batches, to the bit, that it gives on the maze
    with TorchRL's ``StepCounter`` and ``RewardSum`` (random actions from the same seed; the
    episodes end by exits, truncation and both)."""
    from torchrl.collectors import Collector
    from torchrl.envs import RewardSum, StepCounter, TransformedEnv

    options = {"slip": slip, "start": start}
    reference = TransformedEnv(_TransformedMaze(16, 3, **options))
    reference.append_transform(StepCounter(max_steps=max_steps))
    reference.append_transform(RewardSum())
    batches = {}
    for name, env in (
        ("counters", reference),
        ("maze", envs.make_env("maze", num_envs=16, max_steps=max_steps, seed=3, **options)),
    ):
        torch.manual_seed(1)
        collector = Collector(env, None, frames_per_batch=160, total_frames=800)
        batches[name] = torch.cat(list(collector), 0).exclude("collector")
        collector.shutdown()
    ours, theirs = batches["maze"], batches["counters"]
    assert set(ours.keys(True, True)) == set(theirs.keys(True, True))
    assert ours["next", "done"].sum() > 16, "episodes ended"
    for key in theirs.keys(True, True):
        assert ours[key].dtype == theirs[key].dtype and torch.equal(ours[key], theirs[key]), key


def test_same_seed_same_rollout():
    def run(seed):
        env = envs.make_env("maze", num_envs=4, slip=0.3, seed=seed, max_steps=20)
        torch.manual_seed(123)
        return env.rollout(20, break_when_any_done=False)["next", "cell"]

    assert torch.equal(run(1), run(1))
    assert not torch.equal(run(1), run(2))


def test_check_env_specs_on_maze_variants():
    check_env_specs(envs.make_env("maze", num_envs=1, seed=0))
    check_env_specs(envs.make_env("maze", num_envs=5, slip=0.2, max_steps=10, seed=0))
    check_env_specs(MazeEnv(layout="S.G\n.#P\n...", num_envs=2))


@pytest.mark.parametrize(
    ("layout", "message"),
    [
        ("..G\n.x.", r"row 2, column 2: unknown character 'x'"),
        ("...G\n..\n....", r"row 2 has 2 columns but row 1 has 4"),
        ("##G\n#PG", r"no free cell"),
        ("...\n.#.", r"no terminal cell"),
        ("\n  \n", r"layout is empty"),
        ("..Q", r"neither an existing file nor a one-row layout"),
    ],
)
def test_bad_layouts_are_named(layout, message):
    with pytest.raises(ValueError, match=message):
        MazeModel.from_layout(layout)


def test_layout_from_file(tmp_path):
    path = tmp_path / "corridor.txt"
    path.write_text("S..G\n")
    assert MazeModel.from_layout(path).kinds == ("start", "free", "free", "goal")
    assert MazeModel.from_layout(str(path)).num_states == 4
    with pytest.raises(ValueError, match="does not exist"):
        MazeModel.from_layout(tmp_path / "missing.txt")
    (tmp_path / "bad.txt").write_text("S.\n.G.\n")
    with pytest.raises(ValueError, match="row 2 has 3 columns"):
        MazeModel.from_layout(tmp_path / "bad.txt")


def test_bad_slip_is_named():
    with pytest.raises(ValueError, match="slip must be a probability"):
        MazeModel.from_layout(slip=1.5)


@pytest.mark.parametrize("max_steps", [0, 2.5])
def test_a_bad_step_limit_is_named(max_steps):
    with pytest.raises(
        ValueError, match=rf"max_steps must be None or an int >= 1, got {max_steps}"
    ):
        MazeEnv(max_steps=max_steps)


def test_render_text_and_plot():
    model = MazeModel.from_layout()
    assert model.render_text(agent=model.index(1, 1)) == "...G\n.#.P\nA..."
    V = torch.arange(11, dtype=torch.float64)
    policy = torch.full((11,), RIGHT)
    lines = model.render_text(values=V, policy=policy).splitlines()
    assert len(lines) == 3 and "→" in lines[0] and lines[0].rstrip().endswith("G")
    ax = model.plot(V, policy, title="test")
    texts = [t.get_text() for t in ax.texts]
    assert len(texts) == 11 and any(t.startswith("G") for t in texts)
    assert sum("→" in t for t in texts) == 9
    walker = MazeEnv(start=(1, 1))
    walker.reset()
    assert walker.render_text() == "...G\n.#.P\nA..."


def test_gymnasium_registered_id():
    env = gym.make(envs.GYM_ID, slip=0.1, render_mode="ansi", max_episode_steps=50)
    gym_check_env(env.unwrapped)
    obs, _ = env.reset(seed=3)
    assert 0 <= obs < 11
    total, done, steps = 0.0, False, 0
    while not done:
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        total += reward
        done = terminated or truncated
        steps += 1
    assert steps <= 50 and isinstance(env.render(), str)
    det = gym.make(envs.GYM_ID, start=(2, 1))
    det.reset(seed=0)
    rewards = [det.step(a)[1] for a in (RIGHT, UP, UP, RIGHT, RIGHT)]
    assert rewards == [-1.0, -1.0, -1.0, -1.0, 10.0]
