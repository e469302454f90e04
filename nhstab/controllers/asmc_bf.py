"""B3: ASMC with basis-function disturbance estimation (thesis §5.1.3; notes §4 "B3").

As implemented (notes §4), channels i = 1, 2, 3 acting on x2, x4, x6::

    s1 = x1 + c x2,  s2 = x3 + c x4,  s3 = x5 + c x6
    d_hat_i(t) = sum_j a_ij sin(w_ij t) + b_ij cos(w_ij t)
    v1 = -(x2 + k s1 + k sgn s1)/c - d_hat_1
    v2 = -(x4 + k s2 + k sgn s2)/c - d_hat_2
    w  = -(x6 + k s3 + k sgn s3)/c - x3 v1 - d_hat_3 + w_hat

Estimator forms (``adaptation``):

* ``leakage`` (default): ``a_ij' = c s_i sin(w_ij t) - M a_ij``,
  ``b_ij' = c s_i cos(w_ij t) - M b_ij``, ``w_hat' = -s3 - k w_hat``;
* ``oracle`` (non-causal, simulation only; the thesis's literal error dynamics using the true
  weights of the injected disturbance): ``a_ij' = c s_i sin(w_ij t) + M (a_true - a_ij)``, likewise
  for b_ij, and ``w_hat' = -s3 + k (b - w_hat)``.

Interpretation: the thesis writes one symbol for the sine and cosine weights; here they are
separate. Frequencies per channel default to the thesis's 10, 20, 30 rad/s (one per channel).
With ``leakage`` the estimates stay near zero (on s ~ 0 the gradient has nothing to learn from);
thesis fig. 5.13 needs ``oracle`` (notes §4).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from numba import njit

from ..layout import layout
from .base import Controller, gain, positive
from .switching import Switch, as_switch, sgn

#: the packed parameters: these slots, then the frequency table (one omega per basis pair,
#: channel by channel) and, for the oracle, the true weights (a, b) of each pair
P = layout("ASMCBFParams", ("c", "k", "M", "switch_kind", "switch_width", "oracle", "bias",
                            "n1", "n2", "n3"))
#: the state: w_hat, then the weights (a_ij, b_ij) pair by pair
Z = layout("ASMCBFState", ("w_hat",))
A = layout("ASMCBFInternals", ("s1", "s2", "s3", "w_hat", "d1_hat", "d2_hat", "d3_hat"))
_P0 = len(P)
_N = (P.n1, P.n2, P.n3)
_Z0 = len(Z)


@dataclass(frozen=True)
class ASMCBF(Controller):
    """ASMC with basis-function estimation; gains c, k, M (> 0), frequencies per channel."""

    c: float = gain()
    k: float = gain()
    M: float = gain()
    frequencies: tuple = ((10.0,), (20.0,), (30.0,))
    switch: Switch | str | dict = "sign"
    adaptation: str = "leakage"

    name: ClassVar[str] = "asmc_bf"
    internals: ClassVar[tuple[str, ...]] = A._fields
    surfaces: ClassVar[tuple[str, ...]] = ("s1", "s2", "s3")
    params: ClassVar = P
    equations: ClassVar[tuple[str, ...]] = ("thesis §5.1.3", "notes §4 B3")

    def __post_init__(self) -> None:
        super().__post_init__()
        freqs = self.frequencies
        if len(freqs) != 3:
            raise ValueError(
                f"asmc_bf.frequencies must list 3 channels (d1, d2, d3), got {len(freqs)}"
            )
        clean = []
        for i, ch in enumerate(freqs):
            ch = (ch,) if isinstance(ch, int | float) else tuple(ch)
            clean.append(tuple(positive(self.name, f"frequencies[{i}]", w) for w in ch))
        object.__setattr__(self, "frequencies", tuple(clean))
        object.__setattr__(self, "switch", as_switch(self.switch))
        self._check_adaptation()

    def time_frequencies(self) -> tuple[float, ...]:
        # the basis sin/cos(w_ij t), channel by channel: tf[2 idx], tf[2 idx + 1] in the law
        return tuple(w for ch in self.frequencies for w in ch)

    def state_names(self):
        names = list(Z._fields)
        for i, ch in enumerate(self.frequencies, start=1):
            for j in range(len(ch)):
                names += [f"a{i}{j + 1}", f"b{i}{j + 1}"]
        return tuple(names)

    def kernel_constants(self) -> tuple:
        # the basis pairs per channel: the basis loops' trip counts, unrolled in the kernel
        return super().kernel_constants() + (
            ("PAIRS", tuple(len(ch) for ch in self.frequencies)),)

    def param_value(self, slot: str, disturbance) -> float:
        if slot in ("n1", "n2", "n3"):  # basis pairs of channel i
            return float(len(self.frequencies[int(slot[1]) - 1]))
        return super().param_value(slot, disturbance)

    def param_tail(self, disturbance) -> list[float]:
        true = []
        for i, ch in enumerate(self.frequencies):
            for w in ch:
                true += list(disturbance.basis_coefficients(i, w))
        return list(self.time_frequencies()) + true


#: constants a kernel may bind (nhstab._numba_pipeline.with_constants): the switch kind and
#: the basis pairs per channel; the defaults (-1) read them from ``p`` at run time
SWITCH_KIND = -1.0
PAIRS = (-1, -1, -1)


@njit(cache=True, inline="always")
def _basis(si, idx, n, ntot, tf, z, p, dz, c, M, oracle):
    """d_hat_i = sum_j a_ij sin(w_ij t) + b_ij cos(w_ij t) of channel i's ``n`` pairs from
    pair ``idx`` on, and their estimator derivatives (notes §4 B3)."""
    acc = 0.0
    for _ in range(n):
        sn = tf[2 * idx]  # sin(w_ij t) of time_frequencies()[idx]
        cs = tf[2 * idx + 1]
        a = z[_Z0 + 2 * idx]
        b = z[_Z0 + 1 + 2 * idx]
        acc += a * sn + b * cs
        # the two forms as selects (x - y is x + (-y) exactly), so that a loop over runs has
        # no branch: the true weights are always packed (param_tail)
        a_true = p[_P0 + ntot + 2 * idx]
        b_true = p[_P0 + ntot + 2 * idx + 1]
        ea = M * (a_true - a) if oracle != 0.0 else -(M * a)
        eb = M * (b_true - b) if oracle != 0.0 else -(M * b)
        dz[_Z0 + 2 * idx] = c * si * sn + ea
        dz[_Z0 + 1 + 2 * idx] = c * si * cs + eb
        idx += 1
    return acc


@njit(cache=True, inline="always")
def law(t, tf, x, z, p, u, dz, aux, work):
    c, k, M = p[P.c], p[P.k], p[P.M]
    sk = p[P.switch_kind] if SWITCH_KIND < 0.0 else SWITCH_KIND
    sw, oracle, bias = p[P.switch_width], p[P.oracle], p[P.bias]
    s0 = x[0] + c * x[1]
    s1 = x[2] + c * x[3]
    s2 = x[4] + c * x[5]
    n0 = int(p[P.n1]) if PAIRS[0] < 0 else PAIRS[0]
    n1 = int(p[P.n2]) if PAIRS[0] < 0 else PAIRS[1]
    n2 = int(p[P.n3]) if PAIRS[0] < 0 else PAIRS[2]
    ntot = int(p[P.n1] + p[P.n2] + p[P.n3]) if PAIRS[0] < 0 else n0 + n1 + n2
    dhat0 = _basis(s0, 0, n0, ntot, tf, z, p, dz, c, M, oracle)
    dhat1 = _basis(s1, n0, n1, ntot, tf, z, p, dz, c, M, oracle)
    dhat2 = _basis(s2, n0 + n1, n2, ntot, tf, z, p, dz, c, M, oracle)
    w_hat = z[Z.w_hat]
    v1 = -(x[1] + k * s0 + k * sgn(s0, sk, sw)) / c - dhat0
    u[0] = v1
    u[1] = -(x[3] + k * s1 + k * sgn(s1, sk, sw)) / c - dhat1
    u[2] = -(x[5] + k * s2 + k * sgn(s2, sk, sw)) / c - x[2] * v1 - dhat2 + w_hat
    dz[Z.w_hat] = -s2 + (k * (bias - w_hat) if oracle != 0.0 else -(k * w_hat))
    aux[A.s1] = s0
    aux[A.s2] = s1
    aux[A.s3] = s2
    aux[A.w_hat] = w_hat
    aux[A.d1_hat] = dhat0
    aux[A.d2_hat] = dhat1
    aux[A.d3_hat] = dhat2
