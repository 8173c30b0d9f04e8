"""What every recipe calls the same way around its algorithm: ``parse`` (the command line, with
the per-env defaults in ``--help``, checked before torch is imported), ``setup`` (per-env
defaults, validation, threads and seeds) before anything is built, and ``run`` (one line on a
bad option or a failed run). A recipe's end::

    if __name__ == "__main__":
        cfg = parse(Options, ENV_DEFAULTS, __doc__)  # above its heavy imports
    ...
    if __name__ == "__main__":
        run(main, cfg)

The rest of the harness, around the training loop, is ``rlpipe.trainer.Trainer``. This module
imports torch only when ``setup`` runs."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any, TypeVar

from rlpipe.clock import mark
from rlpipe.config import (
    CommonOptions,
    EnvDefaults,
    EnvDefaultsError,
    env_defaults_help,
    with_env_defaults,
)
from rlpipe.options import OptionError, run
from rlpipe.options import parse as parse_options

C = TypeVar("C", bound=CommonOptions)

__all__ = ["cli", "help_text", "parse", "prepare", "resolve", "run", "setup"]


def prepare(cfg: CommonOptions) -> None:
    """Check that ``--device`` is there, set torch's thread count and seed every RNG, before
    anything is built."""
    import torch

    from rlpipe.checkpoint import seed_everything

    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise OptionError(f"--device {cfg.device}: CUDA is not available on this machine")
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)


def resolve(cfg: C, env_defaults: EnvDefaults | None = None) -> C:
    """``cfg`` with the recipe's per-env defaults filled in and validated (``cfg.check()``: an
    ``OptionError`` naming the bad option); nothing imported, nothing built."""
    if env_defaults is not None:
        cfg = with_env_defaults(cfg, env_defaults)
    cfg.check()
    return cfg


def setup(cfg: C, env_defaults: EnvDefaults | None = None) -> C:
    """``resolve``, then torch's threads set and every RNG seeded (``prepare``). The process's
    age then is its start-up's ``imports`` mark (``rlpipe.clock``)."""
    mark("imports")
    cfg = resolve(cfg, env_defaults)
    prepare(cfg)
    return cfg


def parse(
    options: type[C],
    env_defaults: EnvDefaults | None = None,
    doc: str | None = None,
    args: list[str] | None = None,
) -> C:
    """The options on the command line (``args``, default ``sys.argv``), ``resolve``d:
    ``--help`` shows ``doc`` (the recipe's docstring) and the per-env defaults, and a bad
    option exits 2 with one line naming it, both before the recipe's heavy imports."""
    cfg = parse_options(options, help_text(env_defaults, doc), args)
    try:
        return resolve(cfg, env_defaults)
    except OptionError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    except EnvDefaultsError as error:
        print(f"error in the recipe: {error}", file=sys.stderr)
        raise SystemExit(1) from None


def cli(
    main: Callable[[C], Any],
    options: type[C],
    env_defaults: EnvDefaults | None = None,
    doc: str | None = None,
) -> None:
    """``parse`` the command line, then ``run`` ``main`` on it: for a recipe whose module
    imports torch at its top."""
    run(main, parse(options, env_defaults, doc))


def help_text(env_defaults: EnvDefaults | None, doc: str | None) -> str | None:
    """What ``--help`` shows above the options: the recipe's docstring, its per-env defaults."""
    if env_defaults is None:
        return doc
    return f"{doc or ''}\n{env_defaults_help(env_defaults)}"
