"""The ``gpskit`` command. Options of ``train`` are generated from the config dataclasses (their
field docstrings are the help): the run's, with the task's recommended settings as defaults, and
the chosen algorithm's. User errors end in a one-line message and exit status 2. Every command
first sets the math libraries' thread count (``--threads N``, else ``GPSKIT_THREADS``, else 1)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import logging
import shlex
import sys
import time
import typing
from pathlib import Path

import numpy as np

from gpskit import __version__
from gpskit._arrays import _put
from gpskit.algorithms import ALGORITHMS
from gpskit.experiment.config import (GYM_PREFIX, GymConfig, RunConfig, field_docs, flat_hints, from_dict, is_gym_task,
                                      is_inline, recommended_settings)
from gpskit.experiment.methods import DEFAULT_ALGOS, parse_counts, parse_methods, parse_sweeps
from gpskit.sampling import WorkersLostError
from gpskit.tasks.base import Recommended, RenderError, SimulationError, Task
from gpskit.tasks.registry import TASKS, task_class
from gpskit.threads import DEFAULT, ENV, set_threads, threads_from_env

EXIT_USER_ERROR = 2


class UserError(Exception):
    """An error to report in one line (bad input, missing files)."""


def _check_at_least(args, lo: int, *names: str) -> None:
    """Refuse an integer option below ``lo`` (None: not given)."""
    for name in names:
        value = getattr(args, name, None)
        if value is not None and value < lo:
            raise UserError(f"{_flag(name)}: expected an integer >= {lo}, got {value}")


def _leaves(cls, defaults=None, prefix: str = ""):
    """(dest, type hint, default, docstring) of every option of a config dataclass: the fields of
    inline sections as the enclosing section's own, nested sections under ``field.``; dests are
    dotted paths into config.json (:func:`gpskit.experiment.config.to_dict`)."""
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    defaults = cls() if defaults is None else defaults
    for f in dataclasses.fields(cls):
        hint, default = hints[f.name], getattr(defaults, f.name)
        if is_inline(f):
            yield from _leaves(hint, default, prefix)
        elif dataclasses.is_dataclass(hint):
            yield from _leaves(hint, default, f"{prefix}{f.name}.")
        else:
            yield prefix + f.name, hint, default, docs.get(f.name, "")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _help(doc: str, default) -> str:
    # argparse %-formats help strings: escape the docstrings' own percent signs.
    return f"{doc} (default: {'none' if default == '' else default})".replace("%", "%%")


def _add_option(parser, flag: str, dest: str, hint, helptext: str, **kw) -> None:
    opts = dict(dest=dest, default=argparse.SUPPRESS, help=helptext)
    if typing.get_origin(hint) is typing.Literal:
        opts.update(choices=list(typing.get_args(hint)))
    elif hint is bool:
        opts.update(action=argparse.BooleanOptionalAction)
    elif hint in (int, float, str):
        opts.update(type=hint, metavar=hint.__name__.upper())
    parser.add_argument(flag, **{**opts, **kw})


#: RunConfig fields whose defaults are the task's (Task.recommended).
RECOMMENDED = tuple(f.name for f in dataclasses.fields(Recommended) if f.name != "settings")


def add_run_options(parser, names, defaults: RunConfig | None = None, recommended_for: str | None = None) -> None:
    """One option per field of RunConfig named in ``names`` (a nested section's fields as
    ``--section.field``, in a group of their own). ``recommended_for``: the task whose
    recommended settings (:attr:`gpskit.tasks.base.Task.recommended`) the defaults are."""
    hints, docs = typing.get_type_hints(RunConfig), field_docs(RunConfig)
    defaults = RunConfig() if defaults is None else defaults
    for f in dataclasses.fields(RunConfig):
        if f.name not in names:
            continue
        hint, default = hints[f.name], getattr(defaults, f.name)
        if dataclasses.is_dataclass(hint):
            group = parser.add_argument_group(docs.get(f.name, f.name).rstrip("."))
            for dest, h, d, doc in _leaves(hint, default, f"{f.name}."):
                _add_option(group, _flag(dest), dest, h, _help(doc, d))
            continue
        helptext = _help(docs.get(f.name, ""), default)
        if f.name in RECOMMENDED:
            helptext = helptext.replace("(default: ", f"(default for {recommended_for}: " if recommended_for
                                        else "(default: the task's recommendation, else ")
        _add_option(parser, _flag(f.name), f.name, hint, helptext,
                    **(dict(choices=sorted(ALGORITHMS), metavar=None) if f.name == "algo" else {}))


class _OtherAlgorithm(argparse.Action):
    """An option of an algorithm other than the run's: refused, naming the algorithm it is for."""

    def __init__(self, option_strings, dest, owners: str = "", chosen: str = "", **kw):
        super().__init__(option_strings, dest, **kw)
        self.owners, self.chosen = owners, chosen

    def __call__(self, parser, namespace, values, option_string=None):
        parser.error(f"{option_string}: an option of --algo {self.owners}, and this run's algorithm is {self.chosen}; "
                     f"give --algo {self.owners.split(' ')[0]} to set it (gpskit train TASK --algo NAME --help "
                     "lists that algorithm's options)")


