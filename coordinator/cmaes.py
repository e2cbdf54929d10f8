"""CMA-ES presets: the update rules of the reference experiments on pycma, or pycma's own defaults.

pycma is the engine in both presets (its sampling, its bookkeeping, its checkpoint-free determinism); a preset
only chooses the update rules.

``"reference"`` (the default) follows the CMA-ES that produced the paper's results (bolero's ``CMAESOptimizer``
of 2015-2017, ``paper-experiments.md`` section 9), with n weights and population size lambda:

* recombination weights w_i proportional to ln(lambda / 2 + 0.5) - ln(i), i = 1 .. mu = lambda // 2;
* c_c = (4 + mu_eff / n) / (n + 4 + 2 mu_eff / n), c_sigma = (mu_eff + 2) / (n + mu_eff + 5),
  c_1 = 2 / ((n + 1.3)^2 + mu_eff), c_mu = min(1 - c_1, 2 mu_eff - 2 + 1 / mu_eff) / ((n + 2)^2 + mu_eff)
  (as coded there, about a ninth of the textbook value), damps = 1 + 2 max(0, sqrt((mu_eff - 1) / (n + 1)) - 1)
  + c_sigma;
* cumulative step-size adaptation with the squared-length rule without the factor 1/2:
  sigma <- sigma exp(min(0.6, (c_sigma / damps) (|p_sigma|^2 / n - 1)));
* h_sigma = [|p_sigma|^2 / n / sqrt(1 - (1 - c_sigma)^(2 g)) < 2 + 4 / (n + 1)] after generation g;
* rank-one and rank-mu update, no active (negative) update;
* C^(-1/2) (pycma's B and D) refreshed once more than lambda / ((c_1 + c_mu) n 10) evaluations have passed since
  the last refresh.

``"pycma"`` is pycma 4's default configuration (for 300 and 350 weights: two-point step-size adaptation with
mean-shift samples and the active covariance update), with the reference's eigendecomposition schedule.
"""
from __future__ import annotations

import functools
import math
import warnings

import numpy as np

__all__ = ["PRESETS", "ReferenceConstants", "ReferenceCSA", "preset_options", "make_strategy",  # noqa: F822
           "effective_options"]

#: Names of the CMA-ES presets.
PRESETS = ("reference", "pycma")


@functools.cache
def _import_cma():
    with warnings.catch_warnings():  # pycma warns when matplotlib is missing; plotting is not used here
        warnings.simplefilter("ignore", UserWarning)
        import cma
    return cma


class ReferenceConstants:
    """Learning rates of the reference CMA-ES for ``n`` weights and population size ``popsize``.

    Attributes
    ----------
    n, popsize, mu : int
    weights : array, shape (mu,)
        Recombination weights (sum 1).
    mu_eff : float
    c_c, c_sigma, c_1, c_mu, damps : float
    eigen_interval_evaluations : float
        C^(-1/2) is refreshed once more evaluations than this have passed since the last refresh.
    eigen_gap : int
        The same schedule in generations: refresh after every ``eigen_gap`` generations.
    """

    def __init__(self, n, popsize):
        if n < 1 or popsize < 2:
            raise ValueError(f"Expected n >= 1 and popsize >= 2, got n={n}, popsize={popsize}")
        self.n, self.popsize = int(n), int(popsize)
        self.mu = popsize // 2
        w = math.log(popsize / 2 + 0.5) - np.log(np.arange(1, self.mu + 1))
        self.weights = w / w.sum()
        mu_eff = 1.0 / float(np.sum(self.weights**2))
        self.mu_eff = mu_eff
        self.c_c = (4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n)
        self.c_sigma = (mu_eff + 2) / (n + mu_eff + 5)
        self.c_1 = 2 / ((n + 1.3) ** 2 + mu_eff)
        self.c_mu = min(1 - self.c_1, 2 * mu_eff - 2 + 1 / mu_eff) / ((n + 2) ** 2 + mu_eff)
        self.damps = 1 + 2 * max(0.0, math.sqrt((mu_eff - 1) / (n + 1)) - 1) + self.c_sigma
        self.eigen_interval_evaluations = popsize / ((self.c_1 + self.c_mu) * n * 10)
        # refreshed after generation g when (g - g_last) popsize > interval: every floor(interval / popsize) + 1
        self.eigen_gap = int(math.floor(self.eigen_interval_evaluations / popsize)) + 1


