"""Every numeric setting has a range, checked where it is defined: ξ > 0 is the certificate's first condition."""

import math

import numpy as np
import pytest

from lpvds.errors import LPVDSError, SettingsError
from lpvds.negotiation import NegotiationSettings
from lpvds.subsystem import SolverSettings

OUT_OF_RANGE = [("xi", -1.0), ("xi", 0.0), ("xi", math.nan), ("xi", math.inf), ("eps", 0.0), ("kappa", 0.5),
                ("rho", -0.1), ("d_max", -1.0), ("k_max", 1), ("k_max", 2.5), ("n_components", 0),
                ("xi_terminal", -2.0), ("seed", -1), ("ridge", -1e-3), ("gating", "both")]


@pytest.mark.parametrize("name, value", OUT_OF_RANGE)
def test_solver_settings_refuse_a_value_out_of_range(name, value):
    with pytest.raises(SettingsError) as e:
        SolverSettings(**{name: value})
    assert isinstance(e.value, ValueError) and e.value.parameter == name and name in str(e.value)


@pytest.mark.parametrize("name, value", [("max_rounds", -1), ("rho", -1.0), ("relaxation", 2.0), ("eps", 0.0)])
def test_negotiation_settings_refuse_a_value_out_of_range(name, value):
    with pytest.raises(SettingsError, match=name):
        NegotiationSettings(**{name: value})


def test_the_defaults_are_in_range():
    SolverSettings()
    NegotiationSettings()
    SolverSettings(xi=1e-6, xi_terminal=2.0, n_components="auto", k_max=2)


@pytest.mark.parametrize("kw", [{"xi": -1.0}, {"max_points": 1}, {"speed_max": 0.5}, {"method": "magic"}])
def test_the_learner_refuses_before_any_work(kw, small_demos):
    from lpvds.learner import LPVDS
    learner = LPVDS(**kw)
    with pytest.raises(SettingsError):
        learner.fit_demos(small_demos)
    assert not hasattr(learner, "model_")


def test_learn_with_a_negative_decay_rate_exits_2_and_writes_nothing(tmp_path, capsys):
    from lpvds.cli import main
    from lpvds.examples import OPENBOX
    out = tmp_path / "m.npz"
    assert main(["learn", str(OPENBOX), "--xi", "-1", "--out", str(out)]) == 2
    assert "--xi -1.0" in capsys.readouterr().err and not out.exists()


def test_a_model_with_xi_not_positive_is_not_certified_nor_proved(learned):
    from dataclasses import replace
    from lpvds.certificate import check
    from lpvds.exact import prove
    for xi in (0.0, -1.0):
        model = replace(learned.model_, xi=xi)
        cert = check(model, n_samples=100, box=tuple(np.asarray(b) for b in model.provenance["box"]))
        assert not cert.certified and any("decay rate ξ ≤ 0" in f for f in cert.failures)
        ex = prove(model)
        assert not ex.proved and any("not > 0" in f for f in ex.failures)
    assert issubclass(SettingsError, LPVDSError)
