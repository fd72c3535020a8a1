"""``lpvds check``: the independent certificate check of a model file (and its rollouts on data)."""

from __future__ import annotations

import sys
from pathlib import Path


from lpvds import extras
from lpvds.defaults import CHECK_SAMPLES
from lpvds.errors import LPVDSError
from lpvds.cli.common import numpy as np
from lpvds.cli.common import (EXIT_NOT_CERTIFIED, EXIT_OK, exact_line, finite_or_none, model_demos, say, to_json)


BOX_SOURCES = {"data": "the bounding box of the data given",
               "recorded": "the bounding box of the training data (recorded in the model file)",
               "mixtures": "the box of the model's own mixtures (means ± 3 σ of every component, and the target): "
                           "the model file records no sampling box"}


def signed_or_refuse(args, what: str) -> tuple[str | None, str | None]:
    """With ``--trust CA.pem``: (the signer's name, None) when ``args.model`` is signed by a coordinator
    the CA issued and unchanged since (:mod:`lpvds.signing`), else (None, the refusal: exit 3);
    without --trust: (None, None), nothing checked."""
    if getattr(args, "trust", None) is None:
        return None, None
    from lpvds.signing import SignatureError, verify_file
    extras.require(f"{what} --trust", "certs", ("cryptography",))
    try:
        return verify_file(args.model, args.trust).name, None
    except SignatureError as e:
        return None, f"lpvds {what}: refused: not trusted: {e}"


def certified_or_refuse(args, model, what: str) -> tuple[bool, str | None]:
    """Re-check ``model``'s certificate (as `lpvds check MODEL` does) before ``what`` uses it:
    (certified, None) when it holds; else, without --allow-uncertified, (False, the refusal's
    message: exit 3); with it, a warning on stderr and (False, None)."""
    from lpvds.certificate import require_certified
    from lpvds.errors import NotCertifiedError
    try:
        require_certified(model, n_samples=CHECK_SAMPLES)
        return True, None
    except NotCertifiedError as e:
        why = "; ".join(e.failures) or "its certificate does not hold"
    method = (model.provenance or {}).get("method")
    how = f" (learned with --method {method})" if method == "lstsq" else ""
    if getattr(args, "allow_uncertified", False):
        print(f"lpvds {what}: warning: {args.model} is NOT certified{how}: {why}. Running it anyway "
              f"(--allow-uncertified): nothing proves that its motions converge", file=sys.stderr, flush=True)
        return False, None
    return False, (f"lpvds {what}: refused: {args.model} is NOT certified{how}: {why}. Nothing proves that "
                   f"its motions converge; `lpvds check {args.model}` says why. Run it anyway with "
                   f"--allow-uncertified")


