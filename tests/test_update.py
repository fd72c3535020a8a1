"""Teaching again: an update re-solves only the subsystems its demos touch, keeps the others' solutions,
and certifies (and proves) the whole again; data that do not match the model are refused."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from lpvds.errors import DataError
from lpvds.exact import prove
from lpvds.learner import LPVDS
from lpvds.model import Model
from lpvds.data import load_demos
from lpvds.examples import OPENBOX
from lpvds.stacking import stack_arms
from lpvds.subsystem import lmi_max_eig
from lpvds.composition import composition_matrix
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the README's commands for teaching again, run as typed in one folder, in order
README = ["lpvds record-demos panda stack --out panda-stack", "lpvds learn panda-stack --out panda-stack.npz",
          "lpvds record-demos panda stack --demos 1 --seed 7 --out more",
          "lpvds learn more --update panda-stack.npz --out panda-stack-2.npz --json",
          "lpvds learn --update panda-stack-2.npz --drop 4 --out panda-stack-3.npz"]


def take(demos, idx, kept=None):
    return replace(demos, x=tuple(demos.x[i] for i in idx), x_dot=tuple(demos.x_dot[i] for i in idx),
                   t=tuple(demos.t[i] for i in idx), kept=tuple(kept or [demos.kept[i] for i in idx]))


@pytest.fixture(scope="module")
def stack():
    """Two arms side by side (14-D): the parent learned from 8 sessions, and a 9th in which arm 0 alone moves."""
    demos = stack_arms([load_demos(OPENBOX)], 2)
    parent = LPVDS(check_samples=20_000).fit_demos(take(demos, range(8)))
    last = take(demos, [8], ["new"])
    x, v = last.x[0].copy(), last.x_dot[0].copy()
    x[:, 7:], v[:, 7:] = demos.target[7:], 0.0
    return demos, parent, replace(last, x=(x,), x_dot=(v,))


def independent_check(model):
    """Every LMI's eigenvalues in numpy, the μ-LMI's, and V̇ < 0 on sampled states."""
    from lpvds.verify import decay_rates
    from lpvds.subsystem import SolverSettings
    for part in model.parts:
        assert lmi_max_eig(part.A, part.B, part.P, part.D, decay_rates(part.mixture, SolverSettings(xi=model.xi))) < 0
    assert np.linalg.eigvalsh(composition_matrix(model.layout, [p.D for p in model.parts], model.mu)).max() < 0
    rng = np.random.default_rng(0)
    q = model.target + rng.normal(size=(2000, model.n)) * model.scaling.scale
    assert np.all(np.sum(model.dV(q) * model.f(q), axis=1) < 0)


def test_a_demo_of_one_arm_resolves_that_arm_alone_and_keeps_the_other(stack):
    demos, parent, new = stack
    model = parent.model_
    upd = LPVDS(**{**LPVDS.settings_of(model), "check_samples": 20_000}).update(model, new)
    arm0 = [i for i, s in enumerate(model.layout.subsystems) if max(s.owns) < 7]
    assert upd.resolved_subsystems_ and set(upd.resolved_subsystems_) <= set(arm0)
    for i, (a, b) in enumerate(zip(model.parts, upd.model_.parts)):
        same = all(np.array_equal(getattr(a, k), getattr(b, k)) for k in "ABPD")
        assert same == (i not in upd.resolved_subsystems_), i
    assert upd.certificate_.certified and prove(upd.model_).proved
    independent_check(upd.model_)
    lin = upd.model_.provenance["lineage"]
    assert lin["added"] == ["8"] and lin["dropped"] == [] and lin["generation"] == 1
    head = take(demos, range(8))
    full = LPVDS(check_samples=20_000).fit_demos(replace(head, x=head.x + new.x, x_dot=head.x_dot + new.x_dot,
                                                         t=head.t + new.t))
    assert upd.fit_rel_error_ <= 1.05 * full.fit_rel_error_, (upd.fit_rel_error_, full.fit_rel_error_)


def test_the_demos_it_has_are_not_added_twice_and_nothing_is_resolved(stack):
    demos, parent, _ = stack
    upd = LPVDS(**{**LPVDS.settings_of(parent.model_), "check_samples": 20_000}).update(parent.model_, take(demos, range(8)))
    assert upd.resolved_subsystems_ == [] and len(upd.update_.known) == 8 and not upd.update_.added
    assert all(np.array_equal(a.A, b.A) and np.array_equal(a.D, b.D) for a, b in zip(parent.model_.parts, upd.model_.parts))
    assert upd.certificate_.certified


def test_a_dropped_demo_leaves_the_record_and_the_lineage_says_so(stack, tmp_path):
    _, parent, _ = stack
    parent.model_.save(tmp_path / "p.npz")
    model = Model.load(tmp_path / "p.npz")
    assert model.demos.n_demos == 8 and model.demos.labels == tuple(map(str, range(8)))
    upd = LPVDS(**{**LPVDS.settings_of(model), "check_samples": 20_000}).update(model, drop=["3"])
    assert upd.model_.demos.labels == ("0", "1", "2", "4", "5", "6", "7")
    assert upd.model_.provenance["lineage"]["dropped"] == ["3"] and upd.certificate_.certified
    with pytest.raises(DataError, match="--drop 12: the model's demos are 0, 1"):
        LPVDS(**LPVDS.settings_of(model)).update(model, drop=["12"])
    with pytest.raises(DataError, match="no demonstration"):
        LPVDS(**LPVDS.settings_of(model)).update(model, drop=list(map(str, range(8))))


def test_partial_fit_demos_updates_the_learners_own_model(stack):
    _, parent, new = stack
    learner = LPVDS(**{**LPVDS.settings_of(parent.model_), "check_samples": 20_000})
    learner.model_ = parent.model_
    learner.partial_fit_demos(new)
    assert learner.model_.demos.n_demos == 9 and learner.certificate_.certified


@pytest.mark.parametrize("change, match", [
    (lambda d: replace(d, x=tuple(x[:, :7] for x in d.x), x_dot=tuple(v[:, :7] for v in d.x_dot), target=d.target[:7],
                       names=d.names[:7]), "the data have 7 coordinates, the model 14"),
    (lambda d: replace(d, names=tuple(f"j{i}" for i in range(14))), "other joints"),
    (lambda d: replace(d, robot="baxter"), "other robot"),
    (lambda d: replace(d, target=d.target + 0.3), "other target"),
])
def test_data_that_do_not_match_the_model_are_refused_naming_the_mismatch(stack, change, match):
    _, parent, new = stack
    with pytest.raises(DataError, match=match):
        LPVDS(**LPVDS.settings_of(parent.model_)).update(parent.model_, change(new))


def test_a_model_without_its_demos_cannot_be_updated(stack):
    _, parent, new = stack
    with pytest.raises(DataError, match="records no demonstrations"):
        LPVDS().update(replace(parent.model_, demos=None), new)


def run(line, cwd):
    return subprocess.run([sys.executable, "-m", "lpvds.cli", *line.split()[1:]], cwd=cwd, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.skipif(importlib.util.find_spec("pinocchio") is None, reason="record-demos needs pinocchio")
def test_the_readme_commands_teach_again_and_bad_updates_write_nothing(tmp_path):
    out = {}
    for line in README:
        out[line] = run(line, tmp_path)
        assert out[line].returncode == 0, (line, out[line].stdout[-1500:], out[line].stderr[-1500:])
    rep = json.loads(out[README[3]].stdout)
    assert rep["certified"] and rep["exact"] and rep["update"]["added"] and rep["resolved_subsystems"] == \
        rep["update"]["resolved_subsystems"]
    assert "--drop" not in out[README[4]].stdout and "1 dropped (4)" in out[README[4]].stdout
    # data of another task (its attractor elsewhere), a layout the model does not have, --out the parent: exit 2
    bad = {}
    for line in [f"lpvds learn {OPENBOX} --update panda-stack.npz --out bad.npz",
                 "lpvds learn more --update panda-stack.npz --layout per-joint --out bad.npz",
                 "lpvds learn more --update panda-stack.npz --out panda-stack.npz"]:
        bad[line] = r = run(line, tmp_path)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (line, r.stderr[-800:])
        assert not (tmp_path / "bad.npz").exists()
    assert "cannot update the model: other target" in next(iter(bad.values())).stderr
    # the Python block of docs/teaching-again.md, as written, in the same folder
    (code,) = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "teaching-again.md").read_text(), re.S)
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "update: 1 demo added" in r.stdout, r.stderr[-1500:]
    assert Model.load(tmp_path / "panda-stack-4.npz").provenance["lineage"]["dropped"] == ["4"]


def test_over_zenoh_workers_only_the_touched_subsystems_are_sent(stack, tmp_path):
    """`lpvds learn NEW --update MODEL` with local workers: the workers get the subsystems solved again, named by
    their numbers in the model's layout, and no other."""
    _, parent, new = stack
    parent.model_.save(tmp_path / "p.npz")
    np.savez(tmp_path / "new.npz", q=np.stack(new.x), dq=np.stack(new.x_dot), t=new.t[0], q_target=new.target,
             names=np.array(new.names))
    r = run("lpvds learn new.npz --update p.npz --out u.npz --workers 2 --json", tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(r.stdout)
    sent = sorted(int(m) for m in re.findall(r"coordinator: subsystem (\d+) ready on worker", r.stderr))
    assert sent == sorted(rep["resolved_subsystems"]) and 0 < len(sent) < len(rep["subsystems"]), (sent, rep)
    assert rep["update"]["added"] == ["8"] and rep["certified"]


def test_check_knows_an_updated_model_learned_from_the_grown_data_and_refuses_an_edited_record(stack, tmp_path):
    from lpvds.lineage import DemoRecord
    from lpvds.verify import provenance_check
    demos, parent, new = stack
    upd = LPVDS(**{**LPVDS.settings_of(parent.model_), "check_samples": 20_000}).update(parent.model_, new)
    head = take(demos, range(8))
    grown = replace(head, x=head.x + new.x, x_dot=head.x_dot + new.x_dot, t=head.t + new.t)
    facts, causes = provenance_check(upd.model_, grown)
    assert not causes and facts["learned_by_update"], causes
    assert provenance_check(upd.model_, head)[1]                    # the parent's data alone: not these
    rec = upd.model_.demos
    edited = DemoRecord((rec.x[0] + 1e-3,) + rec.x[1:], rec.x_dot, rec.t, rec.labels, rec.digests, rec.stride,
                        rec.source)
    causes = provenance_check(replace(upd.model_, demos=edited), grown)[1]
    assert any("not samples of these data" in c for c in causes), causes


def test_a_demo_touching_every_subsystem_of_a_proposed_layout_is_learned_in_full(stack):
    """Every subsystem touched and the layout was proposed from the demos: the update learns in full (the layout
    proposed again), keeps the lineage and certifies."""
    demos, parent, _ = stack
    both_arms = take(demos, [8], ["new"])
    model = parent.model_
    assert len(model.layout.subsystems) > 1 and model.provenance["settings"]["layout"] == "default"
    upd = LPVDS(**{**LPVDS.settings_of(model), "check_samples": 20_000}).update(model, both_arms)
    lin = upd.model_.provenance["lineage"]
    assert "learned_in_full" in lin and lin["added"] == ["8"] and upd.certificate_.certified
    assert upd.resolved_subsystems_ == list(range(len(upd.layout_.subsystems)))
    assert upd.model_.demos.n_demos == 9 and upd.model_.provenance["settings"]["layout"] == "default"
