"""The rows of a comparison: the methods (:class:`Variant`, a world-model recipe) and the baselines
(:class:`Baseline`, BC on an untrained or an oracle encoder)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from tclewm_rl.experiments.comparison import CompareConfig

__all__ = ["BASELINES", "PAPER_SIGREG_WEIGHT", "PAPER_WINDOW", "Baseline", "Variant", "make_baselines",
           "make_variants", "partner"]  # fmt: skip

PAPER_SIGREG_WEIGHT = 0.09
PAPER_WINDOW = 4
BASELINES: tuple[str, ...] = ("random", "oracle")


@dataclass(frozen=True)
class Variant:
    """One world-model training recipe of the comparison (a row of the results table)."""

    label: str
    method: Literal["raw", "tc"]
    window: int
    sigreg_weight: float

    @property
    def display(self) -> str:
        name = {"raw": "Raw LeWM", "tc": "TC-LeWM"}[self.method]
        bits = ([f"W={self.window}"] if "_w" in self.label else []) + (
            [f"λ={self.sigreg_weight:g}"] if "_l" in self.label else []
        )
        return f"{name} ({', '.join(bits)})" if bits else name


def make_variants(cfg: CompareConfig) -> list[Variant]:
    """Raw for every λ, TC for every (W, λ); labels name only the knobs that are ablated.

    Raw ignores the window, so its runs carry the default W and are shared across window ablations.
    """
    many_w, many_l = len(cfg.window) > 1, len(cfg.sigreg_weight) > 1
    out = []
    for lam in cfg.sigreg_weight:
        sl = f"_l{lam:g}" if many_l else ""
        out.append(Variant(f"raw{sl}", "raw", PAPER_WINDOW, lam))
        for w in cfg.window:
            out.append(Variant(f"tc{f'_w{w}' if many_w else ''}{sl}", "tc", w, lam))
    return out


@dataclass(frozen=True)
class Baseline:
    """A BC baseline row: ``random`` (an untrained frozen encoder of the methods' architecture, seeded
    with the training seed: the lower bound) or ``oracle`` (proprio + privileged state: the upper
    bound). Same data, BC budget, seeds and evaluation protocol as the methods."""

    label: Literal["random", "oracle"]

    @property
    def method(self) -> str:
        return self.label

    @property
    def display(self) -> str:
        return {"random": "Random encoder (untrained)", "oracle": "Oracle state"}[self.label]


def make_baselines(cfg: CompareConfig) -> list[Baseline]:
    """The baselines of ``cfg.baselines``, in that order."""
    return [Baseline(b) for b in cfg.baselines]


def partner(v: Variant, variants: Sequence[Variant]) -> Variant | None:
    """The Raw run a TC run is compared with: Raw at the same λ."""
    for r in variants:
        if r.method == "raw" and r.sigreg_weight == v.sigreg_weight:
            return r
    return None
