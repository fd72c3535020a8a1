"""--rrd / --serve / --connect URL: the Rerun recording or viewer a command streams to, and its clean-up."""

from __future__ import annotations

import atexit
import sys
import time
from pathlib import Path


from lpvds.procs import on_stop
from lpvds.cli.common import say


def rerun_target(args, default_rrd: Path, kind: str = "simulation"):
    """(recording, viewer) for --rrd / --serve / --connect URL; kind: "simulation" or "solve" (the
    blueprint the viewer opens on). Until finish_rerun, a stop signal stops the viewer and drops the
    unfinished recording file (lpvds.procs.on_stop)."""
    from lpvds.runtime import viz
    viewer = None
    if getattr(args, "serve", False):
        from lpvds.runtime.serve import WebViewer
        viewer = WebViewer()
        try:
            rec = viz.open_recording(connect=viewer.grpc_url, kind=kind)
        except BaseException:
            viewer.stop()
            raise
    elif getattr(args, "rerun_url", None):
        rec = viz.open_recording(connect=args.rerun_url, kind=kind)
    else:
        rec = viz.open_recording(rrd=args.rrd or default_rrd, kind=kind)
    try:
        rec._lpvds_abandon = lambda: abandon_rerun(rec, viewer, wait=False)
        on_stop.append(rec._lpvds_abandon)
    except BaseException:   # a stop signal before the clean-up was registered
        abandon_rerun(rec, viewer)
        raise
    return rec, viewer


def abandon_rerun(rec, viewer, wait: bool = True) -> None:
    """A run that did not finish: no recording file, no viewer (wait=False: returns at once)."""
    paths = getattr(rec, "_lpvds_paths", None)
    if paths:
        try:  # the SDK's file sink writes from its own thread: drain it and close it before the unlink
            rec.flush(timeout_sec=2.0)
            rec.disconnect()
        except Exception:
            pass
        paths[0].unlink(missing_ok=True)
        atexit.register(paths[0].unlink, missing_ok=True)   # and once more at exit, after any late write
    if viewer is not None:
        viewer.stop() if wait else viewer.terminate()


def finish_rerun(args, rec, viewer) -> Path | None:
    """Close the recording (its .rrd path, or None) and, with a web viewer, serve it until Ctrl-C."""
    from lpvds.runtime import viz
    if getattr(rec, "_lpvds_abandon", None) in on_stop:
        on_stop.remove(rec._lpvds_abandon)
    path = viz.close_recording(rec)
    if path is not None:
        say(args, f"rerun recording written to {path}  (open it with: rerun --bind 127.0.0.1 {path})")
    if viewer is not None:
        if getattr(args, "ticker", None) is not None:   # the work is done: no more "still working" lines
            args.ticker.stop()
        # learn (and simulate) printed the URL first
        still = "still serving " if getattr(args, "on_coordinator_event", None) or getattr(args, "viewer_announced", False) else ""
        print(f"rerun web viewer: {still}{viewer.web_url}   (the work is done; serving until Ctrl-C)",
              file=sys.stderr if args.json else sys.stdout, flush=True)
        try:
            while viewer.proc.poll() is None:
                time.sleep(0.5)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.stop()
    return path
