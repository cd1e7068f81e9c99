"""The optimiser registry: each factory of :mod:`kdiff.optim` by its name.

Every value builds a :class:`kdiff.optim.base.Optimizer` (init / step / best)
that :func:`kdiff.optim.driver.run` drives with checkpoints and progress.
"""

from __future__ import annotations

from kdiff.optim.distribution_adam import distribution_adam
from kdiff.optim.distribution_es import distribution_es
from kdiff.optim.distribution_ga import distribution_ga
from kdiff.optim.evolution import cma_es, cma_refine, guided_es, open_es, sep_cma_es
from kdiff.optim.full_horizon import full_horizon
from kdiff.optim.genetic import genetic
from kdiff.optim.gradient_ga import gradient_ga
from kdiff.optim.k_adam import k_adam
from kdiff.optim.memetic import memetic
from kdiff.optim.online import online
from kdiff.optim.warm_start import warm_start

OPTIMIZERS = {
    "full_horizon": full_horizon,
    "online": online,
    "ga": genetic,
    "k_adam": k_adam,
    "memetic": memetic,
    "gradient_ga": gradient_ga,
    "warm_start": warm_start,
    "distribution_ga": distribution_ga,
    "distribution_adam": distribution_adam,
    "distribution_es": distribution_es,
    "cma_es": cma_es,
    "sep_cma_es": sep_cma_es,
    "open_es": open_es,
    "guided_es": guided_es,
    "cma_refine": cma_refine,
}
