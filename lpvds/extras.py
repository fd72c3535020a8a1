"""Optional parts of the install (pip extras) and the one-line message when one is missing.

The base install is what a worker needs: numpy, scipy, scikit-learn, threadpoolctl, cvxpy,
clarabel, msgpack, eclipse-zenoh. ``lpvds-compose[runtime]`` adds the simulated Panda (pin,
example-robot-data), Rerun and matplotlib; ``[certs]`` adds cryptography (``lpvds certs``);
``[all]`` both.
"""

from __future__ import annotations

import importlib.util

from lpvds.errors import LPVDSError

#: extra -> the top-level modules it brings
EXTRAS: dict[str, tuple[str, ...]] = {
    "runtime": ("pinocchio", "rerun", "matplotlib"),
    "certs": ("cryptography",),
}
MODULE_EXTRA = {m: extra for extra, mods in EXTRAS.items() for m in mods} | {"rerun_bindings": "runtime",
                                                                            "rerun_cli": "runtime"}


class MissingExtra(LPVDSError):
    """A command needs an extra that is not installed; the message is the whole line to print."""


def message(command: str, extra: str) -> str:
    """The one line that says ``lpvds COMMAND`` needs ``extra`` and how to install it."""
    return f"lpvds {command} needs the {extra} extra: pip install 'lpvds-compose[{extra}]'"


def installed(module: str) -> bool:
    """Whether the top-level ``module`` can be imported (found, not imported)."""
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(command: str, extra: str, modules: tuple[str, ...] | None = None) -> None:
    """Raise MissingExtra unless every module of ``extra`` (or just ``modules``) can be imported."""
    if not all(installed(m) for m in (modules or EXTRAS[extra])):
        raise MissingExtra(message(command, extra))


def from_import_error(command: str, error: ImportError) -> MissingExtra | None:
    """The MissingExtra that an ImportError of an extra's module means, else None."""
    name = (error.name or "").split(".")[0]
    extra = MODULE_EXTRA.get(name)
    return MissingExtra(message(command, extra)) if extra else None
