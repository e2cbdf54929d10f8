"""CMA-ES presets: the reference experiments' CMA-ES in NumPy, or pycma with its own defaults.

``"reference"`` (the default, :class:`ReferenceCMAES`) follows the CMA-ES that produced the paper's results
(bolero's ``CMAESOptimizer`` of 2015-2017, ``paper-experiments.md`` section 9), with n weights and population size
lambda:

* recombination weights w_i proportional to ln(lambda / 2 + 0.5) - ln(i), i = 1 .. mu = lambda // 2;
* c_c = (4 + mu_eff / n) / (n + 4 + 2 mu_eff / n), c_sigma = (mu_eff + 2) / (n + mu_eff + 5),
  c_1 = 2 / ((n + 1.3)^2 + mu_eff), c_mu = min(1 - c_1, 2 mu_eff - 2 + 1 / mu_eff) / ((n + 2)^2 + mu_eff)
  (as coded there, about a ninth of the textbook value), damps = 1 + 2 max(0, sqrt((mu_eff - 1) / (n + 1)) - 1)
  + c_sigma;
* cumulative step-size adaptation with the squared-length rule without the factor 1/2:
  sigma <- sigma exp(min(0.6, (c_sigma / damps) (|p_sigma|^2 / n - 1)));
* h_sigma = [|p_sigma|^2 / n / sqrt(1 - (1 - c_sigma)^(2 g)) < 2 + 4 / (n + 1)] after generation g;
* rank-one and rank-mu update, no active (negative) update;
* C^(-1/2) (B and D) refreshed once more than lambda / ((c_1 + c_mu) n 10) evaluations have passed since the last
  refresh.

It samples as pycma does (mean + sigma B (D z), z from ``RandomState(run).randn``), so its first generation is the
reference's own; it costs a few matrix products per generation and one eigendecomposition per refresh.

``"pycma"`` is pycma 4's default configuration (for 300 and 350 weights: two-point step-size adaptation with
mean-shift samples and the active covariance update), with the reference's eigendecomposition schedule.
"""
from __future__ import annotations

import functools
import math
import warnings

import numpy as np

__all__ = ["PRESETS", "ReferenceCMAES", "ReferenceConstants", "effective_options", "make_strategy", "preset_options"]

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


class ReferenceCMAES:
    """The reference CMA-ES (``paper-experiments.md`` section 9) in NumPy, a whole generation per call.

    Minimises: :meth:`tell` takes fitness values (lower is better).

    Parameters
    ----------
    x0 : array-like, shape (n,)
        Initial mean.
    sigma0 : float
        Initial step size.
    popsize : int
        Population size lambda.
    seed : int
        Samples are drawn from ``numpy.random.RandomState(seed)``: generation 0 is the reference's own first
        generation, ``RandomState(seed).multivariate_normal(x0, sigma0**2 I, popsize)``.

    Attributes
    ----------
    mean : array, shape (n,)
    sigma : float
    ps, pc : array, shape (n,)
        Evolution paths of the step size and of the covariance.
    B : array, shape (n, n)
        Eigenvectors of C at the last refresh (columns).
    D : array, shape (n,)
        Square roots of C's eigenvalues at the last refresh (floored at machine epsilon before the root).
    constants : ReferenceConstants
    countiter, countevals, count_eigen : int
        Generations told, candidates told and eigendecompositions done.

    Notes
    -----
    A candidate is ``mean + sigma B (D z)`` with z ~ N(0, I); C^(-1/2) = B D^(-1) B^T is applied to the mean shift
    as two matrix-vector products. C is updated in place in its lower triangle by one symmetric rank-(mu + 1) update
    (BLAS ``dsyrk``) and decomposed on the reference's schedule (LAPACK through :func:`numpy.linalg.eigh`), which
    is most of the cost: several n^3 flops every ``eigen_gap`` generations.
    """

    def __init__(self, x0, sigma0, popsize, seed):
        from scipy.linalg import blas

        self.mean = np.array(x0, dtype=np.float64)
        n = self.mean.size
        if self.mean.ndim != 1 or n < 1 or not np.all(np.isfinite(self.mean)):
            raise ValueError(f"Expected a finite initial mean of shape (n,), got shape {self.mean.shape}")
        self.sigma = float(sigma0)
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"Expected a finite sigma0 > 0, got {sigma0!r}")
        self.constants = k = ReferenceConstants(n, popsize)
        self.n, self.popsize = n, k.popsize
        self._syrk = blas.dsyrk
        self._C = np.asfortranarray(np.eye(n))  # lower triangle (in Fortran order) is the covariance
        self.B = np.eye(n)
        self.D = np.ones(n)
        self.ps = np.zeros(n)
        self.pc = np.zeros(n)
        self.countiter = self.countevals = self.count_eigen = 0
        self._eigen_evals = 0  # countevals at the last refresh
        self._rng = np.random.RandomState(seed)

    @property
    def C(self):
        """The covariance matrix (n, n), both triangles (a copy)."""
        low = np.tril(self._C)
        return low + np.tril(low, -1).T

    def ask(self):
        """The next generation's candidates, shape (popsize, n)."""
        Z = self._rng.randn(self.popsize, self.n)
        if self.count_eigen:
            Z = (Z * self.D) @ self.B.T
        return self.mean + self.sigma * Z

    def tell(self, X, fitness):
        """Update from a generation's candidates ``X`` (popsize, n) and their ``fitness`` (popsize,), minimised."""
        k, n = self.constants, self.n
        X = np.asarray(X, dtype=np.float64)
        f = np.asarray(fitness, dtype=np.float64)
        if X.shape != (self.popsize, n) or f.shape != (self.popsize,):
            raise ValueError(f"Expected candidates of shape ({self.popsize}, {n}) and {self.popsize} fitness "
                             f"values, got {X.shape} and {f.shape}")
        self.countiter += 1
        self.countevals += self.popsize
        best = X[np.argsort(f, kind="stable")[:k.mu]]
        old, sigma = self.mean, self.sigma
        self.mean = k.weights @ best
        shift = (self.mean - old) / sigma
        whitened = self.B @ ((self.B.T @ shift) / self.D) if self.count_eigen else shift
        self.ps *= 1 - k.c_sigma
        self.ps += math.sqrt(k.c_sigma * (2 - k.c_sigma) * k.mu_eff) * whitened
        norm2 = float(self.ps @ self.ps)
        hsig = norm2 / n / math.sqrt(1 - (1 - k.c_sigma) ** (2 * self.countiter)) < 2 + 4 / (n + 1)
        self.pc *= 1 - k.c_c
        if hsig:
            self.pc += math.sqrt(k.c_c * (2 - k.c_c) * k.mu_eff) * shift
        c1a = k.c_1 * (1 - (1 - hsig) * k.c_c * (2 - k.c_c))
        # C <- (1 - c1a - c_mu) C + c_1 pc pc^T + c_mu sum_i w_i y_i y_i^T as one rank-(mu + 1) update
        A = np.empty((k.mu + 1, n), order="F")
        A[0] = math.sqrt(k.c_1) * self.pc
        A[1:] = np.sqrt(k.c_mu * k.weights)[:, None] * ((best - old) / sigma)
        self._C = self._syrk(1.0, A, beta=1 - c1a - k.c_mu, c=self._C, trans=1, lower=1, overwrite_c=1)
        self.sigma *= math.exp(min(0.6, k.c_sigma / k.damps * (norm2 / n - 1)))
        if self.countevals - self._eigen_evals > k.eigen_interval_evaluations:
            self._decompose()

    def _decompose(self):
        self._eigen_evals = self.countevals
        self.count_eigen += 1
        d, self.B = np.linalg.eigh(self._C, UPLO="L")
        self.D = np.sqrt(np.maximum(d, np.finfo(np.float64).eps))


