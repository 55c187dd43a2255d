"""Options several ``mentalsim`` commands share.

A campaign's: each option of ``campaign create`` and ``enqueue`` that is a field of
:class:`mentalsim.factory.jobs.CampaignSpec` carries its name (``--max-scenes`` is
``max_scenes``), so the spec validates them, once, as it does the API's."""

from __future__ import annotations

import argparse
from typing import Any


def flag(field: str) -> str:
    """The option of a spec field: ``max_scenes`` -> ``--max-scenes``."""
    return "--" + field.replace("_", "-")


def add_campaign_options(parser: argparse.ArgumentParser) -> None:
    """The options of every campaign; one left out takes the spec's default."""
    unset = argparse.SUPPRESS
    parser.add_argument("--variants", type=int, default=unset, help="variants per scene (5)")
    parser.add_argument("--repetitions", type=int, default=unset, help="plans per variant (100)")
    parser.add_argument("--seed", type=int, default=unset, help="seed of the scenes (0)")
    parser.add_argument("--noise", type=float, default=unset, help="noise scale of the plans (1)")
    parser.add_argument(
        "--types", default=unset, help="comma-separated object types (default: the scenario's)"
    )


def campaign_spec(args, **fields: Any):
    """The :class:`~mentalsim.factory.jobs.CampaignSpec` of a command's options, ``fields``
    overriding them; a bad one raises :class:`~mentalsim.factory.jobs.CampaignSpecError`
    naming its option."""
    from mentalsim.factory.jobs import CampaignSpec, campaign_spec

    options = {f: getattr(args, f) for f in CampaignSpec.__pydantic_fields__ if hasattr(args, f)}
    if options.get("types"):
        options["types"] = options["types"].split(",")
    return campaign_spec(spelling=flag, **(options | fields))


def add_actions(commands, name: str, help_: str):
    """The subparsers of ``mentalsim NAME ACTION``."""
    parser = commands.add_parser(name, help=help_)
    return parser.add_subparsers(dest="action", required=True, metavar="ACTION")
