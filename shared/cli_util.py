"""Helpers for the ``gsm`` command line that several services share."""

from __future__ import annotations

import argparse
import json
from typing import Any

# what ``ArgumentParser.add_subparsers()`` returns: argparse names its type only privately (_SubParsersAction)
SubParsers = Any
_COMMANDS_ATTR = "_gsm_commands"


def command_subparsers(subparsers: SubParsers, name: str, help: str | None = None, *,
                       parser: argparse.ArgumentParser | None = None, required: bool = True
                       ) -> SubParsers:
    """The sub-commands of ``gsm <name>``, made once and shared: the services add theirs, and the
    evaluation adds the commands that need the simulator (``gsm lift bench``, ``gsm plan explore``, ...).
    ``parser``: a ``gsm <name>`` parser the caller made itself (with arguments of its own)."""
    made = subparsers.__dict__.setdefault(_COMMANDS_ATTR, {})
    if name not in made:
        p = parser if parser is not None else subparsers.add_parser(name, help=help)
        made[name] = p.add_subparsers(dest=f"{name}_command", required=required, metavar="COMMAND")
    return made[name]


def map_subparsers(subparsers: SubParsers) -> SubParsers:
    """The sub-subparsers of ``gsm map``, where mapping, lifting and localization add ``build``, ``lift``
    and ``train`` (and the evaluation ``bench``)."""
    return command_subparsers(subparsers, "map", "build, lift and train maps offline")


def print_report(info: dict, as_json: bool) -> None:
    """A command's result: indented JSON, or one ``key: value`` line per entry."""
    if as_json:
        print(json.dumps(info, indent=2))
    else:
        for k, v in info.items():
            print(f"{k}: {v}")


def parse_floats(text: str, n: int | tuple[int, ...], what: str) -> list[float]:
    """``"1.0,2.5" -> [1.0, 2.5]`` with a clear error for the wrong count or a non-number."""
    counts = (n,) if isinstance(n, int) else n
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must be comma-separated numbers, got {text!r}") from None
    if len(vals) not in counts:
        raise argparse.ArgumentTypeError(f"{what} needs {' or '.join(map(str, counts))} numbers, got {len(vals)}")
    return vals


def add_encoder_args(p: argparse.ArgumentParser, oracle_help: str = "permit the ground-truth oracle encoder") -> None:
    """``--encoder`` (overrides ``GSM_ENCODER_NAME``) and ``--allow-oracle``."""
    from typing import get_args

    from shared.encoders.config import EncoderName

    p.add_argument("--encoder", choices=get_args(EncoderName), default=None, help="override GSM_ENCODER_NAME")
    p.add_argument("--allow-oracle", action="store_true", help=oracle_help)


def encoder_settings(args: argparse.Namespace):
    """:class:`~shared.encoders.EncoderSettings` from the environment and the :func:`add_encoder_args`
    flags."""
    from shared.encoders import EncoderSettings

    kw = {}
    if getattr(args, "encoder", None):
        kw["name"] = args.encoder
    if getattr(args, "allow_oracle", False):
        kw["oracle_allowed"] = True
    if kw.get("name") == "oracle":
        kw["patch_encoder"] = "efficientnet-lite0"  # the oracle has no patch tokens of an RGB image
    return EncoderSettings(**kw)
