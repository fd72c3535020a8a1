"""The demonstrations a model was learned from, kept in its file so that it can be taught again.

A model records its training demos at the density the learner used them (every ``stride``-th sample of
each demo and its last one: exactly the samples of its training set), each with the digest of the demo
as it was loaded, so that ``lpvds learn DATA --update MODEL`` knows which of DATA's demos it has seen.

File fields (optional; a file without them cannot be updated): ``demos.x`` (S, n), ``demos.x_dot``
(S, n) [unit/s], ``demos.t`` (S,) [s], ``demos.lengths`` (D,), the demos one after the other; in the
metadata, ``demos``: ``labels`` (D,), ``digests`` (D,), ``stride`` and ``source``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np


def demo_digest(x: np.ndarray, x_dot: np.ndarray) -> str:
    """sha256 (hex) of one demo's positions (T, n) and velocities (T, n), as little-endian float64."""
    h = hashlib.sha256(b"lpvds-demo-v1\0")
    for a in (x, x_dot):
        a = np.ascontiguousarray(np.asarray(a, dtype="<f8"))
        h.update(np.asarray(a.shape, dtype="<i8").tobytes() + b"|" + a.tobytes())
    return h.hexdigest()


def keep_every(length: int, stride: int) -> np.ndarray:
    """The sample indices a stride keeps of a demo of ``length`` samples: 0, s, 2s, ... and the last."""
    return np.unique(np.r_[np.arange(0, length, max(1, stride)), length - 1])


@dataclass(frozen=True)
class DemoRecord:
    """Demos as a model keeps them: x, x_dot (T_d, n) and t (T_d,) per demo, thinned to ``stride``
    (relative to the demos as loaded); labels name them in messages ("0", "1", ...; an update's added
    demos "+0", "+1", ...); digests (:func:`demo_digest`) are of the demos as loaded, before thinning."""

    x: tuple
    x_dot: tuple
    t: tuple
    labels: tuple
    digests: tuple
    stride: int = 1
    source: str = ""

    @property
    def n_demos(self) -> int:
        """The number of demos."""
        return len(self.x)

    @classmethod
    def of(cls, demos, stride: int, *, labels=None, digests=None) -> "DemoRecord":
        """The record of ``demos`` (a :class:`lpvds.data.Demos`) thinned to every ``stride``-th sample."""
        idx = [keep_every(len(x), stride) for x in demos.x]
        return cls(tuple(x[i] for x, i in zip(demos.x, idx)), tuple(v[i] for v, i in zip(demos.x_dot, idx)),
                   tuple(np.asarray(t)[i] for t, i in zip(demos.t, idx)),
                   tuple(labels if labels is not None else (demos.kept or [str(d) for d in range(demos.n_demos)])),
                   tuple(digests if digests is not None else
                         [demo_digest(x, v) for x, v in zip(demos.x, demos.x_dot)]), int(stride), demos.source)

    def thinned(self, stride: int) -> "DemoRecord":
        """Every ``stride``-th sample of each demo (and its last)."""
        if stride <= 1:
            return self
        idx = [keep_every(len(x), stride) for x in self.x]
        return DemoRecord(tuple(x[i] for x, i in zip(self.x, idx)), tuple(v[i] for v, i in zip(self.x_dot, idx)),
                          tuple(t[i] for t, i in zip(self.t, idx)), self.labels, self.digests,
                          self.stride * stride, self.source)

    def to_demos(self, target: np.ndarray, names=(), *, robot: str = ""):
        """The record as :class:`lpvds.data.Demos` with attractor ``target`` (n,)."""
        from lpvds.data import Demos
        return Demos(tuple(self.x), tuple(self.x_dot), tuple(self.t), np.asarray(target, dtype=float),
                     source=self.source, names=tuple(names), robot=robot, kept=tuple(self.labels))

    def to_arrays(self) -> tuple[dict, dict]:
        """(arrays, metadata) for the model file (module docstring)."""
        arrays = {"demos.x": np.concatenate(self.x), "demos.x_dot": np.concatenate(self.x_dot),
                  "demos.t": np.concatenate(self.t), "demos.lengths": np.array([len(x) for x in self.x], np.int64)}
        return arrays, {"labels": list(self.labels), "digests": list(self.digests), "stride": self.stride,
                        "source": self.source}

    @classmethod
    def from_arrays(cls, arrays: dict, meta: dict, n: int) -> "DemoRecord":
        """The record a model file holds; ValueError naming the field when it is inconsistent."""
        lengths = np.asarray(arrays["demos.lengths"])
        total = int(lengths.sum()) if lengths.size else 0
        if lengths.ndim != 1 or lengths.size == 0 or (lengths < 1).any():
            raise ValueError(f"field demos.lengths must be positive demo lengths, got {lengths.tolist()!r:.80}")
        for k, shape in (("demos.x", (total, n)), ("demos.x_dot", (total, n)), ("demos.t", (total,))):
            if arrays[k].shape != shape:
                raise ValueError(f"field {k} has shape {arrays[k].shape}, expected {shape}")
        labels, digests = list(meta.get("labels", ())), list(meta.get("digests", ()))
        if len(labels) != lengths.size or len(digests) != lengths.size:
            raise ValueError(f"metadata demos: {len(labels)} labels and {len(digests)} digests for {lengths.size} demos")
        cuts = np.cumsum(lengths)[:-1]
        split = lambda a: tuple(np.split(np.asarray(a, dtype=float), cuts))   # noqa: E731
        return cls(split(arrays["demos.x"]), split(arrays["demos.x_dot"]), split(arrays["demos.t"]),
                   tuple(map(str, labels)), tuple(map(str, digests)), int(meta.get("stride", 1)),
                   str(meta.get("source", "")))
