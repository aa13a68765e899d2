"""The contrast cubature's lattice (app.bandit.cubature.GENERATOR), constructed component by component.

``python docs/scripts/cubature_lattice.py`` (about 10 minutes of CPU) prints the generating vector.

The criterion is the squared worst-case error of a rank-1 lattice rule with points i z / N mod 1 in
the weighted Korobov space of smoothness 2 with product weights 1 (the periodized integrands of
the cubature are that smooth, not more):

    e^2(z, N) = -1 + (1/N) sum_i prod_j (1 + omega(i z_j / N mod 1)),
    omega(x) = (2 pi^4 / 3) (1/30 - x^2 (1 - x)^2)   (the kernel sum_h exp(2 pi i h x) / h^4).

First, for each N = 2^9 .. 2^16, the fixed-N component-by-component vector (z_1 = 1, then each
z_j the odd number below N/2 minimising e^2 given the earlier ones) and its e^2 per dimension, the
best(N, d). Then the extensible vector: z_1 = 1 and each z_j the odd number below 2^16/2 for which
the largest ratio e^2(prefix, N) / best(N, d) over the N's is smallest (N's whose best is below
1e-13, where the sum's rounding dominates, left out), in the manner of Cools, Kuo and Nuyens (2006).
The first 2^m points of the 2^16-point rule are the 2^m-point rule, so the cubature can refine by
doubling. Up to 4 dimensions (6 arms).
"""

from __future__ import annotations

import numpy as np

M0, M1, DIMS = 9, 16, 4


def omega(x: np.ndarray) -> np.ndarray:
    out: np.ndarray = (2 * np.pi**4 / 3) * (1 / 30 - x * x * (1 - x) ** 2)
    return out


def fixed(n: int) -> list[float]:
    """best(n, d) for d = 1..DIMS: the fixed-n component-by-component e^2."""
    i = np.arange(n, dtype=np.int64)
    prod = 1 + omega(i / n)
    errs = [float(prod.mean() - 1)]
    cands = np.arange(1, n // 2, 2, dtype=np.int64)
    for _ in range(1, DIMS):
        e = np.concatenate([(prod[None, :] * (1 + omega(((c[:, None] * i[None, :]) % n) / n))).mean(1) - 1
                            for c in np.array_split(cands, max(1, len(cands) // 256))])
        j = int(np.argmin(e))
        errs.append(float(e[j]))
        prod = prod * (1 + omega((cands[j] * i % n) / n))
    return errs


def extensible(best: dict[int, list[float]]) -> list[int]:
    n = 2**M1
    i = np.arange(n, dtype=np.int64)
    prod = 1 + omega(i / n)
    z = [1]
    cands = np.arange(1, n // 2, 2, dtype=np.int64)
    for s in range(1, DIMS):
        crit = []
        for c in np.array_split(cands, len(cands) // 64):
            f = prod[None, :] * (1 + omega(((c[:, None] * i[None, :]) % n) / n))
            worst = np.zeros(len(c))
            for m in range(M0, M1 + 1):
                if best[m][s] >= 1e-13:
                    worst = np.maximum(worst, (f[:, :: 2 ** (M1 - m)].mean(1) - 1) / best[m][s])
            crit.append(worst)
        j = int(np.argmin(np.concatenate(crit)))
        z.append(int(cands[j]))
        prod = prod * (1 + omega((cands[j] * i % n) / n))
        print(f"dimension {s + 1}: z = {z}, largest ratio to the fixed-N best {np.concatenate(crit)[j]:.2f}", flush=True)
    return z


def main() -> None:
    best = {}
    for m in range(M0, M1 + 1):
        best[m] = fixed(2**m)
        print(f"N = 2^{m}: fixed-N best e^2 by dimension " + ", ".join(f"{v:.2e}" for v in best[m]), flush=True)
    print("GENERATOR =", tuple(extensible(best)))


if __name__ == "__main__":
    main()
