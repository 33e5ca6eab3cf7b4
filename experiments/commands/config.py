"""``qftjax config``: list, print and check configurations (all three without JAX: ``check``
validates every section into plain records, :func:`sims.study.check_study`)."""
from __future__ import annotations

from qftjax.config.files import shipped_config_text
from sims.configs import STUDY_PRESETS, shipped_studies

NAME = "config"
HELP = "list, show or check configurations (shipped presets or your own TOML)"


def add_arguments(p):
    sub = p.add_subparsers(dest="action", metavar="ACTION")
    sub.required = True
    sub.add_parser("list", help="names of the shipped configs (quadrotor studies and QFT textbook problems)")
    s = sub.add_parser("show", help="print a shipped config (copy it to start your own)")
    s.add_argument("name")
    c = sub.add_parser("check", help="validate a whole config file (every section) and report the first error")
    c.add_argument("path")


def light(args) -> bool:
    """Every action is light: ``list`` and ``show`` only read files, ``check`` validates the whole
    study in NumPy (no JAX object is built), so the CLI skips its JAX and plotting set-up."""
    return True


def run(args) -> int:
    if args.action == "list":
        for n in shipped_studies():
            print(n)
    elif args.action == "show":
        print(shipped_config_text(args.name, STUDY_PRESETS), end="")
    else:
        from sims.study import check_study
        st = check_study(args.path)
        _check_tool_sections(st)
        cfg = st.problem
        plant = "derived from [vehicle], " + st.axis + " axis" if "plant" not in _tables(st.text) else "[plant]"
        print(f"{args.path}: OK ({cfg.name}: {len(cfg.specs)} specs, {len(cfg.frequencies_rad_s)} design "
              f"frequencies, plant {plant}, parameters {list(cfg.plant.box.names)}, "
              f"loop {'continuous only' if cfg.loop is None else f'{cfg.loop.rate_hz:g} Hz'}, "
              f"sha256 {st.sha256[:12]})")
    return 0


def _tables(text: str) -> set:
    import tomllib
    return set(tomllib.loads(text)) if text else set()


def _check_tool_sections(st) -> None:
    """What the commands read beyond the study loader, with their messages: ``[tuning]`` (as
    ``qftjax tune`` parses it) and the certificate seed against the tuning's seeds."""
    from qftjax.errors import QFTInputError
    from optimize.joint.config import tuning_config
    from sims.montecarlo.config import certify_seeds, check_fresh_seed
    try:
        tuning = tuning_config(st)
        used = certify_seeds(st)
        used.update({f"tuning.seeds.{k}": v for k, v in tuning.seeds.items()})
        check_fresh_seed(st.certify.seed, used)
    except QFTInputError as exc:
        raise exc.in_file(st.source) from None
