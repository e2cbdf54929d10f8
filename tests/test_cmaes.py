"""The reference CMA-ES preset against a NumPy transcription of the reference's update rules.

The transcription below restates ``paper-experiments.md`` section 9.2 (bolero's CMAESOptimizer, 2015-2017) in a
few lines; both are fed the same candidates and fitness values and must agree in mean, step size and covariance
(the preset is :class:`coordinator.cmaes.ReferenceCMAES`, not pycma).
"""
import math

import numpy as np
import pytest

from coordinator import cmaes
from coordinator.experiment import ExperimentConfig
from coordinator.strategies import Strategies


class TranscribedReferenceCMAES:
    """The reference CMA-ES's tell(), written from its description."""

    def __init__(self, mean, sigma, popsize):
        n = len(mean)
        self.n, self.lam, self.mu = n, popsize, popsize // 2
        w = np.log(popsize / 2 + 0.5) - np.log(np.arange(1, self.mu + 1))
        self.w = w / w.sum()
        me = 1 / np.sum(self.w**2)
        self.mu_eff = me
        self.cc = (4 + me / n) / (n + 4 + 2 * me / n)
        self.cs = (me + 2) / (n + me + 5)
        self.c1 = 2 / ((n + 1.3) ** 2 + me)
        self.cmu = min(1 - self.c1, 2 * me - 2 + 1 / me) / ((n + 2) ** 2 + me)
        self.damps = 1 + 2 * max(0, math.sqrt((me - 1) / (n + 1)) - 1) + self.cs
        self.mean = np.array(mean, dtype=float)
        self.var = sigma**2
        self.C = np.eye(n)
        self.invsqrtC = np.eye(n)
        self.ps = np.zeros(n)
        self.pc = np.zeros(n)
        self.it = 0
        self.last_eigen = 0
        self.refreshes = []

    @property
    def sigma(self):
        return math.sqrt(self.var)

    def tell(self, X, fitness):
        X = np.asarray(X)
        self.it += len(X)
        best = np.argsort(fitness, kind="stable")[: self.mu]
        sigma, old = self.sigma, self.mean
        self.mean = self.w @ X[best]
        shift = (self.mean - old) / sigma
        self.ps = (1 - self.cs) * self.ps + math.sqrt(self.cs * (2 - self.cs) * self.mu_eff) * self.invsqrtC @ shift
        gen = self.it / self.lam
        hsig = float(np.sum(self.ps**2) / self.n / math.sqrt(1 - (1 - self.cs) ** (2 * gen)) < 2 + 4 / (self.n + 1))
        self.pc = (1 - self.cc) * self.pc + hsig * math.sqrt(self.cc * (2 - self.cc) * self.mu_eff) * shift
        Y = (X[best] - old) / sigma
        c1a = self.c1 * (1 - (1 - hsig) * self.cc * (2 - self.cc))
        self.C = (1 - c1a - self.cmu) * self.C + self.c1 * np.outer(self.pc, self.pc) + self.cmu * (Y.T * self.w) @ Y
        # variance update: squared-length rule without the factor 1/2
        self.var *= math.exp(min(0.6, self.cs / self.damps * (np.sum(self.ps**2) / self.n - 1))) ** 2
        if self.it - self.last_eigen > self.lam / ((self.c1 + self.cmu) * self.n * 10):
            self.last_eigen = self.it
            self.refreshes.append(int(gen))
            d, B = np.linalg.eigh((self.C + self.C.T) / 2)
            d = np.maximum(d, np.finfo(float).eps)
            self.invsqrtC = B @ np.diag(d**-0.5) @ B.T


def _strategy(preset, n, popsize, sigma, seed=0):
    return cmaes.make_strategy(preset, np.zeros(n), sigma, popsize, seed)


@pytest.mark.parametrize("n, popsize, fitness", [(350, 21, "sphere"), (300, 21, "random"), (12, 10, "sphere")])
def test_reference_preset_equals_the_transcription(n, popsize, fitness):
    es = _strategy("reference", n, popsize, 3.0)
    ref = TranscribedReferenceCMAES(np.zeros(n), 3.0, popsize)
    rng = np.random.RandomState(7)
    target = 5 * rng.randn(n)
    refreshed = []  # generations after whose tell C was decomposed
    for g in range(60):
        X = np.array(es.ask())
        f = [float(np.sum((x - target) ** 2)) if fitness == "sphere" else float(rng.randn()) for x in X]
        before = es.count_eigen
        es.tell(X, f)
        ref.tell(X, f)
        if es.count_eigen != before:
            refreshed.append(g)
        assert np.max(np.abs(es.mean - ref.mean)) <= 1e-12 * max(1.0, np.max(np.abs(ref.mean)))
        assert abs(es.sigma - ref.sigma) <= 1e-12 * ref.sigma
        # C - I relative to its size (C changes by little per generation with these learning rates), up to the
        # rounding of C's diagonal
        change = np.max(np.abs(ref.C - np.eye(n)))
        assert np.max(np.abs(es.C - ref.C)) <= 1e-12 * change + 4 * np.finfo(float).eps
        assert np.allclose(es.ps, ref.ps, rtol=0, atol=1e-12 * max(1.0, np.max(np.abs(ref.ps))))
    assert refreshed == [r - 1 for r in ref.refreshes] and len(refreshed) >= 4  # the reference's schedule