def cmd_check(args) -> int:
    """``lpvds check MODEL [DATA]``: the independent (and with --exact the exact) certificate check;
    exit 0 only when certified."""
    from lpvds.certificate import check
    from lpvds.model import Model, NonFiniteModelError

    signed_by, refusal = signed_or_refuse(args, "check")
    if refusal:   # an edited or foreign model file: nothing in it is believed, not even its numbers
        say(args, f"NOT CERTIFIED: {refusal.split('refused: ', 1)[1]}")
        if args.json:
            print(to_json({"certified": False, "trusted": False, "margin": None, "failures": [refusal]}))
        return EXIT_NOT_CERTIFIED
    try:
        model = Model.load(args.model)
    except NonFiniteModelError as e:  # a model with NaN/inf certifies nothing: exit 3, one line
        say(args, f"NOT CERTIFIED: {e}")
        if args.json:
            print(to_json({"certified": False, "margin": None, "failures": [str(e)],
                         "exact": False if getattr(args, "exact", False) else None}))
        return EXIT_NOT_CERTIFIED
    demos = q = None
    if args.data:
        load = dict(model.provenance.get("load") or {})   # the attractor and joint limits learn used
        for k in ("q_min", "q_max", "target"):
            if k in load:
                load[k] = np.asarray(load[k], float)
        if load:
            say(args, "data loaded as for learning: " + ", ".join(
                f"{k} {v if k == 'robot' else np.round(v, 4).tolist()}" for k, v in sorted(load.items(), key=lambda kv: kv[0] != "robot")))
        demos = model_demos(model, args.data, **load)
        q = np.concatenate(demos.x)
    if args.samples < 1:
        raise LPVDSError(f"--samples {args.samples}: at least 1 (with no sampled state V̇ is checked on nothing "
                         f"but the data)")
    from lpvds.certificate import sampling_box
    box, box_source = sampling_box(model, q)
    cert = check(model, q, n_samples=args.samples, box=box)
    out = {"certified": cert.certified, "margin": cert.margin, **{k: v for k, v in cert.to_dict().items() if k not in ("certified", "margin")}}
    out["failures"] = list(cert.failures)
    lines = [f"{'certified' if cert.certified else 'NOT CERTIFIED'}: margin {cert.margin:.3g}",
             f"  Theorem-2 LMIs λmax per subsystem: {', '.join(f'{v:.3g}' for v in cert.lmi_max)}",
             f"  μ-LMI λmax {cert.composition_max:.3g}; min λ(P_i) {min(cert.p_min):.3g}; min μ {cert.mu_min:.3g}",
             f"  worst (V̇+ξV)/V: data {cert.vdot_data_max:.3g}, {cert.n_samples} samples {cert.vdot_sample_max:.3g}",
             f"  sampled in {BOX_SOURCES[box_source]}",
             *[f"  - {f}" for f in cert.failures]]
    out.update(box_source=box_source, box=[box[0].tolist(), box[1].tolist()])
    if signed_by is not None:
        out.update(trusted=True, signed_by=signed_by)
        lines.append(f"  signed by {signed_by} (a coordinator of {args.trust}), unchanged since")
    exact_line = check_exact(args, model, out)
    lines.append(exact_line)
    causes = []
    if demos is not None:  # is it the model learned from these data? (digest, scaling, fit: lpvds.verify)
        from lpvds.verify import provenance_check
        facts, causes = provenance_check(model, demos)
        out.update(facts, learned_from_data=not causes, provenance_failures=causes)
        if causes:
            lines.append(f"not the model learned from this data: {'; '.join(causes)}")
        elif facts["data_matches"]:
            lines.append(f"learned from this data: its digest, target, scaling and fit ({facts['fit_on_data']:.4g}) "
                         f"are the ones the model file records")
    if demos is not None:
        from lpvds.evaluation import score_rollouts
        scores = score_rollouts(model, demos)
        out.update(scores.to_dict())
        ttc = [t for t in scores.time_to_converge if np.isfinite(t)]
        lines.append(f"rollouts from {demos.n_demos} demo starts: converged {scores.converged:.0%} (≤ 1e-3), "
                     f"RMSE {scores.rmse:.4g}, DTW {scores.dtw:.4g}, time to converge "
                     f"{(f'{min(ttc):.1f}-{max(ttc):.1f} s' if ttc else 'never')}")
        lines.append(f"  time to within 1e-3 of the attractor: at most {max(scores.time_to_target_ratio):.2f} × the "
                     f"demo's duration; peak speed at most {max(scores.peak_speed_ratio):.2f} × the demonstrated peak")
    out["vdot_data_max"] = finite_or_none(out["vdot_data_max"])
    out["vdot_sample_max"] = finite_or_none(out["vdot_sample_max"])
    say(args, *lines)
    if out["exact"] is False and getattr(args, "quiet", False):   # said even with --quiet
        print(exact_line, file=sys.stderr)
    if args.json:
        print(to_json(out))
    return EXIT_OK if cert.certified and not causes and out["exact"] is not False else EXIT_NOT_CERTIFIED


def check_exact(args, model, out: dict) -> str:
    """With --exact: prove the certificate in rational arithmetic (lpvds.exact) now; without: what
    `lpvds learn` recorded in the model file (None: nothing). Sets out["exact"] (True, False or
    None) and returns the line to print."""
    if getattr(args, "exact", False):
        from lpvds.exact import prove
        ex = prove(model)
        out.update(exact=ex.proved, exact_method=ex.method, exact_s=ex.seconds, exact_failures=list(ex.failures))
        return exact_line(ex, model.speed is not None)
    rec = model.exact
    out.update(exact=None if rec is None else rec["proved"])
    if rec is None:
        return "exact: not run (the model file records no exact proof; --exact runs it)"
    return (f"exact: {'proved' if rec['proved'] else 'NOT PROVED'} when learned (as the model file records; "
            f"--exact proves it again)")


def register(sub) -> None:
    """Add ``check`` and its flags to the subparsers ``sub``."""
    cp = sub.add_parser("check", help="independent certificate check; exit 0 only when certified")
    cp.add_argument("model", type=Path)
    cp.add_argument("data", type=Path, nargs="?", help="demonstrations: also roll out from every demo start")
    cp.add_argument("--samples", type=int, default=CHECK_SAMPLES, help="states sampled in the data's bounding box")
    cp.add_argument("--exact", action="store_true",
                    help="also prove every Theorem-2 LMI, the μ-LMI and every P_i in exact rational arithmetic")
    add_trust_flag(cp)
    cp.add_argument("--json", action="store_true")
    cp.add_argument("--quiet", action="store_true")
    cp.set_defaults(run=cmd_check)


def add_trust_flag(parser) -> None:
    """Add --trust CA.pem (the model must be signed by a coordinator that CA issued) to ``parser``."""
    parser.add_argument("--trust", type=Path, metavar="CA.pem",
                        help="refuse (exit 3) a model file not signed by a coordinator whose certificate this CA "
                             "issued, or changed since it was signed (learn --tls DIR --tls-name COORDINATOR signs)")
