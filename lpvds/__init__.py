"""lpvds-compose: certified stable LPV dynamical systems from demonstrations, learned by composition.

Imports none of zenoh, rerun or pinocchio; cvxpy and scikit-learn are imported when first needed.
"""

from lpvds.errors import DataError, LayoutError, LPVDSError, ModelFileError, SolverError

__version__ = "0.1.0"
__all__ = ["LPVDS", "Model", "Demos", "Layout", "Subsystem", "load_demos", "from_arrays", "parse_layout",
           "LPVDSError", "DataError", "LayoutError", "ModelFileError", "SolverError"]


#: where each public name lives; imported on first use (``import lpvds`` stays cheap: the learner imports
#: scikit-learn, which loading and evaluating a model, the 1 kHz loop and ``lpvds --help`` never need)
_LAZY = {"LPVDS": "lpvds.learner", "Model": "lpvds.model", "Demos": "lpvds.data", "from_arrays": "lpvds.data",
         "load_demos": "lpvds.data", "Layout": "lpvds.layout", "Subsystem": "lpvds.layout",
         "parse_layout": "lpvds.layout"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lpvds' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
