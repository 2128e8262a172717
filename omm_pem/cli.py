"""``omm-pem``: the command line (also ``python -m omm_pem``), DESIGN §6.

Every subcommand takes the experiment options ``--preset``, ``--config FILE`` and ``--set
key=value`` (repeatable), before or after its name. The config is built as: the preset (default:
the library's defaults, i.e. the paper's setting), then the YAML file, then the overrides in order.
Subcommands that read a checkpoint start from the checkpoint's config instead, and ``--set`` changes
it (data paths, evaluation settings). Bad input ends with one line on stderr and exit status 2;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["main", "build_parser", "resolve_config"]

EXIT_USAGE = 2
_EPILOG = "Config keys are dotted paths (train.lr, data.window.bps_points); see docs/cli.md."


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``prog: error: message``) and exit status 2."""

    def error(self, message: str):  # noqa: D102 - argparse's hook
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _experiment_options(parser: argparse.ArgumentParser, prefix: str, default) -> None:
    group = parser.add_argument_group("experiment config")
    group.add_argument("--preset", dest=f"{prefix}preset", default=default, metavar="NAME",
                       help="start from a preset: tiny (tests), quick (minutes on a CPU) or paper (the "
                            "paper's settings); default: the library's defaults, which are the paper's")
    group.add_argument("--config", dest=f"{prefix}config", default=default, metavar="FILE",
                       help="YAML experiment config applied over the preset; keys it omits keep their values")
    group.add_argument("--set", dest=f"{prefix}set", action="append", default=None if default is None else default,
                       metavar="KEY=VALUE", help="override one config key (repeatable), e.g. --set train.lr=1e-3; "
                                                 "unknown keys fail with the closest known ones")  # fmt: skip
    group.add_argument("--debug", dest=f"{prefix}debug", action="store_true", default=default,
                       help="show the full traceback on errors")


def _checkpoint_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", help="a checkpoint (best.pt, last.pt) or a run folder (its best.pt)")


