"""The one grammar of the command line's settings, shared by every sub-command that takes them
(``nbp explore``, ``evaluate``, ``reproduce table2``, ``train``, ``config keys``).

- ``--sim-preset NAME``: the simulator's preset; ``--model-preset NAME``: the model's and training's.
- ``--set SCOPE.KEY=VALUE``, repeatable, with the scopes ``sim``, ``train`` and ``model``; a key without
  a scope is the simulator's (``--set coverage.epsilon=0.1`` = ``--set sim.coverage.epsilon=0.1``).
  ``--set help`` lists the keys a command takes (as ``nbp config keys`` does).
- ``--starts N``: start poses (per scene).

The spellings before this grammar (``--preset``, ``--train-set``, ``--model-set``, ``--trajectories``
...) stay as aliases that warn once (:class:`nbp.errors.NbpWarning`). Imports nothing heavy: parsers
are built on every ``nbp`` call.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import warnings
from typing import Any

from nbp.errors import NbpError, NbpWarning

#: The scopes of ``--set`` and what each sets.
SCOPES = {"sim": "simulator", "train": "training", "model": "model"}


def spelled(args, dest: str, default: str) -> str:
    """The option string the user gave for ``dest`` (an alias or the new name), for messages."""
    return (getattr(args, "_spelled", None) or {}).get(dest, default)


class _Alias(argparse.Action):
    """An old spelling: warns that it is deprecated, then stores (or, with ``scope``, appends
    ``SCOPE.VALUE`` to ``--set``) as the new option does."""

    def __init__(self, option_strings, dest, new: str, scope: str | None = None, **kwargs):
        self.new, self.scope = new, scope
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        spelled_as = dict(getattr(namespace, "_spelled", None) or {})
        if option_string not in spelled_as.values():  # once a command, however often it is given
            warnings.warn(f"{option_string} is deprecated: use {self.new}", NbpWarning, stacklevel=2)
        if self.scope:
            values = [*(getattr(namespace, self.dest, None) or []), f"{self.scope}.{values}"]
        setattr(namespace, self.dest, values)
        spelled_as[self.dest if not self.scope else option_string] = option_string
        setattr(namespace, "_spelled", spelled_as)


class _Set(argparse.Action):
    """``--set KEY=VALUE`` (appended), or ``--set help``: the keys of ``scopes`` and exit."""

    def __init__(self, option_strings, dest, scopes=("sim",), **kwargs):
        self.scopes = tuple(scopes)
        super().__init__(option_strings, dest, **kwargs)

    def __call__(self, parser, namespace, values, option_string=None):
        if values.strip() == "help":
            try:
                print(keys_text(self.scopes), flush=True)
            except BrokenPipeError:  # `| head`: the rest is not wanted
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            parser.exit(0)
        setattr(namespace, self.dest, [*(getattr(namespace, self.dest, None) or []), values])


def alias(p: argparse.ArgumentParser, old: str, new: str, dest: str, **kwargs) -> None:
    """Add the deprecated spelling ``old`` of the option ``new`` (same ``dest``), hidden from ``--help``."""
    p.add_argument(old, dest=dest, action=_Alias, new=new, help=argparse.SUPPRESS, **kwargs)


def add_sim_preset(p: argparse.ArgumentParser, default: str | None = "aimdoom", old: str | None = "--preset") -> None:
    """``--sim-preset`` (dest ``sim_preset``), with ``old`` as its deprecated alias."""
    from nbp.config import SIM_PRESETS

    shown = f" [default: {default}]" if default else " [default: aimdoom]"
    p.add_argument("--sim-preset", dest="sim_preset", default=default, metavar="NAME",
                   help=f"simulator preset: {', '.join(SIM_PRESETS)} (aimdoom: 456x256, vFOV 60; mp3d: 256x256, "
                   f"hFOV 90; tiny: tests){shown}; `nbp config keys --sim-preset NAME` shows its settings")
    if old:
        alias(p, old, "--sim-preset", "sim_preset")


def add_set(p: argparse.ArgumentParser, scopes=("sim",), example: str = "camera.width=128") -> None:
    """``--set SCOPE.KEY=VALUE`` (dest ``set``) for the ``scopes`` this command takes."""
    takes = " or ".join(f"{s}.KEY=VALUE" for s in scopes)
    unscoped = "; a key without a scope is the simulator's" if "sim" in scopes else ""
    p.add_argument("--set", dest="set", action=_Set, scopes=scopes, default=[], metavar="SCOPE.KEY=VALUE",
                   help=f"change one setting ({takes}{unscoped}), e.g. {example}; repeatable; values are JSON "
                   "where they parse; `--set help` lists the keys and their defaults")


def add_starts(p: argparse.ArgumentParser, new: str, old: str, dest: str, default, help: str) -> None:
    """A count of start poses ``new`` (e.g. ``--starts``), with ``old`` (``--trajectories``) as its alias."""
    p.add_argument(new, dest=dest, type=int, default=default, metavar="N", help=help)
    alias(p, old, new, dest, type=int)


def add_executor(p: argparse.ArgumentParser, what: str = "episodes") -> None:
    """``--executor local|ray`` and ``--ray-address``: where the command's worker pool runs
    (:class:`nbp.workers.Executor`; :func:`executor_from_args` reads them)."""
    p.add_argument("--executor", choices=["local", "ray"], default="local",
                   help=f"where the {what} run: local, this machine's worker processes; ray, one Ray actor per "
                   "worker on a Ray cluster (docs/cluster.md) [default: local]")
    p.add_argument("--ray-address", default=None, metavar="ADDRESS|auto",
                   help="the Ray cluster of --executor ray: HOST:PORT of its head, or auto (the one `ray start` "
                   "started on this machine) [default: $RAY_ADDRESS, else a Ray instance started on this machine "
                   "for this command]; --workers defaults to the cluster's CPUs")


def executor_from_args(args, shared=()):
    """The :class:`nbp.workers.Executor` of :func:`add_executor`'s options; ``shared``: folders every
    worker must see at the same path."""
    from nbp.workers import Executor

    return Executor(getattr(args, "executor", "local") or "local", getattr(args, "ray_address", None),
                    shared=tuple(str(s) for s in shared))


def add_mesh_options(p: argparse.ArgumentParser) -> None:
    """``--up`` and ``--scale``: how to read mesh files, for every command that reads scenes."""
    p.add_argument("--up", choices=["y", "z"], default=None,
                   help="gravity axis of the mesh files, over their meta.json's 'up' [default: that, else y]")
    p.add_argument("--scale", type=float, default=None,
                   help="multiply mesh coordinates into metres, over meta.json's 'scale' [default: that, else 1]")


def scoped_sets(items, scopes, command: str) -> dict[str, list[str]]:
    """``--set`` items split by scope: ``{scope: ["KEY=VALUE", ...]}`` for each of ``scopes``, the
    scope taken off; a key without a scope is ``sim``'s. A scope the command does not take, or an
    item without ``=``, is a one-line error."""
    out: dict[str, list[str]] = {s: [] for s in scopes}
    for item in items or ():
        item = item.strip()
        key, eq, _ = item.partition("=")
        if not eq:
            raise NbpError(f"--set {item!r} is not KEY=VALUE (e.g. sim.camera.width=128)")
        head, dot, _ = key.partition(".")
        scope, setting = (head, item.split(".", 1)[1]) if dot and head in SCOPES else ("sim", item)
        if scope in out:
            out[scope].append(setting)
            continue
        hint = _scope_hint(setting.partition("=")[0].strip(), scopes) if scope == "sim" else ""
        takes = " and ".join(f"{s}.KEY=VALUE" for s in scopes)
        if scope == "sim":
            other = ("nbp train takes the simulator's settings as --sim-preset, and those of collection only as "
                     "train.sim_overrides=[...]")
        else:
            other = "train. and model. settings are nbp train's"
        raise NbpError(f"--set {item}: {command} takes {takes} only{hint}; {other}")
    return out


def _scope_hint(name: str, scopes) -> str:
    """`` (did you mean train.NAME?)`` when ``name`` is a setting of one of ``scopes``."""
    if not {"train", "model"} & set(scopes):
        return ""
    from nbp.model.config import ModelConfig, TrainConfig

    for scope, cls in (("train", TrainConfig), ("model", ModelConfig)):
        if scope in scopes and name in {f.name for f in dataclasses.fields(cls)}:
            return f" (did you mean {scope}.{name}?)"
    return ""


def scope_configs(scopes, sim_preset: str | None = None, model_preset: str | None = None) -> list[tuple]:
    """``(scope, config instance, what it is)`` for the listing of keys: the simulator preset
    ``sim_preset`` (default aimdoom, the commands' default), the model and training configs of
    ``model_preset`` (default cpu, ``nbp train``'s)."""
    from nbp.config import sim_preset as make_sim

    found = []
    if "sim" in scopes:
        name = sim_preset or "aimdoom"
        found.append(("sim", make_sim(name), f"simulator preset {name}" + ("" if sim_preset else " (the default)")))
    if "train" in scopes or "model" in scopes:
        from nbp.model.config import preset

        name = model_preset or "cpu"
        mcfg, tcfg = preset(name)
        note = "" if model_preset else " (nbp train's default)"
        if "train" in scopes:
            found.append(("train", tcfg, f"training settings of model preset {name}{note}"))
        if "model" in scopes:
            found.append(("model", mcfg, f"model preset {name}{note}"))
    return found


def keys_text(scopes=tuple(SCOPES), sim_preset: str | None = None, model_preset: str | None = None) -> str:
    """Every key of ``scopes`` that ``--set`` takes, with its value in the presets and what it is,
    as aligned text (``nbp config keys``, ``--set help``)."""
    blocks = []
    for scope, cfg, what in scope_configs(scopes, sim_preset, model_preset):
        rows = [(f"{scope}.{key}", _json(value), text) for key, value, text in setting_keys(cfg)]
        width = max(len(k) for k, _, _ in rows)
        vwidth = min(24, max(len(v) for _, v, _ in rows))
        head = f"{SCOPES[scope]} settings: --set {scope}.KEY=VALUE" + (" (or KEY=VALUE)" if scope == "sim" else "")
        lines = [f"{head}; values of the {what}"]
        lines += [f"  {k:<{width}}  {v:<{vwidth}}  {t}".rstrip() for k, v, t in rows]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _json(value) -> str:
    try:
        # compact: a value is one word, as it is written after --set KEY=
        return json.dumps(list(value) if isinstance(value, tuple) else value, separators=(",", ":"))
    except TypeError:
        return str(value)


def setting_keys(cfg) -> list[tuple[str, Any, str]]:
    """``(key, value, description)`` of every setting of the config dataclass instance ``cfg``,
    nested sections as ``section.key`` (``coverage.epsilon``), in field order. The description is
    the field's comment in the source (on its line, else the first sentence of the comment above
    it) or its entry in the class docstring (````name``: ...``); ``""`` where there is none."""
    rows = []
    texts = field_descriptions(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            rows += [(f"{f.name}.{k}", v, t) for k, v, t in setting_keys(value)]
        else:
            rows.append((f.name, value, texts.get(f.name, "")))
    return rows


def field_descriptions(cls) -> dict[str, str]:
    """One line about each field of the dataclass ``cls``, read from its source's comments and its
    docstring (see :func:`setting_keys`); empty where the source cannot be read."""
    import ast
    import inspect
    import io
    import re
    import textwrap
    import tokenize

    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments = {}  # line number -> (comment text, whether code precedes it on its line)
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = (tok.string.lstrip("#").strip(), bool(tok.line[:tok.start[1]].strip()))
    lines = source.splitlines()
    out = {}
    doc = inspect.getdoc(cls) or ""
    for names, text in re.findall(r"((?:``\w+``(?:\s*/\s*)?)+):\s*(.+?\.)(?=\s|$)", " ".join(doc.split())):
        for name in re.findall(r"``(\w+)``", names):
            out[name] = text
    body = ast.parse(source).body[0].body
    for node in body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        name = node.target.id
        own = comments.get(node.end_lineno)
        if own and own[1]:  # a comment on the field's own line says what it is
            out[name] = own[0]
            continue
        above, n = [], node.lineno - 1
        while n >= 1 and n in comments and not comments[n][1]:
            above.insert(0, comments[n][0])
            n -= 1
        if above and name not in out:  # the docstring defines; a comment above often explains the default
            out[name] = re.split(r"(?<=\.)\s+(?=[A-Z(])", " ".join(above), maxsplit=1)[0]
    return {k: v if len(v) <= 110 else v[:107].rsplit(" ", 1)[0] + " ..." for k, v in out.items()}
