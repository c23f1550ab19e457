"""``lowlight-mapper recipes``: list the shipped recipes."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("recipes", help="list the shipped recipes (recipes/*.yaml)")
    p.add_argument("name", nargs="?", help="print this recipe resolved (all fields, defaults filled in)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..config import RECIPE_DIR, dump_recipe, list_recipes, load_recipe

    if args.name:
        print(dump_recipe(load_recipe(args.name, args.overrides)), end="")
        return 0
    rows = list_recipes()
    w = max((len(n) for n, _ in rows), default=4)
    print(f"recipes in {RECIPE_DIR}:")
    for name, desc in rows:
        print(f"  {name:<{w}}  {desc}")
    return 0
