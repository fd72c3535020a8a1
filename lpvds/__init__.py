"""lpvds-compose: certified stable LPV dynamical systems from demonstrations, learned by composition.

Imports none of zenoh, rerun or pinocchio; cvxpy and scikit-learn are imported when first needed.
"""

from lpvds.data import Demos, from_arrays, load_demos
from lpvds.errors import DataError, LayoutError, LPVDSError, ModelFileError, SolverError
from lpvds.layout import Layout, Subsystem, parse_layout
from lpvds.model import Model

__version__ = "0.1.0"
__all__ = ["LPVDS", "Model", "Demos", "Layout", "Subsystem", "load_demos", "from_arrays", "parse_layout",
           "LPVDSError", "DataError", "LayoutError", "ModelFileError", "SolverError"]


def __getattr__(name: str):
    # the learner is a scikit-learn estimator: importing it imports scikit-learn, which loading
    # and evaluating a model (lpvds.model, the 1 kHz loop) never needs
    if name == "LPVDS":
        from lpvds.learner import LPVDS
        return LPVDS
    raise AttributeError(f"module 'lpvds' has no attribute {name!r}")
