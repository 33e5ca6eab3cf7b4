"""``qftjax config``: list and print the shipped configurations."""
from __future__ import annotations

from qftjax.config import load_config, shipped_config_text, shipped_configs

NAME = "config"
HELP = "list, show or check configurations (shipped presets or your own TOML)"


def add_arguments(p):
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    sub.add_parser("list", help="names of the shipped configs")
    s = sub.add_parser("show", help="print a shipped config (copy it to start your own)")
    s.add_argument("name")
    c = sub.add_parser("check", help="validate a config file and report the first error")
    c.add_argument("path")


def run(args) -> int:
    if args.action == "list":
        for n in shipped_configs():
            print(n)
    elif args.action == "show":
        print(shipped_config_text(args.name), end="")
    else:
        cfg = load_config(args.path)
        print(f"{args.path}: OK ({cfg.name}: {len(cfg.specs)} specs, {len(cfg.frequencies_rad_s)} design "
              f"frequencies, parameters {list(cfg.plant.box.names)})")
    return 0