def test_reference_preset_is_bit_deterministic_and_refuses_bad_input():
    runs = []
    for _ in range(2):
        es = _strategy("reference", 50, 13, 2.0, seed=4)
        for _ in range(30):
            X = es.ask()
            es.tell(X, np.sum(X**2, axis=1))
        runs.append((es.ask(), es.mean, es.sigma, es.C))
    for a, b in zip(*runs):
        assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="candidates of shape"):
        es.tell(es.ask()[:3], [0.0] * 3)
    with pytest.raises(ValueError, match="sigma0"):
        cmaes.ReferenceCMAES(np.zeros(3), float("nan"), 10, 0)
    with pytest.raises(ValueError, match="no pycma options"):
        cmaes.make_strategy("reference", np.zeros(3), 1.0, 10, 0, {"CMA_active": True})
    with pytest.raises(ValueError, match="pycma options"):
        ExperimentConfig(problem="viapoint", cma_options={"CMA_active": True}).validate()


def test_reference_constants_as_documented():
    # paper-experiments.md section 9.2: lambda = 21, mu = 10, mu_eff = 6.196, and the table of constants
    k350, k300 = cmaes.ReferenceConstants(350, 21), cmaes.ReferenceConstants(300, 21)
    assert k350.mu == 10 and abs(k350.mu_eff - 6.196) < 1e-3
    assert f"{k350.c_mu:.2e}" == "8.07e-06" and f"{k300.c_mu:.2e}" == "1.10e-05"
    assert f"{k350.c_1:.1e}" == "1.6e-05" and f"{k300.c_1:.1e}" == "2.2e-05"
    assert round(k350.c_sigma, 4) == 0.0227 and round(k300.c_sigma, 4) == 0.0263
    assert round(k350.c_c, 4) == 0.0113 and round(k300.c_c, 4) == 0.0132
    assert round(k350.damps, 3) == 1.023 and round(k300.damps, 3) == 1.026
    assert round(k350.eigen_interval_evaluations) == 247 and round(k300.eigen_interval_evaluations) == 212


def test_reference_first_generation_is_the_reference_sample():
    # the reference's first generation: RandomState(run).multivariate_normal(0, sigma^2 I, 21)
    for run in (0, 3):
        es = _strategy("reference", 300, 21, 100.0, seed=run)
        X = np.array(es.ask())
        expected = np.random.RandomState(run).multivariate_normal(np.zeros(300), 100.0**2 * np.eye(300), size=21)
        np.testing.assert_allclose(X, expected, rtol=0, atol=1e-9)


def test_presets_differ_and_pycma_keeps_its_defaults():
    ref, py = _strategy("reference", 350, 21, 1.0), _strategy("pycma", 350, 21, 1.0)
    eff_ref, eff_py = cmaes.effective_options(ref), cmaes.effective_options(py)
    assert eff_ref["AdaptSigma"] == "ReferenceCSA" and not eff_ref["CMA_active"]
    assert eff_py["AdaptSigma"] == "CMAAdaptSigmaTPA" and eff_py["CMA_active"]
    assert eff_ref["c_mu"] == pytest.approx(8.07e-6, rel=1e-3)
    assert eff_py["c_mu"] == pytest.approx(7.44e-5, rel=1e-3)
    assert eff_ref["updatecovwait"] == 12 and eff_py["updatecovwait"] == 11


def test_unknown_preset_is_refused():
    with pytest.raises(ValueError, match="CMA-ES preset"):
        ExperimentConfig(problem="viapoint", cma="textbook").validate()
    with pytest.raises(ValueError, match="CMA-ES preset"):
        cmaes.preset_options("textbook", 10, 10)


def test_run_state_uses_the_preset():
    import approxik

    problem = approxik.make_problem("viapoint", "joint")
    for preset in cmaes.PRESETS:
        strategies = Strategies({"cma": preset, "cma_options": {}, "popsize": 21, "episodes": 42},
                                {("joint", 0): (problem.initial_weights, problem.initial_sigma)})
        assert cmaes.effective_options(strategies.es[("joint", 0)])["AdaptSigma"] == (
            "ReferenceCSA" if preset == "reference" else "CMAAdaptSigmaTPA")