def add_train_options(parser, task: str | None, algo: str, algo_given: bool) -> None:
    """The options of ``gpskit train TASK``: the run's (defaults: the task's recommended
    settings) and those of the algorithm ``algo`` only, without a prefix (``--kl-step``; an option
    named like a run option keeps its section's prefix, ``--gps.init-var``). The section-prefixed
    spelling (``--gps.kl-step``) is accepted too, unlisted; another algorithm's options are
    refused with a message that names their algorithm."""
    sections = {cls.config_field: name for name, cls in ALGORITHMS.items()}
    recommended = recommended_settings(task) if task else {}
    defaults = from_dict(RunConfig, {"task": task, **recommended}) if task else RunConfig()
    run_fields = [f.name for f in dataclasses.fields(RunConfig) if f.name not in sections and f.name != "task"]
    add_run_options(parser, run_fields, defaults, task if recommended else None)
    hints, docs = typing.get_type_hints(RunConfig), field_docs(RunConfig)
    run_names = {name for name in flat_hints(RunConfig) if name not in sections}
    own = ALGORITHMS[algo].config_field
    group = parser.add_argument_group(f"options of --algo {algo}", docs[own])
    own_names = set()
    task_own = recommended.get(own, {})      # settings of this algorithm that the task recommends
    for dest, hint, default, doc in _leaves(hints[own], getattr(defaults, own), f"{own}."):
        name = dest.split(".", 1)[1]
        helptext = _help(doc, default)
        if name in task_own:
            helptext = helptext.replace("(default: ", f"(default for {task}: ")
        if name in run_names:
            _add_option(group, _flag(dest), dest, hint, helptext)
            continue
        own_names.add(name)
        _add_option(group, _flag(name), dest, hint, helptext)
        _add_option(group, _flag(dest), dest, hint, argparse.SUPPRESS)
    why = "" if algo_given else f" ({task}'s recommendation)" if recommended else " (the default)"
    others: dict[str, tuple[list[str], bool]] = {}
    for section, name in sections.items():
        if section == own:
            continue
        for dest, hint, _, _ in _leaves(hints[section], prefix=f"{section}."):
            others[dest] = ([name], hint is bool)
            plain = dest.split(".", 1)[1]
            if plain not in own_names and plain not in run_names:
                names, is_bool = others.setdefault(plain, ([], False))
                others[plain] = (names + [name], is_bool or hint is bool)
    for name, (owners, is_bool) in others.items():
        flags = [_flag(name)] + (["--no-" + _flag(name)[2:]] if is_bool else [])
        parser.add_argument(*flags, action=_OtherAlgorithm, nargs=0 if is_bool else None, dest=f"_other_{name}",
                            default=argparse.SUPPRESS, help=argparse.SUPPRESS,
                            owners=" or ".join(dict.fromkeys(owners)), chosen=algo + why)


