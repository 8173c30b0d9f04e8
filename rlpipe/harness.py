"""What every recipe calls the same way around its algorithm: ``setup`` (per-env defaults,
validation, threads and seeds) before anything is built, and ``cli`` (the command line, with
the per-env defaults in ``--help``, and one line on a bad option or a failed run). The rest of
the harness, around the training loop, is ``rlpipe.trainer.Trainer``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import torch

from rlpipe.checkpoint import seed_everything
from rlpipe.config import CommonOptions, EnvDefaults, env_defaults_help, with_env_defaults
from rlpipe.options import cli as run_cli

C = TypeVar("C", bound=CommonOptions)
T = TypeVar("T")


def prepare(cfg: CommonOptions) -> None:
    """Set torch's thread count and seed every RNG, before anything is built."""
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)


def setup(cfg: C, env_defaults: EnvDefaults | None = None) -> C:
    """``cfg`` with the recipe's per-env defaults filled in, validated (``cfg.check()``: an
    ``OptionError`` naming the bad option), with torch's threads set and every RNG seeded."""
    if env_defaults is not None:
        cfg = with_env_defaults(cfg, env_defaults)
    cfg.check()
    prepare(cfg)
    return cfg


def cli(
    main: Callable[[T], Any],
    options: type[T],
    env_defaults: EnvDefaults | None = None,
    doc: str | None = None,
) -> None:
    """Run ``main`` on the options parsed from the command line; ``--help`` shows ``doc`` (the
    recipe's docstring) and the per-env defaults."""
    run_cli(main, options, description=help_text(env_defaults, doc))


def help_text(env_defaults: EnvDefaults | None, doc: str | None) -> str | None:
    """What ``--help`` shows above the options: the recipe's docstring, its per-env defaults."""
    if env_defaults is None:
        return doc
    return f"{doc or ''}\n{env_defaults_help(env_defaults)}"
