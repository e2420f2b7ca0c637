"""The example scripts' front door: bad input ends in one line, ``error: <message>``, not a traceback.

Every ``examples/*.py`` ends with ``run(main)``. A *user error* — what the package raises for bad
input — is printed to stderr as ``error: <message>`` and the process exits with status 1. Any other
exception is a bug and keeps its traceback. User errors are:

- :class:`~tclewm_rl.errors.TclewmError` and its subclasses (``DatasetError``, unknown suites and
  tasks, unsafe or unreadable checkpoints, a non-finite loss);
- ``ValueError``: the package's config validation (``__post_init__``) and value checks;
- ``FileNotFoundError`` / ``FileExistsError``: a missing input or an output that already exists.

A plain ``KeyError`` or ``TypeError`` is *not* a user error: inside the package it means a bug.

Every example that writes results ends through :func:`finish`: what ran, where its outputs are, what
the numbers mean in one plain sentence, and the next command with this run's paths filled in, each
with its time and a quick variant.

The parsers (:class:`ArgumentParser`, :func:`config_parser`) turn a usage error (a missing or unknown
option, a bad choice) into one line, ``error: ...``, exit status 1, instead of argparse's usage block
and exit 2. :func:`config_parser` builds one ``--option`` per field of a config dataclass and shows
the *effective* defaults (the preset's, where the class has presets); given the class as
``"module:Class"`` text, ``--help`` reads its fields from the source (:mod:`tclewm_rl.cli_schema`)
and imports nothing heavy. The names are one per thing across the scripts (:data:`ALIASES`: the old
spellings still parse).

:func:`run` is also where the command-line entry points switch on the CPU thread policy
(:func:`tclewm_rl.threads.use_thread_policy`): importing the library never does.

Kept free of torch and every other heavy import, so that ``--help`` stays instant.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import shlex
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from tclewm_rl.errors import TclewmError
from tclewm_rl.estimates import REFERENCE, REFERENCE_S, plan_seconds

__all__ = [
    "ALIASES",
    "USER_ERRORS",
    "REFERENCE_S",
    "ArgumentParser",
    "UsageError",
    "about",
    "plan_seconds",
    "train_wm_step",
    "add_dataset_argument",
    "check_suite",
    "command",
    "config_parser",
    "finish",
    "run",
    "setup_logging",
    "without_option",
]


class UsageError(TclewmError):
    """A command line the parser refuses (missing, unknown or malformed option): one line, exit 1."""


USER_ERRORS: tuple[type[BaseException], ...] = (TclewmError, ValueError, FileNotFoundError, FileExistsError)

# One name for one thing across the scripts: canonical option -> the older spellings that still parse.
# The scripts whose options were the old spellings still take them (hidden from --help).
ALIASES: dict[str, tuple[str, ...]] = {
    "--wm-checkpoint": ("--checkpoint", "--encoder-checkpoint"),  # a world model: analyze, evaluate
    "--data": ("--dataset",),  # a dataset folder: the exporters' positional DATASET still works too
    "--image-size": ("--size",),  # render_contact_sheet
    "--suite": ("--suites",),  # render_contact_sheet
}


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose usage errors raise :class:`UsageError` (one ``error:`` line
    and exit 1 under :func:`run`) instead of printing the usage block and exiting with 2; raw
    descriptions (the examples' docstrings keep their line breaks) and no abbreviated options.

    Examples:
        >>> p = ArgumentParser(prog="x.py")
        >>> _ = p.add_argument("--out", required=True)
        >>> p.parse_args([])
        Traceback (most recent call last):
        ...
        tclewm_rl.cli.UsageError: the following arguments are required: --out (--help lists every option)
    """

    def __init__(self, *args, **kw):
        kw.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        kw.setdefault("allow_abbrev", False)
        super().__init__(*args, **kw)

    def error(self, message: str):
        for old in getattr(self, "_aliases", {}):  # argparse names a missing option by all its spellings
            message = message.replace(f"/{old}", "")
        raise UsageError(f"{message} (--help lists every option)")

    def add_alias(self, canonical: str, *old: str) -> None:
        """Let the ``old`` spellings parse as ``canonical`` (hidden: ``--help`` names the option once)."""
        action = next(a for a in self._actions if canonical in a.option_strings)
        for o in old:
            if o not in self._option_string_actions:
                action.option_strings.append(o)
                self._option_string_actions[o] = action
        self._aliases = {**getattr(self, "_aliases", {}), **{o: canonical for o in old}}

    def format_help(self) -> str:
        hidden = getattr(self, "_aliases", {})
        saved = [(a, list(a.option_strings)) for a in self._actions if set(a.option_strings) & set(hidden)]
        for a, strings in saved:
            a.option_strings = [o for o in strings if o not in hidden]
        try:
            return super().format_help()
        finally:
            for a, strings in saved:
                a.option_strings = strings


