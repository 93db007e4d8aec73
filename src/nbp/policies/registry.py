"""Policy names used on the command line -> factories."""

from __future__ import annotations

import hashlib
import re
import sys
from importlib import import_module
from pathlib import Path
from typing import NamedTuple

from nbp.errors import NbpError

#: name -> "module:Class". Imported lazily so that `nbp --help` does not load PyTorch.
POLICIES = {
    "random": "nbp.policies.random_walk:RandomPolicy",
    "fbe": "nbp.policies.fbe:FrontierPolicy",
    "nbv-ig": "nbp.policies.nbv:NBVPolicy",
    "nbp": "nbp.policies.nbp:NBPPolicy",
    "nbp-frontier": "nbp.policies.nbp:NBPFrontierPolicy",
    "nbp-rate": "nbp.policies.nbp:NBPRatePolicy",
    "nbp-rate-random-headings": "nbp.policies.nbp:NBPRateRandomHeadingsPolicy",
    "nbp-rate-gain-headings": "nbp.policies.nbp:NBPRateGainHeadingsPolicy",
    "nbp-rate-gain-headings-frontier": "nbp.policies.nbp:NBPRateGainHeadingsFrontierPolicy",
    "oracle": "nbp.policies.oracle:OraclePolicy",
    "nbp-oracle-obstacles": "nbp.policies.nbp:NBPOracleObstaclesPolicy",
    "nbp-oracle-no-false-free": "nbp.policies.nbp:NBPOracleNoFalseFreePolicy",
    "nbp-oracle-no-missed-free": "nbp.policies.nbp:NBPOracleNoMissedFreePolicy",
    "nbp-oracle-value": "nbp.policies.nbp:NBPOracleValuePolicy",
    "macarons": "nbp.policies.nbp:MacaronsPolicy",
    "scone": "nbp.policies.scone:SconePolicy",
}
#: The modules of the built-in learned policies (NBP's parts, and scone: nbv-ig with a learned field).
LEARNED_MODULES = ("nbp.policies.nbp:", "nbp.policies.scone:")


class UserPolicy(NamedTuple):
    """A policy of :func:`load_policy_module`: its class, the file it is defined in (fingerprinted
    by the benchmark), and what it was loaded by (an absolute file path or a module name)."""

    cls: type
    source: str
    spec: str


#: name -> the policies of the user's files, registered by :func:`load_policy_module`.
USER_POLICIES: dict[str, UserPolicy] = {}
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")  # it names result files


def policy_names() -> list[str]:
    return list(POLICIES) + list(USER_POLICIES)


def learned_policy_names() -> list[str]:
    """The built-in policies that explore with an NBP checkpoint and nothing of the ground truth: those
    composed of NBP's parts (:mod:`nbp.policies.nbp`, ``macarons`` among them) but its oracles, and
    ``scone`` (:mod:`nbp.policies.scone`). By name, so that nothing is imported."""
    return [n for n, where in POLICIES.items() if where.startswith(LEARNED_MODULES) and "oracle" not in n]


