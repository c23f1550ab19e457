"""Shared argparse helpers for subcommands (light: no heavy imports)."""

from __future__ import annotations


def add_recipe_args(p, default: str | None = None) -> None:
    """``--recipe NAME|PATH`` and repeatable ``--set key=value``."""
    p.add_argument("--recipe", default=default, help="recipe name (see 'lowlight-mapper recipes') or YAML path")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a recipe field, e.g. --set camera.fx=585 (repeatable)")


def load_recipe_from_args(args):
    from ..config import load_recipe

    return load_recipe(getattr(args, "recipe", None), getattr(args, "overrides", None))