def _is_task(word: str) -> bool:
    """Whether ``word`` names a task: a registered one, or gym:ENV_ID."""
    return word in TASKS or (is_gym_task(word) and bool(word[len(GYM_PREFIX):].strip()))


def train_choice(argv: list[str]) -> tuple[str | None, str | None]:
    """(TASK, the --algo value) of a ``gpskit ... train TASK ...`` command line, for building the
    options of the chosen algorithm before the line is parsed; (None, None) for other commands."""
    words = [w for w in argv if not w.startswith("-")]
    if not words or words[0] != "train":
        return None, None
    rest = argv[argv.index("train") + 1:]
    task = next((w for i, w in enumerate(rest) if _is_task(w) and (i == 0 or rest[i - 1] not in ("--algo", "--out"))),
                None)
    algo = None
    for i, w in enumerate(rest):        # the last one counts, as for argparse
        if w.startswith("--algo="):
            algo = w.split("=", 1)[1]
        elif w == "--algo" and i + 1 < len(rest):
            algo = rest[i + 1]
    return task, algo


def _refuse_gym_options(args: argparse.Namespace) -> None:
    """--gym.* options on a task that is not gym:ENV_ID would be recorded and ignored: refuse them."""
    given = sorted(k for k in vars(args) if k.startswith("gym."))
    if given and not is_gym_task(args.task):
        raise UserError(f"{_flag(given[0])}: an option of gym:ENV_ID tasks, and the task is {args.task}")


def _build_config(args: argparse.Namespace) -> RunConfig:
    """The RunConfig of the options given, the task's recommended settings where no option sets them."""
    _refuse_gym_options(args)
    data: dict = {}
    for dest, value in vars(args).items():
        if "." in dest or dest in flat_hints(RunConfig):
            _put(data, dest.replace(".", "/"), value)
    return from_dict(RunConfig, {**recommended_settings(data.get("task", RunConfig.task)), **data})


def _common_options() -> argparse.ArgumentParser:
    """Options every command takes (a parent parser of each command's)."""
    c = argparse.ArgumentParser(add_help=False)
    c.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                   help="no progress output (the same as gpskit --quiet COMMAND)")
    c.add_argument("--threads", type=int, default=None, metavar="N",
                   help=f"threads of the math libraries (BLAS, OpenMP, torch) in this process and in each "
                        f"sampling worker (default: ${ENV}, else {DEFAULT}; the matrices are small, so more "
                        f"threads gain little and slow down processes that share the cores)")
    return c


def task_name(text: str) -> str:
    """A TASK argument: a task's name or gym:ENV_ID (argparse's type: a bad one is a one-line usage error)."""
    if _is_task(text):
        return text
    raise argparse.ArgumentTypeError(f"invalid choice: {text!r} (choose from {', '.join(sorted(TASKS))}, "
                                     "or gym:ENV_ID, e.g. gym:Reacher-v5)")


def _path(text: str) -> Path:
    """A path argument; an empty one would mean the current directory."""
    if not text.strip():
        raise argparse.ArgumentTypeError(f"expected a path, got {text!r}")
    return Path(text)


class _Parser(argparse.ArgumentParser):
    """A parser whose usage errors are one line (the error and where to look), not the usage."""

    def error(self, message):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")

    def parse_args(self, args=None, namespace=None):
        # Options no parser knows are found by the top-level one: point at the command's help.
        ns, extras = self.parse_known_args(args, namespace)
        if extras:
            command = getattr(ns, "command", None)
            where = f"{self.prog} {command}" if command else self.prog
            self.exit(EXIT_USER_ERROR, f"{where}: error: unrecognized arguments: {' '.join(extras)} "
                                       f"(see `{where} --help`)\n")
        return ns