def load_policy_module(spec: str) -> list[str]:
    """Import ``spec``, a Python file (``my_policy.py``) or an importable module
    (``package.module``), and register every :class:`nbp.policies.base.Policy` subclass it defines
    with a ``name`` of its own (a base class without one is a helper, skipped) for
    :func:`make_policy` (and so ``nbp explore`` / ``nbp evaluate``). Returns the names. A file's
    folder goes on ``sys.path`` first, as ``python file.py`` would do, so that it can import its
    neighbours. Loading the same file again registers it again (worker processes load it too); a
    name another file already registered is an error."""
    import importlib.util
    import inspect

    from nbp.policies.base import Policy

    path = Path(spec)
    module_name = None
    try:
        if spec.endswith(".py") or path.exists():  # a file; stored resolved, so workers find it from anywhere
            if path.is_dir():
                raise NbpError(f"policy module {spec} is a folder: give a .py file or an importable module name")
            if not path.is_file():
                raise NbpError(f"policy module {spec}: no such file")
            path = path.resolve()
            spec = str(path)
            digest = hashlib.sha256(spec.encode()).hexdigest()[:12]
            module_name = f"nbp_user_policies.{path.stem}_{digest}"
            loader = importlib.util.spec_from_file_location(module_name, path)
            if loader is None or loader.loader is None:
                raise NbpError(f"policy module {spec} is not a Python source file (.py)")
            if str(path.parent) not in sys.path:
                sys.path.insert(0, str(path.parent))
            module = importlib.util.module_from_spec(loader)
            sys.modules[module_name] = module  # dataclasses and pickling look the module up by name
            loader.loader.exec_module(module)
        else:
            module = import_module(spec)
    except NbpError:
        raise
    except Exception as exc:  # the user's code: any error it raises on import is theirs to see in one line
        sys.modules.pop(module_name or "", None)
        raise NbpError(f"policy module {spec} could not be imported: {type(exc).__name__}: {exc}") from None
    source = getattr(module, "__file__", None) or spec
    found: dict[str, type] = {}
    for _, cls in inspect.getmembers(module, inspect.isclass):
        if (not issubclass(cls, Policy) or cls.__module__ != module.__name__ or inspect.isabstract(cls)
                or "name" not in vars(cls)):
            continue
        name = cls.name
        if not isinstance(name, str) or not _NAME.match(name) or name == Policy.name:
            raise NbpError(f"policy class {cls.__name__} of {spec} needs a `name` of letters, digits, '_', '-' or "
                           f"'.' (got {name!r})")
        if name in POLICIES or name.startswith("nbp"):
            raise NbpError(f"policy {name!r} of {spec}: the built-in policies' names (and 'nbp...', the learned "
                           "ones') are taken; rename it")
        if name in found:
            raise NbpError(f"{spec} names two policy classes {name!r} ({found[name].__name__}, {cls.__name__})")
        other = USER_POLICIES.get(name)
        if other is not None and other.spec != spec:
            raise NbpError(f"policy {name!r} is defined by both {other.spec} and {spec}; rename one")
        found[name] = cls
    if not found:
        raise NbpError(f"policy module {spec} defines no subclass of nbp.policies.base.Policy with a `name` of its own")
    for name, cls in found.items():
        USER_POLICIES[name] = UserPolicy(cls, str(source), spec)
    return list(found)


def policy_class(name: str) -> type:
    """The class of policy ``name`` (a built-in or one of :data:`USER_POLICIES`)."""
    if name in USER_POLICIES:
        return USER_POLICIES[name].cls
    if name not in POLICIES:
        raise NbpError(f"unknown policy {name!r} (choose from {', '.join(policy_names())}; a policy of your own: "
                       "--policy-module FILE.py)")
    module, cls = POLICIES[name].split(":")
    try:
        return getattr(import_module(module), cls)
    except (ImportError, AttributeError) as exc:
        raise NbpError(f"policy {name!r} is not available: {exc}") from None


def is_oracle(name: str) -> bool:
    """Whether policy ``name`` declares ``oracle = True`` (it is given the scene's ground truth)."""
    return bool(getattr(policy_class(name), "oracle", False))


def make_policy(name: str, **kwargs):
    """Instantiate policy ``name``; keyword arguments go to its constructor (e.g. ``checkpoint``)."""
    factory = policy_class(name)
    import inspect

    params = inspect.signature(factory).parameters
    if not any(p.kind is p.VAR_KEYWORD for p in params.values()):
        unknown = sorted(set(kwargs) - set(params))
        if unknown:
            raise NbpError(f"policy {name!r} has no option {', '.join(unknown)} "
                           f"(options: {', '.join(k for k in params if k != 'model') or 'none'})")
    try:
        return factory(**kwargs)
    except (TypeError, ValueError) as exc:  # e.g. --policy-option risk_threshold=abc
        if name in USER_POLICIES and not kwargs:
            raise NbpError(f"policy {name!r} could not be made without arguments, as the command line makes "
                           f"policies of your own ({type(exc).__name__}: {exc})") from None
        raise NbpError(f"policy {name!r}: bad option value ({exc})") from None
