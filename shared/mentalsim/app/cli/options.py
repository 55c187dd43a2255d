"""Options and option groups several ``mentalsim`` commands share (``positive``, ``scale``: the
main parser's argument types, :mod:`mentalsim.app.cli.main`)."""

from __future__ import annotations


def add_planning(parser, *, positive, scale=None) -> None:
    """How each base scene is planned: ``--variants``, ``--repetitions``, ``--seed`` and, given
    ``scale``, ``--noise``."""
    parser.add_argument("--variants", type=positive, default=5, help="variants per scene")
    parser.add_argument("--repetitions", type=positive, default=100, help="plans per variant")
    parser.add_argument("--seed", type=int, default=0)
    if scale is not None:
        parser.add_argument("--noise", type=scale, default=1.0, help="noise scale of the plans")


def add_actions(commands, name: str, help_: str):
    """The subparsers of ``mentalsim NAME ACTION``."""
    parser = commands.add_parser(name, help=help_)
    return parser.add_subparsers(dest="action", required=True, metavar="ACTION")