def _add_runs(parser: argparse.ArgumentParser, many: bool = False) -> None:
    """The RUN positional (one, or with ``many`` one or more as ``runs``) of the commands that read runs."""
    parser.add_argument("runs" if many else "run", type=_path, nargs="+" if many else None, metavar="RUN",
                        help="a run directory, as gpskit train writes it")


def _parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The command's parser; for ``train``, with the options of the algorithm that ``argv``
    chooses (``--algo``, else the task's recommendation)."""
    p = _Parser(prog="gpskit", description="Guided policy search under unknown dynamics.")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.add_argument("--version", action="version", version=f"gpskit {__version__}")
    # Every command takes the common options.
    command = functools.partial(p.add_subparsers(dest="command", required=True, metavar="COMMAND").add_parser,
                                parents=[_common_options()])

    task, algo = train_choice(list(sys.argv[1:] if argv is None else argv))
    chosen = algo if algo in ALGORITHMS else recommended_settings(task).get("algo", RunConfig.algo) if task \
        else RunConfig.algo
    t = command("train", help="train on a task into a new run directory",
                description=f"Train on TASK; writes config.json, metrics.csv, checkpoint.npz, samples/. With no "
                            f"options TASK trains with its recommended settings (docs/tasks.md). The options "
                            f"listed are the run's and those of the algorithm chosen, here {chosen}; "
                            f"`gpskit train TASK --algo NAME --help` lists another algorithm's.")
    t.add_argument("task", type=task_name, metavar="TASK",
                   help=f"one of: {', '.join(sorted(TASKS))}, or gym:ENV_ID for a gymnasium MuJoCo environment "
                        "(e.g. gym:Reacher-v5; see the --gym.* options)")
    t.add_argument("--out", type=_path, default=None,
                   help="run directory (default: runs/TASK-ALGO-seedS, with gym-ENV_ID for gym:ENV_ID)")
    t.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    add_train_options(t, task, chosen, algo in ALGORITHMS)
    _add_ray_address(t)

    r = command("resume", help="continue a run from its last checkpoint",
                description="Continue RUN from its last finished iteration up to --iterations, exactly as "
                            "if it had not stopped (the same metrics to the bit); appends to metrics.csv "
                            "and replaces checkpoint.npz after every iteration.")
    _add_runs(r)
    r.add_argument("--iterations", type=int, default=None, help="total iterations; a larger one is recorded in "
                   "config.json (default: the run's)")
    _add_ray_address(r)

    e = command("eval", help="evaluate a run's final controllers; writes RUN/eval.json",
                description="Roll out RUN's final controllers (and its policy, where it has one) once "
                            "without noise and --samples times with it, per condition; prints the "
                            "distances (success, returns where the task has them) and writes them to "
                            "RUN/eval.json.")
    _add_runs(e)
    e.add_argument("--samples", type=int, default=10, help="noisy rollouts per condition (default: 10)")
    e.add_argument("--seed", type=int, default=12345, help="seed of the evaluation noise (default: 12345)")
    e.add_argument("--holes", type=int, default=None, metavar="K",
                   help="also run the policy on K hole positions drawn uniformly from the task's region "
                        "(hole2d, hole3d); draws RUN/plots/policy_holes.png")
    e.add_argument("--policy", type=_path, default=None, metavar="FILE",
                   help="evaluate this policy file (.safetensors) on the run's task instead of the run's policy")

    s = command("select", help="rank runs (seeds) by their policy on their own training conditions",
                description="Roll out each run's policy mean once per training condition and rank the "
                            "runs: most conditions inserted (final distance < 0.1), then the lowest mean "
                            "distance. Held-out holes are not used. Prints the ranking; --out writes it "
                            "as JSON.")
    _add_runs(s, many=True)
    s.add_argument("--out", type=_path, default=None, help="write the ranking to this JSON file")

    pl = command("plot", help="draw distance against samples and peg-tip traces",
                 description="Draw the distance against real samples of one or more runs in one figure "
                             "(and their success, where the task has a success test), and each run's "
                             "end-effector traces over its iterations into RUN/plots/traces.png.")
    _add_runs(pl, many=True)
    pl.add_argument("--out", type=_path, default=None,
                    help="figure file for the distance plot (default: RUN/plots/distance.png of the first run)")

    v = command("video", help="render the final controller (MUJOCO_GL=egl by default)",
                description="Roll out RUN's final controller on one condition (its mean, or with "
                            "--noisy its noise too) and render it through the task's camera as an "
                            "animation, or as a filmstrip of a few frames.")
    _add_runs(v)
    v.add_argument("--out", type=_path, default=None, help="output .gif, or .mp4 with imageio's ffmpeg backend "
                   "(pip install \"imageio[ffmpeg]\") (default: RUN/plots/final.gif)")
    v.add_argument("--condition", type=int, default=0, help="condition to render")
    v.add_argument("--noisy", action="store_true", help="sample the controller's noise (seed 0)")
    v.add_argument("--width", type=int, default=640, help="frame width in pixels (default: 640)")
    v.add_argument("--height", type=int, default=480, help="frame height in pixels (default: 480)")
    v.add_argument("--stride", type=int, default=1,
                   help="keep every N-th frame, each shown N times as long, so that the animation still "
                        "plays in real time and its file is smaller (default: 1, every frame)")
    v.add_argument("--trace", action="store_true",
                   help="draw the end effector's path so far into each frame as small orange spheres")
    v.add_argument("--filmstrip", type=int, default=None, metavar="N",
                   help="write N frames spread over the rollout (first and last included) side by side "
                        "as one PNG instead of an animation (default --out: RUN/plots/filmstrip.png)")

    c = command("compare", help="compare algorithms over seeds on a sample budget (the paper's figure)",
                description="Run each method for --seeds seeds on --budget real samples; writes "
                            "OUT/comparison.csv, summary.md, comparison.png and one run directory per "
                            "(method, seed) under OUT/runs/.")
    _add_compare_arguments(c)
    add_run_options(c, COMPARE_FIELDS)
    return p


def _add_compare_arguments(p) -> None:
    """The options of `gpskit compare` but the run options of COMPARE_FIELDS."""
    p.add_argument("task", type=task_name, metavar="TASK",
                   help=f"one of: {', '.join(sorted(TASKS))}, or gym:ENV_ID (with the --gym.* options)")
    p.add_argument("--algos", default=DEFAULT_ALGOS,
                   help="methods, comma-separated: ALGO[@SAMPLES][:FIELD=VALUE...]; without @SAMPLES the "
                        "paper's (lqr-flm 5 with the prior / 20 without, pilco 5, reps/rwr/cem 20 and 100, "
                        f"reps-synthetic 20, ilqg 1) (default: {DEFAULT_ALGOS})")
    p.add_argument("--seeds", action="append", metavar="[ALGO=]K",
                   help="seeds per method, 0..K-1; ALGO=K for one algorithm's methods (repeatable; default: 3)")
    p.add_argument("--budget", action="append", metavar="[ALGO=]N",
                   help="real samples per run; ALGO=N for one algorithm's (repeatable; default: 400)")
    p.add_argument("--out", type=_path, default=None, help="output directory (default: compare/TASK)")
    p.add_argument("--sweep", action="append", default=[], metavar="SECTION.FIELD=V1,V2,...",
                   help="hyperparameter values to try for a baseline, e.g. reps.epsilon=0.5,1,2 "
                        "(repeatable; the value with the lowest mean distance over the last quarter of the "
                        "iterations on the sweep seeds is used)")
    p.add_argument("--sweep-seeds", action="append", metavar="[ALGO=]K",
                   help="seeds per sweep value, numbered from 1000 (repeatable like --seeds; default: 2)")
    p.add_argument("--sweep-budget", action="append", metavar="[ALGO=]N",
                   help="real samples per sweep run, e.g. pilco=100 (repeatable; default: the budget)")
    p.add_argument("--ilqg-iterations", type=int, default=30, help="iterations of the iLQG reference (default: 30)")
    p.add_argument("--workers", type=int, default=1, help="sampling processes per run (default: 1)")
    p.add_argument("--rerun", action="store_true", help="train again runs that are already finished")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="train the runs as Ray tasks (gpskit[ray]), each declaring its --workers CPUs, on the "
                        "Ray cluster at ADDRESS (e.g. auto, ray://HEAD:10001); without ADDRESS on a local Ray "
                        "started for the comparison and shut down after it (put a bare --ray after TASK). --out "
                        "must be a path every node sees")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS", help="the same as --ray ADDRESS")
    p.add_argument("--ray-retries", type=int, default=3, metavar="N",
                   help="with --ray: times a run's task is started again, from its last checkpoint, after its "
                        "worker or node died; then the comparison stops (default: 3)")