def __getattr__(name):
    # pycma takes one to three seconds to import: only the commands that run it pay for it
    if name == "cma":
        return _import_cma()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def preset_options(preset, n, popsize):
    """Pycma options of the ``"pycma"`` preset for ``n`` weights and population size ``popsize``.

    Parameters
    ----------
    preset : {"reference", "pycma"}
    n, popsize : int

    Returns
    -------
    dict
        Options for ``cma.CMAEvolutionStrategy`` (besides seed, randn and verbosity); empty for ``"reference"``,
        which is not pycma.
    """
    if preset not in PRESETS:
        raise ValueError(f"Unknown CMA-ES preset {preset!r}; expected one of {', '.join(PRESETS)}")
    if preset == "reference":
        return {}
    k = ReferenceConstants(n, popsize)
    # floor(interval / popsize): the schedule this project used before the presets existed (11 at n = 350)
    return {"popsize": popsize, "updatecovwait": max(1, int(k.eigen_interval_evaluations / popsize))}


def make_strategy(preset, x0, sigma0, popsize, seed, options=None):
    """The CMA-ES of one run.

    Parameters
    ----------
    preset : {"reference", "pycma"}
    x0 : array, shape (n,)
        Initial mean.
    sigma0 : float
        Initial step size.
    popsize : int
    seed : int
        Samples come from ``numpy.random.RandomState(seed)`` in both presets.
    options : dict, optional
        Further pycma options (``"pycma"`` only); they override the preset's.

    Returns
    -------
    ReferenceCMAES or cma.CMAEvolutionStrategy
        Both have ``ask()`` (popsize candidates) and ``tell(candidates, fitness)`` (minimised), ``mean`` and
        ``sigma``.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    options = dict(options or {})
    if preset == "reference":
        if options:
            raise ValueError(f"The reference CMA-ES preset takes no pycma options (got {', '.join(sorted(options))}); "
                             "use the pycma preset for them")
        return ReferenceCMAES(x0, sigma0, popsize, seed)
    opts = preset_options(preset, len(x0), int(popsize))
    opts.update({"seed": seed + 1,  # pycma treats 0 as "seed from the clock"; sampling uses randn below anyway
                 "randn": np.random.RandomState(seed).randn, "verbose": -9, "verb_log": 0, "verb_disp": 0,
                 "tolfun": 0, "tolfunhist": 0, "tolx": 0, "tolstagnation": 10**9})
    opts.update(options)
    return _import_cma().CMAEvolutionStrategy(x0, sigma0, opts)


def effective_options(es):
    """The update-rule settings an ES actually runs with (for ``summary.json``): plain numbers and names."""
    if isinstance(es, ReferenceCMAES):
        k = es.constants
        return {"AdaptSigma": "ReferenceCSA", "CMA_active": False, "CMA_rankone": 1.0, "CMA_rankmu": 1.0,
                "c_1": float(k.c_1), "c_mu": float(k.c_mu), "c_c": float(k.c_c), "c_sigma": float(k.c_sigma),
                "damps": float(k.damps), "mu_eff": float(k.mu_eff), "popsize": int(k.popsize),
                "updatecovwait": int(k.eigen_gap)}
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
