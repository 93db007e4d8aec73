"""Policy names used on the command line -> factories."""

from __future__ import annotations

from importlib import import_module

from nbp.errors import NbpError

#: name -> "module:Class". Imported lazily so that `nbp --help` does not load PyTorch.
POLICIES = {
    "random": "nbp.policies.random_walk:RandomPolicy",
    "fbe": "nbp.policies.fbe:FrontierPolicy",
    "nbp": "nbp.policies.nbp:NBPPolicy",
    "nbp-frontier": "nbp.policies.nbp:NBPFrontierPolicy",
    "nbp-rate": "nbp.policies.nbp:NBPRatePolicy",
    "nbp-oracle-obstacles": "nbp.policies.nbp:NBPOracleObstaclesPolicy",
    "nbp-oracle-no-false-free": "nbp.policies.nbp:NBPOracleNoFalseFreePolicy",
    "nbp-oracle-no-missed-free": "nbp.policies.nbp:NBPOracleNoMissedFreePolicy",
}


def policy_names() -> list[str]:
    return list(POLICIES)


def make_policy(name: str, **kwargs):
    """Instantiate policy ``name``; keyword arguments go to its constructor (e.g. ``checkpoint``)."""
    if name not in POLICIES:
        raise NbpError(f"unknown policy {name!r} (choose from {', '.join(POLICIES)})")
    module, cls = POLICIES[name].split(":")
    try:
        factory = getattr(import_module(module), cls)
    except (ImportError, AttributeError) as exc:
        raise NbpError(f"policy {name!r} is not available: {exc}") from None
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
        raise NbpError(f"policy {name!r}: bad option value ({exc})") from None