#: RunConfig fields that `gpskit compare` takes as options, the same for every method.
COMPARE_FIELDS = ("init", "init_var", "gym")


def _compare_base_config(args) -> dict:
    """The RunConfig fields of COMPARE_FIELDS given as options (``--init``, ``--gym.seeds``, ...)."""
    given = {k: v for k, v in vars(args).items() if k.split(".")[0] in COMPARE_FIELDS}
    base = {k: v for k, v in given.items() if "." not in k}
    gym = {k.split(".", 1)[1]: v for k, v in given.items() if k.startswith("gym.")}
    if gym:
        base["gym"] = GymConfig(**gym)
    return base


def _compare(args) -> int:
    from gpskit.experiment.compare import CompareSpec, run_compare
    from gpskit.experiment.summary import summary_markdown
    from gpskit.plots import plot_comparison
    from gpskit.sampling_ray import ray_session

    _check_at_least(args, 1, "ilqg_iterations", "workers")
    _check_at_least(args, 0, "ray_retries")
    if args.ray is not None and args.ray_address is not None and args.ray and args.ray != args.ray_address:
        raise UserError(f"--ray-address: {args.ray_address!r} differs from --ray {args.ray!r}; give one of them")
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out: {args.out} exists and is not a directory; choose another --out")
    on_ray = args.ray is not None or args.ray_address is not None
    # The default of each count is its "" entry unless a plain N is given; ALGO=N entries come beside it.
    methods = parse_methods(args.algos)
    counts = {name: {**({"": default} if default else {}), **parse_counts(_flag(name), getattr(args, name), methods)}
              for name, default in (("seeds", 3), ("budget", 400), ("sweep_seeds", 2), ("sweep_budget", None))}
    _refuse_gym_options(args)
    out = args.out or Path("compare") / args.task.replace(":", "-")
    spec = CompareSpec(task=args.task, methods=methods, seeds=counts["seeds"], budget=counts["budget"],
                       base=_compare_base_config(args), out=out, sweeps=parse_sweeps(args.sweep, methods),
                       sweep_seeds=counts["sweep_seeds"], sweep_budget=counts["sweep_budget"],
                       ilqg_iterations=args.ilqg_iterations, rerun=args.rerun, workers=args.workers,
                       ray=on_ray, ray_retries=args.ray_retries)
    t0 = time.perf_counter()
    with ray_session(args.ray_address or args.ray or None, what="--ray") if on_ray else contextlib.nullcontext():
        result = run_compare(spec)
    cls = Task if is_gym_task(spec.task) else task_class(spec.task)     # a GymTask keeps Task's label and levels
    figure = plot_comparison(result["rows"], spec.out / "comparison.png",
                             title=f"{spec.task}: distance against real samples", ylabel=cls.distance_label,
                             levels=cls.distance_levels)
    print(summary_markdown(result["summary"]))
    if result["chosen"]:
        print("chosen by the sweeps: " + json.dumps(result["chosen"]))
    print(f"wrote {result['csv']}, {spec.out / 'summary.md'} and {figure} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _add_ray_address(parser) -> None:
    parser.add_argument("--ray-address", default=None, metavar="ADDRESS",
                        help="with --sampler ray: the Ray cluster to sample on (e.g. auto, or ray://HEAD:10001; "
                             "default: a local Ray started for the run and shut down after it)")


def _ray_for(address: str | None, cfg) -> contextlib.AbstractContextManager:
    """The Ray session of ``--ray-address`` for a run of ``cfg`` (nothing when not given); refuses,
    before the run starts, a Ray sampler without Ray installed and an address without one."""
    if cfg.sampler != "ray":
        if address is not None:
            raise UserError("--ray-address: the run samples on this machine; train with --sampler ray to sample on Ray")
        return contextlib.nullcontext()
    from gpskit.sampling_ray import ray_session, require_ray

    if address is None:
        require_ray("--sampler ray")
        return contextlib.nullcontext()
    return ray_session(address)


def _set_threads(args) -> None:
    _check_at_least(args, 1, "threads")
    n = args.__dict__.pop("threads", None)
    set_threads(threads_from_env() if n is None else n)


def main(argv: list[str] | None = None) -> int:
    """Run one command. Sets the process's thread counts (``--threads``), also when called from Python."""
    parser = _parser(argv)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("matplotlib", "OpenGL", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    command = args.command
    try:
        _set_threads(args)
        return _dispatch(args)
    except KeyboardInterrupt:
        print(f"gpskit: interrupted{_how_to_continue(command, args)}", file=sys.stderr)
        return 130
    except np.linalg.LinAlgError as err:
        # Numerical trouble the math layer did not turn into a failed step: not the user's
        # input, so it says so; the run directory keeps its last finished iteration.
        print(f"gpskit: error: numerical failure ({err}){_how_to_continue(command, args, numerical=True)}",
              file=sys.stderr)
        return EXIT_USER_ERROR
    except (UserError, ValueError, SimulationError, RenderError, OSError, WorkersLostError) as err:
        # ValueError covers bad config values and RunDirError (missing or corrupt run files),
        # OSError the file system's refusals (a path under a file, no permission, a full disk),
        # WorkersLostError sampling workers that kept dying; anything else is a bug and keeps its
        # traceback.
        print(f"gpskit: error: {err}", file=sys.stderr)
        return EXIT_USER_ERROR


def _how_to_continue(command: str, args, numerical: bool = False) -> str:
    """What continues a ``command`` that was interrupted (or stopped by a numerical failure): the
    resume command of its run directory (once train has made it), the same compare (it skips the
    finished runs), or nothing."""
    run = getattr(args, "run", None)
    if command in ("train", "resume") and run is not None:
        resume = f"`gpskit resume {shlex.quote(str(run))}`"
        return (f"; the last finished iteration is kept, {resume} retries from it" if numerical
                else f"; {resume} continues from the last finished iteration")
    if command == "compare" and not numerical:
        return "; the same command again skips the runs that finished"
    return ""


def _dispatch(args) -> int:
    from gpskit.experiment import runner
    from gpskit.experiment.storage import write_json

    progress = None if not args.quiet else False
    if args.command == "train":
        out, overwrite, address, _, _ = (args.__dict__.pop(k) for k in ("out", "overwrite", "ray_address",
                                                                        "command", "quiet"))
        cfg = _build_config(args)
        out = out or Path("runs") / f"{cfg.task.replace(':', '-')}-{cfg.algo}-seed{cfg.seed}"
        with _ray_for(address, cfg):
            run = runner.Run.create(out, cfg, overwrite=overwrite)
            args.run = out
            rows = run.train(progress=progress)
        _report(run, rows)
        return 0
    if args.command == "resume":
        run = runner.Run.load(args.run, repair=True)
        _check_at_least(args, 1, "iterations")
        total = args.iterations or run.cfg.iterations
        if run.iteration >= total:
            run.lock.acquire()
            try:
                run.complete_metrics()
            finally:
                run.lock.release()
            print(f"{args.run}: already finished {run.iteration} iterations")
            return 0
        with _ray_for(args.ray_address, run.cfg):
            rows = run.train(iterations=total, progress=progress)
        _report(run, rows)
        return 0
    if args.command == "eval":
        from gpskit.experiment.evaluate import evaluate
        from gpskit.plots import draw_evaluation

        _check_at_least(args, 1, "samples", "holes")
        _check_at_least(args, 0, "seed")
        ev = evaluate(args.run, samples=args.samples, seed=args.seed, holes=args.holes, policy=args.policy)
        figures = draw_evaluation(ev, args.run)
        write_json(args.run / "eval.json", ev.result)
        result = ev.result
        word = result["success_label"]
        print(f"{args.run}: final controller: mean distance {result['mean_distance']:.4f} (noiseless "
              f"{result['mean_distance_noiseless']:.4f}), {word} {result['success_rate']:.0%}")
        if "mean_return" in result:
            print(f"{args.run}: final controller: env return mean {result['mean_return']:.4g}, median "
                  f"{result['median_return']:.4g} (noiseless mean {result['mean_return_noiseless']:.4g})")
        if "last_sampled" in result:
            last = result["last_sampled"]
            print(f"{args.run}: last sampled controller: mean distance {last['mean_distance']:.4f} "
                  f"(noiseless {last['mean_distance_noiseless']:.4f}), {word} {last['success_rate']:.0%}")
        for key, what in (("policy", "policy on the run's conditions"), ("holes", "policy on held-out holes")):
            if key in result:
                p = result[key]
                print(f"{args.run}: {what}: {word} {p['success_rate']:.0%} (mean distance "
                      f"{p['mean_distance']:.4f}); with its noise {p['success_rate_noisy']:.0%} "
                      f"({p['mean_distance_noisy']:.4f})")
        for path in [*figures, args.run / "eval.json"]:
            print(f"wrote {path}")
        return 0
    if args.command == "select":
        from gpskit.experiment.policy_eval import select_run

        result = select_run(args.runs)
        for rank, r in enumerate(result["runs"], 1):
            print(f"{rank}. {r['run']}: policy inserts on {r['inserted']}/{r['conditions']} training conditions, "
                  f"mean distance {r['mean_distance']:.4f} ({r['samples']} training samples)")
        print(f"chose {result['chosen']} ({result['training_samples']} training samples over "
              f"{len(result['runs'])} runs, {result['selection_samples']} selection rollouts)")
        if args.out is not None:
            write_json(args.out, result)
            print(f"wrote {args.out}")
        return 0
    if args.command == "plot":
        from gpskit.plots import plot_runs

        for path in plot_runs(args.runs, args.out):
            print(f"wrote {path}")
        return 0
    if args.command == "compare":
        return _compare(args)
    if args.command == "video":
        from gpskit.video import render_run

        _check_at_least(args, 1, "filmstrip")
        path = render_run(args.run, args.out, condition=args.condition, noisy=args.noisy, width=args.width,
                          height=args.height, stride=args.stride, filmstrip_frames=args.filmstrip or 0,
                          trace=args.trace)
        print(f"wrote {path}")
        return 0
    raise UserError(f"unknown command {args.command!r}")


def _report(run, rows) -> None:
    last = rows[-1]
    ret = f", return {last['return']:.4g}" if "return" in last else ""
    print(f"{run.path}: {len(rows)} iterations, {last['samples']} samples, "
          f"last distance {last['distance']:.4f}, cost {last['cost']:.4g}{ret}")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
