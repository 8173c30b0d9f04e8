"""Checkpoints and RNG state: a run's checkpoint layout (``Checkpoints``: resume, payload,
save), atomic writes, loads that refuse another recipe's file, another network shape or another
env, and the Python, NumPy and torch RNG states in a ``weights_only`` form."""

from __future__ import annotations

import json
import os
import random
import sys
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from rlpipe.options import NonFiniteError, OptionError


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def rng_state() -> dict[str, Any]:
    """Python, NumPy and torch RNG states in a form ``torch.load(weights_only=True)`` accepts."""
    kind, keys, position, has_gauss, cached = np.random.get_state(legacy=True)
    return {
        "python": random.getstate(),
        "numpy": [kind, torch.from_numpy(np.array(keys)), position, has_gauss, cached],
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    kind, keys, *rest = state["numpy"]
    np.random.set_state((kind, keys.numpy(), *rest))
    torch.set_rng_state(state["torch"])


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` atomically and durably: to a temporary file, flushed and fsynced, then
    renamed over ``path``, then the directory fsynced. A write that fails part-way leaves the
    previous file as it was; after a power loss ``path`` holds the old file or the new one,
    whole (without the fsyncs the rename can reach the disk before the data, leaving an empty
    file under the new name)."""
    tmp = path.with_suffix(".pt.tmp")
    try:
        with open(tmp, "wb") as handle:
            torch.save(payload, handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
        fsync_directory(path.parent)
    finally:
        tmp.unlink(missing_ok=True)


def fsync_directory(directory: Path) -> None:
    """Make a rename or a new file in ``directory`` durable (where the system allows it)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def load_checkpoint(
    path: Path,
    *,
    recipe: str,
    shapes: dict[str, Any],
    env: str = "",
    env_spec: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Load a checkpoint written by ``recipe`` for networks of these parameter ``shapes``;
    ``env`` describes the env these options make (``env_description``), for the error when the
    checkpoint's networks were made for another. ``env_spec`` (``rlpipe.run_envs.env_spec``):
    the env these options make, refused unless it is the one the run was trained on (its
    ``env_spec`` entry, or its run directory's ``env.json``), whatever backend steps it."""
    try:
        payload = torch.load(path, weights_only=True, map_location="cpu")
    except Exception:
        raise OptionError(
            f"--resume {path}: not a readable checkpoint (truncated, or not written by rlpipe)"
        ) from None
    if not isinstance(payload, dict) or "recipe" not in payload:
        raise OptionError(f"--resume {path}: not an rlpipe checkpoint")
    if payload["recipe"] != recipe:
        raise OptionError(
            f"--resume {path}: written by recipe {payload['recipe']!r}, not {recipe!r}"
        )
    if payload.get("shapes") != shapes:
        saved = payload.get("env") or _env_of_run(path.parent)
        raise OptionError(
            f"--resume {path}: its networks do not match these options: made for {saved}, "
            f"these options make {env or 'other networks'} (a different --env, "
            "--discrete-actions or --hidden)"
        )
    if env_spec is not None:
        check_same_env(path, payload.get("env_spec") or _spec_of_run(path.parent), env_spec)
    return payload


def check_same_env(path: Path, saved: dict[str, Any] | None, spec: dict[str, Any]) -> None:
    """Refuse to resume ``path`` on ``spec`` where its run was trained on the env ``saved``
    (None: the run does not say), naming what differs. The backend may differ: it steps the
    same env."""
    if saved is None:
        return
    saved, spec = _comparable(saved), _comparable(spec)
    differ = sorted(key for key in {*saved, *spec} if saved.get(key) != spec.get(key))
    if differ:
        shown = ", ".join(f"{k} {saved.get(k)!r} there, {spec.get(k)!r} here" for k in differ)
        raise OptionError(
            f"--resume {path}: the run was trained on another env ({shown}); resume it with "
            "the options it was started with (its config.json), or start a new run"
        )


def _comparable(spec: dict[str, Any]) -> dict[str, Any]:
    """``spec`` as JSON gives it back (tuples as lists), less its backend."""
    return {k: v for k, v in json.loads(json.dumps(spec)).items() if k != "backend"}


def _spec_of_run(run_dir: Path) -> dict[str, Any] | None:
    """The env spec that ``run_dir``'s ``env.json`` holds (checkpoints before ``env_spec``
    was stored), or None."""
    try:
        spec = json.loads((run_dir / "env.json").read_text())
    except (OSError, ValueError):
        return None
    return spec if isinstance(spec, dict) else None


def check_finite(state: dict[str, Any], frames: int) -> None:
    """Raise ``NonFiniteError`` if a parameter or buffer of a module in ``state`` holds a NaN
    or an infinity (at ``frames``): such a state is not worth a checkpoint."""
    for name, obj in state.items():
        if not isinstance(obj, torch.nn.Module):
            continue
        for key, tensor in obj.state_dict().items():
            if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
                raise NonFiniteError(
                    f"parameter {name}.{key} is not finite at frame {frames}; the last "
                    "checkpoint, written before it, is kept (a lower --lr may help)"
                )


def _env_of_run(run_dir: Path) -> str:
    """The env id that ``run_dir``'s ``env.json`` names (checkpoints before ``env`` was
    stored), or "another env"."""
    spec = _spec_of_run(run_dir)
    return str(spec["env_id"]) if spec is not None and "env_id" in spec else "another env"


def env_description(env_id: str, env: Any) -> str:
    """``cartpole-balance (observation 5, 3 actions)``: what a run's networks are made for."""
    spec = env.action_spec_unbatched
    actions = f"{int(spec.n)} actions" if hasattr(spec, "n") else f"action {tuple(spec.shape)}"
    observation = int(env.observation_spec["observation"].shape[-1])
    return f"{env_id} (observation {observation}, {actions})"


def parameter_shapes(module: torch.nn.Module) -> dict[str, list[int]]:
    return {name: list(p.shape) for name, p in module.state_dict().items()}


class Stateful(Protocol):
    def state_dict(self) -> Any: ...

    def load_state_dict(self, state: Any, /) -> Any: ...


class Checkpoints:
    """A run's checkpoint layout: the ``state`` objects (``state_dict``/``load_state_dict``),
    the network shapes and the env they were made for, and the RNG. ``resume(path)`` loads
    a checkpoint into the objects (refused for another recipe, shape or env) and returns its
    payload; ``payload(**progress)`` is what a save writes; ``save(path, payload)`` writes it
    atomically, and a write that fails (a full disk) keeps the previous file, warns once and
    lets the run go on."""

    def __init__(
        self, recipe: str, state: dict[str, Stateful], *, env: str, env_spec: dict[str, Any]
    ) -> None:
        self.recipe, self.state, self.env, self.env_spec = recipe, state, env, env_spec
        modules = {k: v for k, v in state.items() if isinstance(v, torch.nn.Module)}
        self.shapes = {k: parameter_shapes(v) for k, v in modules.items()}
        self._warned = False

    def resume(self, path: Path) -> dict[str, Any]:
        payload = load_checkpoint(
            path, recipe=self.recipe, shapes=self.shapes, env=self.env, env_spec=self.env_spec
        )
        for name, obj in self.state.items():
            obj.load_state_dict(payload["state"][name])
        set_rng_state(payload["rng"])
        return payload

    def payload(self, **progress: Any) -> dict[str, Any]:
        """The state's objects, the RNG and the run's ``progress`` (frames, counters...)."""
        return {
            "recipe": self.recipe,
            "shapes": self.shapes,
            "env": self.env,
            "env_spec": self.env_spec,
            "state": {name: obj.state_dict() for name, obj in self.state.items()},
            **progress,
            "rng": rng_state(),
        }

    def save(self, path: Path, payload: dict[str, Any]) -> None:
        try:
            save_checkpoint(path, payload)
        except OSError as error:
            if not self._warned:
                print(
                    f"warning: could not write {path} ({error}); kept the previous one",
                    file=sys.stderr,
                )
                self._warned = True