def add_dataset_argument(parser: ArgumentParser, help_: str = "dataset directory (holding manifest.json)"):
    """``--data DIR``, the one name of a dataset input across the scripts; the exporters' older
    positional ``DATASET`` still parses. After ``parse_args``, ``args.data`` holds the one given.

    Examples:
        >>> p = ArgumentParser(prog="export.py")
        >>> add_dataset_argument(p)
        >>> p.parse_args(["--data", "d"]).data, p.parse_args(["d"]).data
        ('d', 'd')
        >>> p.parse_args([])
        Traceback (most recent call last):
        ...
        tclewm_rl.cli.UsageError: --data DIR is required: the dataset (--help lists every option)
    """
    parser.add_argument("--data", default=None, help=help_)
    parser.add_argument("dataset", nargs="?", default=None, help=argparse.SUPPRESS)
    parse = parser.parse_known_args

    def parse_known_args(args=None, namespace=None):
        ns, rest = parse(args, namespace)
        if ns.data and ns.dataset and ns.data != ns.dataset:
            parser.error(f"two datasets given, --data {ns.data} and {ns.dataset}: give one")
        ns.data = ns.data or ns.dataset
        del ns.dataset
        if not ns.data and not _wants_help(args):
            parser.error("--data DIR is required: the dataset")
        return ns, rest

    parser.parse_known_args = parse_known_args


def _wants_help(argv: Sequence[str] | None) -> bool:
    argv = sys.argv[1:] if argv is None else argv
    return any(a in ("-h", "--help") for a in argv)


def _given(argv: Sequence[str] | None, option: str) -> str | None:
    """The value of ``option`` on the command line (``--opt v`` or ``--opt=v``), or None."""
    argv = list(sys.argv[1:] if argv is None else argv)
    for i, a in enumerate(argv):
        if a == option and i + 1 < len(argv):
            return argv[i + 1]
        if a.startswith(option + "="):
            return a.split("=", 1)[1]
    return None


def config_parser(
    cls, *, description: str = "", skip: Sequence[str] = (), argv: Sequence[str] | None = None, prog=None
) -> ArgumentParser:
    """An :class:`ArgumentParser` with one ``--option`` per field of the config dataclass ``cls``.

    ``cls`` is the class, or ``"package.module:Class"``: then ``--help`` in ``argv`` reads the fields
    from the source without importing the module (instant; :mod:`tclewm_rl.cli_schema`), and any
    other command line imports it. Options parse as ``None`` unless given, so that
    :func:`tclewm_rl.config.config_from_args` can tell "given" from "default"; the help shows each
    field's effective default: the preset's (``--preset`` on the command line, else the class's
    default preset) where the class has ``PRESETS``, else the field's. Empty defaults are not shown.
    The :data:`ALIASES` of the fields' options parse too.

    Examples:
        >>> p = config_parser("tclewm_rl.trainers.bc:TrainBCConfig", argv=["--help"], prog="train_bc.py")
        >>> [line.strip() for line in p.format_help().splitlines() if "frames per step" in line]
        ['frames per step (default: 64, the cpu preset)']
    """
    from tclewm_rl.cli_schema import Unresolved, live_fields, static_fields

    fields = presets = None
    if isinstance(cls, str):
        if _wants_help(argv):
            try:
                fields, presets = static_fields(cls)
            except (Unresolved, OSError, SyntaxError) as e:  # read it from the class instead (slow)
                logging.getLogger(__name__).debug("help of %s from the import: %s", cls, e)
        if fields is None:
            import importlib

            module, _, name = cls.partition(":")
            cls = getattr(importlib.import_module(module), name)
    if fields is None:
        fields, presets = live_fields(cls)
    preset = None
    if presets:
        default_preset = next((f.default for f in fields if f.name == "preset"), None)
        preset = _given(argv, "--preset") or default_preset
        if preset not in presets:
            preset = default_preset
    p = ArgumentParser(description=description, prog=prog)
    for f in fields:
        if f.name in skip:
            continue
        default, source = f.default, ""
        if preset is not None and f.name in presets.get(preset, {}):
            default, source = presets[preset][f.name], f", the {preset} preset"
        shown = "" if default in (None, "", (), []) or default is dataclasses.MISSING else default
        help_ = f.help + (f" (default: {shown}{source})" if shown != "" else "")
        kw: dict[str, Any] = dict(default=None, help=help_.replace("%", "%%"), dest=f.name)
        canonical, *old = _option_strings(f.name, fields)
        if f.type is bool:
            kw.update(action=argparse.BooleanOptionalAction)  # --flag / --no-flag
        else:
            kw.update(type=f.type, metavar=canonical[2:].upper().replace("-", "_"))
            if f.nargs:
                kw["nargs"] = f.nargs
            if f.choices:
                kw["choices"] = list(f.choices)
        p.add_argument(canonical, **kw)
        if old:  # the old spelling parses, and --help names the option once
            p.add_argument(*old, **{**kw, "help": argparse.SUPPRESS})
    return p