@functools.cache
def _reference_csa():
    """The class :class:`ReferenceCSA` (a pycma step-size rule: defined once pycma is imported)."""
    cma = _import_cma()

    class ReferenceCSA(cma.sigma_adaptation.CMAAdaptSigmaBase):
        """Cumulative step-size adaptation of the reference CMA-ES, as a pycma step-size rule.

        p_sigma <- (1 - c_sigma) p_sigma + sqrt(c_sigma (2 - c_sigma) mu_eff) C^(-1/2) (m' - m) / sigma, with
        pycma's current B and D; sigma <- sigma exp(min(0.6, (c_sigma / damps) (|p_sigma|^2 / n - 1))); h_sigma as in
        the module docstring.
        """

        def __init__(self, dimension=None, popsize=None, **kwargs):
            super().__init__()
            self.is_initialized = False

        def initialize(self, es, reset=False):
            """The reference's constants for ``es``'s dimension and population (once, or again with ``reset``)."""
            if self.is_initialized and not reset:
                return self
            k = ReferenceConstants(es.N, es.sp.popsize)
            self.cs, self.damps = k.c_sigma, k.damps
            self.ps = np.zeros(es.N)
            self._ps_updated_iteration = -1
            self.is_initialized = self.is_initialized_base = True
            return self

        def initialize_settings(self, es, reset=False):
            """The name pycma calls :meth:`initialize` by."""
            return self.initialize(es, reset=reset)

        def _update_ps(self, es):
            if not self.is_initialized:
                self.initialize(es)
            if self._ps_updated_iteration == es.countiter:  # pycma asks for it twice per generation
                return
            self.ps *= 1 - self.cs
            self.ps += math.sqrt(self.cs * (2 - self.cs)) * es.isotropic_mean_shift
            self._ps_updated_iteration = es.countiter

        def hsig(self, es):
            """The reference's h_sigma: stall the rank-one update while the evolution path is long."""
            self._update_ps(es)
            n = len(self.ps)
            norm2 = float(np.dot(self.ps, self.ps))
            return norm2 / n / math.sqrt(1 - (1 - self.cs) ** (2 * es.countiter)) < 2 + 4.0 / (n + 1)

        def update2(self, es, **kwargs):
            """The step-size factor of this generation (the reference's rule: squared length, no 1/2, capped at 0.6)."""
            self._update_ps(es)
            n = len(self.ps)
            return math.exp(min(0.6, self.cs / self.damps * (float(np.dot(self.ps, self.ps)) / n - 1)))

        def check_consistency(self, es):
            """Nothing to check (pycma's hook)."""
            pass

    return ReferenceCSA


def __getattr__(name):
    # pycma takes one to three seconds to import: only the commands that run CMA-ES pay for it
    if name == "ReferenceCSA":
        return _reference_csa()
    if name == "cma":
        return _import_cma()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def preset_options(preset, n, popsize):
    """Pycma options of a preset for ``n`` weights and population size ``popsize``.

    Parameters
    ----------
    preset : {"reference", "pycma"}
    n, popsize : int

    Returns
    -------
    dict
        Options for ``cma.CMAEvolutionStrategy`` (besides seed, randn and verbosity). Build the strategy with
        :func:`make_strategy`, which also sets what pycma has no option for.
    """
    if preset not in PRESETS:
        raise ValueError(f"Unknown CMA-ES preset {preset!r}; expected one of {', '.join(PRESETS)}")
    k = ReferenceConstants(n, popsize)
    if preset == "pycma":
        # floor(interval / popsize): the schedule this project used before the presets existed (11 at n = 350)
        return {"popsize": popsize, "updatecovwait": max(1, int(k.eigen_interval_evaluations / popsize))}
    return {"popsize": popsize, "updatecovwait": k.eigen_gap, "AdaptSigma": _reference_csa(), "CMA_active": False,
            "CMA_mirrors": 0}


def make_strategy(preset, x0, sigma0, options):
    """A pycma ``CMAEvolutionStrategy`` running the update rules of ``preset``.

    Parameters
    ----------
    preset : {"reference", "pycma"}
    x0 : array, shape (n,)
        Initial mean.
    sigma0 : float
        Initial step size.
    options : dict
        Further pycma options (seed, randn, verbosity, ...); they override the preset's.

    Returns
    -------
    cma.CMAEvolutionStrategy
    """
    x0 = np.asarray(x0, dtype=np.float64)
    opts = preset_options(preset, len(x0), int(options.get("popsize", 4 + int(3 * math.log(len(x0))))))
    opts.update(options)
    es = _import_cma().CMAEvolutionStrategy(x0, sigma0, opts)
    if preset == "reference":
        k = ReferenceConstants(len(x0), es.sp.popsize)
        # pycma takes its learning rates from the sampler; the reference's c_mu has no pycma formula
        es.sm.parameters(mueff=es.sp.weights.mueff, lam=es.sp.weights.lambda_)
        es.sm._parameters = {"c1": k.c_1, "cmu": k.c_mu}
        if es.opts["CMA_rankone"] != 1 or es.opts["CMA_rankmu"] != 1:
            raise ValueError("The reference CMA-ES preset sets its own learning rates; do not pass CMA_rankone "
                             "or CMA_rankmu")
        # C = I exactly (pycma spreads the initial eigenvalues by up to 1e-4 to break ties)
        es.sm.C = np.eye(es.N)
        es.sm.D = np.ones(es.N)
        es.sm.B = np.eye(es.N)
        es._updateBDfromSM(es.sm)
        if not np.allclose(es.sp.weights.positive_weights, k.weights, rtol=1e-12, atol=0):
            raise RuntimeError("pycma's recombination weights differ from the reference's")  # pragma: no cover
    return es


def effective_options(es):
    """The update-rule settings an ES actually runs with (for ``summary.json``): plain numbers and names."""
    sp = es.sp
    rates = es.sm.parameters(mueff=sp.weights.mueff, lam=sp.weights.lambda_)
    c1 = es.opts["CMA_rankone"] * rates.get("c1", sp.c1)
    cmu = es.opts["CMA_rankmu"] * rates.get("cmu", sp.cmu)
    return {
        "AdaptSigma": type(es.adapt_sigma).__name__,
        "CMA_active": bool(es.opts["CMA_active"]),
        "CMA_rankone": float(es.opts["CMA_rankone"]),
        "CMA_rankmu": float(es.opts["CMA_rankmu"]),
        "c_1": float(c1),
        "c_mu": float(cmu),
        "c_c": float(sp.cc),
        "c_sigma": float(getattr(es.adapt_sigma, "cs", float("nan"))),
        "damps": float(getattr(es.adapt_sigma, "damps", float("nan"))),
        "mu_eff": float(sp.weights.mueff),
        "popsize": int(sp.popsize),
        "updatecovwait": int(es.sm.lazy_update_gap),
    }