def _window_source(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("input window (one of)")
    group.add_argument("--recording", metavar="FILE", help="a recording: Sequence .npz or MMM .xml")
    group.add_argument("--start", type=float, default=0.0, metavar="SECONDS",
                       help="with --recording: time of the window's first observed frame (default 0)")
    group.add_argument("--side", choices=("left", "right"), default="right",
                       help="with --recording: the arm to mask (default right)")
    group.add_argument("--window", metavar="FILE", help="a window saved by 'forecast --save-window'")


def build_parser() -> argparse.ArgumentParser:
    """The ``omm-pem`` argument parser with all subcommands."""
    from . import __version__
    from .config import MODEL_NAMES, MODULES

    parser = _Parser(prog="omm-pem", description="Bimanual manipulation forecasting with the Object Motion "
                     "Module and the Pose Ensemble Module.", epilog=_EPILOG)  # fmt: skip
    parser.add_argument("--version", action="version", version=f"omm-pem {__version__}")
    _experiment_options(parser, "", None)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser, required=True,
                                help="what to do; omm-pem COMMAND --help explains its options")

    def command(name: str, text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=text, description=text, epilog=_EPILOG)
        _experiment_options(p, "sub_", argparse.SUPPRESS)
        return p

    p = command("synth", "write the synthetic dataset (data.subjects, data.takes, data.seed, data.tasks)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the recordings into")
    p.add_argument("--format", choices=("npz", "mmm"), default="npz",
                   help="npz: Sequence files (data.source=npz reads them); mmm: MMM 2.0 XML (kit_mocap)")
    p.add_argument("--overwrite", action="store_true", help="replace recordings that already exist in --out")

    p = command("train", "train the config's model; writes config.yaml, best.pt, last.pt, metrics.csv")
    p.add_argument("--model", choices=MODEL_NAMES, metavar="NAME",
                   help=f"the network: {', '.join(MODEL_NAMES)} (sets model_name; default: the config's)")
    p.add_argument("--modules", choices=MODULES, metavar="WHICH",
                   help=f"modules retrofitted: {', '.join(MODULES)} (sets modules; the reference model "
                        "takes none or omm+pem)")
    p.add_argument("--out", metavar="DIR", help="run folder (sets train.out_dir)")
    p.add_argument("--resume", action="store_true", help="continue the run in the run folder from last.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")

    p = command("evaluate", "evaluate a checkpoint: the paper's table as results.json/.md/.csv")
    _checkpoint_arg(p)
    p.add_argument("--split", choices=("val", "test"), default="val", help="which split (default val)")
    p.add_argument("--rows", nargs="+", metavar="ROW",
                   help="result rows, e.g. ours 'w/ GT' (default eval.rows); 'w/ GT' and 'ROW w/ GT' (e.g. "
                        "'mtgcn+omm+pem w/ GT') use ground-truth labels")
    p.add_argument("--out", metavar="DIR", help="folder for the results (default: the checkpoint's folder)")
    p.add_argument("--merge", action="store_true", help="add the rows to an existing results.json in --out")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda (default auto)")

    p = command("forecast", "forecast from a recording or a saved window; writes OUT.npz and OUT.json")
    _checkpoint_arg(p)
    _window_source(p)
    p.add_argument("--out", required=True, metavar="PATH", help="output path without suffix")
    p.add_argument("--save-window", metavar="FILE", help="also save the input window (for --window)")

    p = command("visualize", "animated GIF: ground truth beside the prediction, with contact bars")
    _checkpoint_arg(p)
    _window_source(p)
    p.add_argument("--index", type=int, default=None,
                   help="instead of --recording/--window: window INDEX of the validation split")
    p.add_argument("--out", required=True, metavar="FILE", help="the .gif to write")
    p.add_argument("--fps", type=int, default=5, help="frames per second (default 5)")
    p.add_argument("--compare", action="append", metavar="CHECKPOINT",
                   help="also draw this checkpoint's prediction of the same window, in a panel of its own "
                        "(repeatable; its data settings must match the first checkpoint's)")
    p.add_argument("--label", metavar="TEXT", help="panel title of CHECKPOINT (default: from its config, "
                                                    "e.g. 'omm-pem (OMM + PEM)' or 'w/o OMM + PEM')")
    p.add_argument("--compare-label", action="append", metavar="TEXT",
                   help="panel title of each --compare, in order (default: from its config)")

    p = command("bench", "measure inference and training speed on this machine")
    from . import bench

    bench.add_arguments(p)

    p = command("run", "the main job: synthetic data, train ours and the ablation, evaluate, table and GIF")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the data and the training (default 0)")
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted job in --out")
    for name, choice in sub.choices.items():
        choice.set_defaults(command=name)
    return parser


def _merged(args: argparse.Namespace) -> argparse.Namespace:
    """Experiment options given before or after the subcommand, combined (after wins; sets add up)."""
    for key in ("preset", "config"):
        value = getattr(args, f"sub_{key}", None)
        if value is not None:
            setattr(args, key, value)
    args.set = list(args.set or []) + list(getattr(args, "sub_set", None) or [])
    args.debug = bool(args.debug or getattr(args, "sub_debug", False))
    return args


def resolve_config(args: argparse.Namespace):
    """The experiment config of ``args``: preset, then ``--config``, then every ``--set``, then the
    shortcuts ``--model`` and ``--modules`` where the subcommand has them."""
    from .config import ExperimentConfig, apply_overrides, load_config, preset

    config = preset(args.preset) if args.preset else ExperimentConfig()
    if args.config:
        config = load_config(args.config, base=config)
    shortcuts = [f"{key}={value}" for key, value in (("model_name", getattr(args, "model", None)),
                                                     ("modules", getattr(args, "modules", None))) if value]
    return apply_overrides(config, list(args.set or []) + shortcuts)


def main(argv: list[str] | None = None) -> int:
    """Run ``omm-pem`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status.

    Without ``argv`` this is the process's own command line, which ``train`` may start again with
    malloc's tunables (see ``train.malloc_hugepages`` and ``train.malloc_tcache``); with ``argv``
    it never does."""
    args = _merged(build_parser().parse_args(argv))
    args.own_command_line = argv is None
    from .cli_commands import COMMANDS

    try:
        return int(COMMANDS[args.command](args) or 0)
    except KeyboardInterrupt:
        print("omm-pem: interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError) as exc:
        if args.debug:
            raise
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"omm-pem {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