def _option_strings(name: str, fields) -> list[str]:
    """A field's options: its canonical name (:data:`ALIASES`), then its own spelling where that is an
    old one (``EvalConfig.encoder_checkpoint`` is ``--wm-checkpoint``; ``--encoder-checkpoint`` parses)."""
    own = "--" + name.replace("_", "-")
    taken = {"--" + f.name.replace("_", "-") for f in fields} - {own}
    canonical = next((c for c, old in ALIASES.items() if own in old and c not in taken), own)
    return [canonical] if canonical == own else [canonical, own]


def run(main: Callable[..., Any], argv: list[str] | None = None, *, entry_point: bool | None = None) -> Any:
    """Call ``main(argv)``; on a user error print ``error: <message>`` to stderr and exit with 1.

    As a command-line entry point (``entry_point``; default: when ``argv`` is None, i.e. the real
    command line), first switch on the CPU thread policy (:func:`tclewm_rl.threads.use_thread_policy`)
    and send torchrl's log lines to stderr, both before torch is imported: the examples import torch
    inside ``main``.

    Examples:
        >>> def main(argv):
        ...     raise ValueError("steps=0 must be >= 1")
        >>> try:
        ...     run(main, [])
        ... except SystemExit as e:
        ...     print("exit status", e.code)
        exit status 1
    """
    if argv is None if entry_point is None else entry_point:
        import os

        from tclewm_rl.threads import use_thread_policy

        use_thread_policy()
        # torchrl logs to stdout in ANSI colour unless told otherwise (read when it is imported): stdout
        # is the scripts' results and closing block, log lines go to stderr.
        os.environ.setdefault("TORCHRL_CONSOLE_STREAM", "stderr")
    try:
        return main(argv)
    except (*USER_ERRORS, NotADirectoryError, IsADirectoryError) as e:
        sys.stderr.write(f"error: {_user_message(e)}\n")
        sys.stderr.flush()
        raise SystemExit(1) from None


def _user_message(e: BaseException) -> str:
    """The message of a user error; for the bare OS errors of a folder that is a file (``--out``
    naming a file: ``[Errno 17] File exists``) or a file that is a folder, what is wrong and what to do."""
    errno_, name = getattr(e, "errno", None), getattr(e, "filename", None)
    if isinstance(e, OSError) and name is not None and str(e).startswith(f"[Errno {errno_}]"):
        if isinstance(e, (FileExistsError, NotADirectoryError)):
            return (
                f"{name!r} (or a folder above it) exists and is not a folder, so nothing could be written "
                "there; give a new folder or an existing one (e.g. a different --out)"
            )
        if isinstance(e, IsADirectoryError):
            return f"{name!r} is a folder, not a file; give the path of a file"
    return str(e)


def check_suite(suite: str, tasks: Sequence[str] | None = None) -> list[str]:
    """Refuse an unknown ``--suite`` (any benchmark: ours, ``metaworld``, or ``package.module:attribute``)
    or an unknown ``--tasks`` entry before any work starts, the error listing the valid names; returns the
    tasks (``None``: all of the suite's). Imports the envs only when called (``--help`` stays instant)."""
    from tclewm_rl.envs import check_tasks

    return check_tasks(suite, None if tasks is None else list(tasks))


