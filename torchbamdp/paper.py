"""The paper's experimental settings as plain data (no torch import: the CLI's ``--help`` reads them).

``PAPER_X`` holds the swept values of the paper's figures, as in its published table
(``torchbamdp/data/paper_results.csv``): the one source of the named sweeps (:data:`torchbamdp.experiments.SWEEPS`)
and of ``torchbamdp reproduce``'s catalogue (:mod:`torchbamdp.reproduce`).
"""

from __future__ import annotations

__all__ = ["PAPER_X", "PAPER_STEPS"]

#: The paper's trials are 100 steps long: its totals are sums over 100 steps.
PAPER_STEPS = 100

PAPER_X: dict[str, tuple[float, ...]] = {
    "process1D": (0.1 ** 1.5, 0.1, 0.1 ** 0.5, 1.0, 5 ** 0.5),  # process noise sigma
    "mass1D": (0.1 ** 0.5, 1.0, 10 ** 0.5, 10.0, 1000 ** 0.5, 100.0),  # initial mass std (noise variance 3.0)
    "process2D": (0.1 ** 1.5, 0.1, 0.1 ** 0.5, 1.0, 10 ** 0.5, 10.0),  # process noise sigma
    "mass2D": (0.1 ** 1.5, 0.1, 0.1 ** 0.5, 1.0, 10 ** 0.5, 10.0, 1000 ** 0.5),  # initial mass std (sigma 0.1)
}