def setup_logging(level: int = logging.INFO) -> None:
    """Console logging for the example scripts (the library itself only creates loggers)."""
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    # basicConfig does nothing where an import already gave the root logger a handler (absl's, when
    # parsing imported dm_control to check --tasks): set the level anyway, or every INFO line is lost
    logging.getLogger().setLevel(level)


def without_option(argv: list[str], option: str) -> list[str]:
    """``argv`` without ``option`` and the values after it (``--option v1 v2`` or ``--option=v``):
    a next step's command line made from this one.

    Examples:
        >>> without_option(["--suite", "goal", "--window", "2", "4", "--out", "r"], "--window")
        ['--suite', 'goal', '--out', 'r']
        >>> without_option(["--stage=bc", "--seeds", "3"], "--stage")
        ['--seeds', '3']
    """
    out, skipping = [], False
    for a in argv:
        if a == option or a.startswith(option + "="):
            skipping = a == option
            continue
        if skipping and not a.startswith("--"):
            continue
        skipping = False
        out.append(a)
    return out


def command(script: str, *args: Any) -> str:
    """A shell command line for ``examples/<script>``, each argument quoted where the shell needs it.

    Examples:
        >>> command("train_bc.py", "--wm-checkpoint", "runs/my wm", "--out", "runs/bc")
        "python examples/train_bc.py --wm-checkpoint 'runs/my wm' --out runs/bc"
    """
    return " ".join(["python", f"examples/{script}", *(shlex.quote(str(a)) for a in args)])


def train_wm_step(steps: int = 1500, *argv, out: str = "runs/wm_quick") -> list[tuple[str, str, str]]:
    """The "next:" lines of a world-model training with ``argv``: the cpu preset's ``steps`` and a
    200-step quick variant, each with its reference time."""
    return [
        (command("train_wm.py", *argv), "a world model on it", about(steps * REFERENCE_S["wm_step"])),
        (command("train_wm.py", *without_option(list(map(str, argv)), "--out"), "--steps", 200, "--out", out),
         "quick: 200 steps", about(200 * REFERENCE_S["wm_step"])),
    ]  # fmt: skip


def about(seconds: float, basis: str = REFERENCE) -> str:
    """A rough duration for a "next:" line.

    Examples:
        >>> about(40), about(25 * 60), about(3.2 * 3600, "at this run's pace")
        ('about 40 s on a 2-core CPU', 'about 25 min on a 2-core CPU', "about 3.2 h at this run's pace")
    """
    if seconds < 90:
        text = f"about {max(1, round(seconds))} s"
    elif seconds < 90 * 60:
        text = f"about {round(seconds / 60)} min"
    else:
        text = f"about {seconds / 3600:.1f} h"
    return f"{text} {basis}".strip()


def finish(
    done: str,
    outputs: Mapping[str, Any],
    meaning: str = "",
    next_steps: Sequence[tuple[str, str]] = (),
    *,
    stream=None,
) -> str:
    """Print the last lines of an example run (to stdout, after every log line) and return them.

    Args:
        done: what ran, one line (``"trained a TC-LeWM world model, 1500 steps"``).
        outputs: label -> path (or short text) of what it wrote: checkpoint, logs, results.
        meaning: what the headline numbers mean, one plain sentence (empty: none).
        next_steps: ``(command, why)`` or ``(command, why, time)``: the commands to run next with this
            run's paths filled in (build them with :func:`command`), each with how long it takes
            (:func:`about`); a quick variant is a step of its own (``why`` starting "quick:").

    Examples:
        >>> import io
        >>> text = finish("collected 2 demonstrations", {"dataset": "data/x"},
        ...               next_steps=[(command("train_wm.py", "--data", "data/x"), "a world model on it")],
        ...               stream=io.StringIO())
        >>> print(text)
        done: collected 2 demonstrations
          dataset      data/x
        next: python examples/train_wm.py --data data/x   # a world model on it
    """
    width = max([len(k) for k in outputs] + [10]) + 2
    lines = [f"done: {done}"]
    lines += [f"  {label:<{width}} {value}" for label, value in outputs.items()]
    if meaning:
        lines.append(f"  {meaning}")
    for i, (cmd, why, *when) in enumerate(next_steps):
        note = "; ".join([why, *when]) if why else "; ".join(when)
        lines.append(("next: " if i == 0 else "      ") + cmd + (f"   # {note}" if note else ""))
    text = "\n".join(lines)
    out = sys.stdout if stream is None else stream
    out.write(text + "\n")
    out.flush()
    return text
