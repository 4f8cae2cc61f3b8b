"""A small real-coded genetic algorithm (the paper's Sec. III-C bias search). Pure numpy, no I/O.

The paper calibrates a trained OriNet with a GA: 20 chromosomes of 3 genes (a gyro bias, rad/s),
initialised uniformly in [−0.5, 0.5] (or [−0.005, 0.005] once the range is known), fitness = the MSE
of eq. 8, ~50 generations (its Fig. 6). The paper does not name its operators; ours:

- selection: tournament of `tournament_size` (the fitter of k random members, with replacement);
- crossover: blend (BLX-α) per gene with probability `crossover_rate`, else the first parent is copied:
  child = p1 + u·(p2 − p1), u ~ U(−α, 1 + α);
- mutation: Gaussian per gene with probability `mutation_rate`, σ shrinking geometrically from
  `sigma_start` to `sigma_end` (both as a fraction of the initial range's width) over `generations`;
- elitism: the `elite` best of each generation go through unchanged (and are not re-evaluated), so the
  best fitness never rises;
- early stop: when the best fitness improved by no more than `rel_tol`·best over the last `patience`
  generations (convergence), or when `generations` is reached.

Genes are not clipped to the initial range: a bias outside it can still be reached (slowly).

Several independent problems (one per calibration segment) can run in lockstep, so that one fitness
call evaluates every population at once (the calibration turns that into one batched model rollout).
Each problem has its own random stream derived from `seed`, so a problem's answer does not depend on
which other problems ran beside it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

PAPER_RANGE_RAD_S = (-0.5, 0.5)
NARROW_RANGE_RAD_S = (-0.005, 0.005)


@dataclass(frozen=True)
class GaConfig:
    """GA parameters. Ranges in rad/s; sigmas as a fraction of the initial range width."""

    population: int = 20
    genes: int = 3
    generations: int = 50
    init_low: float = PAPER_RANGE_RAD_S[0]
    init_high: float = PAPER_RANGE_RAD_S[1]
    tournament_size: int = 3
    crossover_rate: float = 0.9
    blend_alpha: float = 0.5
    mutation_rate: float = 0.5
    sigma_start: float = 0.1
    sigma_end: float = 1e-4
    elite: int = 2
    patience: int = 8
    rel_tol: float = 1e-4
    seed: int = 0

    def validate(self) -> None:
        """Raise ValueError naming the first bad parameter."""
        if self.population < 2:
            raise ValueError(f"population must be ≥ 2, got {self.population}")
        if self.genes < 1:
            raise ValueError(f"genes must be ≥ 1, got {self.genes}")
        if self.generations < 1:
            raise ValueError(f"generations must be ≥ 1, got {self.generations}")
        if not self.init_high > self.init_low:
            raise ValueError(f"init range [{self.init_low}, {self.init_high}] is empty")
        if not 1 <= self.tournament_size <= self.population:
            raise ValueError(f"tournament_size must be in [1, population], got {self.tournament_size}")
        if not 0 <= self.elite < self.population:
            raise ValueError(f"elite must be in [0, population), got {self.elite}")
        for name in ("crossover_rate", "mutation_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        if not (self.sigma_start > 0 and self.sigma_end > 0):
            raise ValueError("sigma_start and sigma_end must be > 0")
        if self.patience < 1:
            raise ValueError(f"patience must be ≥ 1, got {self.patience}")


@dataclass
class GaResult:
    """One problem's outcome. best: (genes,); histories: one value per generation evaluated
    (generation 0 = the initial population)."""

    best: np.ndarray
    best_fitness: float
    generations: int
    best_fitness_history: list[float] = field(default_factory=list)
    mean_fitness_history: list[float] = field(default_factory=list)
    converged: bool = False
    seconds: float = 0.0


# fitness(problem_ids (M,), candidates (M, C, G)) -> (M, C); lower is better. C = P for the initial
# population, P − elite afterwards (the elites keep their fitness). Must be deterministic.
BatchFitness = Callable[[np.ndarray, np.ndarray], np.ndarray]
# progress(generation, best fitness per active problem (M,))
Progress = Callable[[int, np.ndarray], None]


def _sigma(cfg: GaConfig, generation: int) -> float:
    """Mutation σ (rad/s) at `generation` (1-based offspring generation)."""
    frac = 0.0 if cfg.generations <= 1 else (generation - 1) / (cfg.generations - 1)
    width = cfg.init_high - cfg.init_low
    return width * cfg.sigma_start * (cfg.sigma_end / cfg.sigma_start) ** frac


def _offspring(
    cfg: GaConfig, rng: np.random.Generator, pop: np.ndarray, fit: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """Next population of one problem: elites + tournament/blend/mutation children. pop (P, G), fit (P,).

    Returns (population (P, G) with the elites first, the elites' fitness (elite,))."""
    p, g = pop.shape
    order = np.argsort(fit, kind="stable")
    n_child = p - cfg.elite

    def tournament(n: int) -> np.ndarray:
        contenders = rng.integers(0, p, size=(n, cfg.tournament_size))
        winners = contenders[np.arange(n), np.argmin(fit[contenders], axis=1)]
        return pop[winners]

    p1 = tournament(n_child)
    p2 = tournament(n_child)
    u = rng.uniform(-cfg.blend_alpha, 1.0 + cfg.blend_alpha, size=(n_child, g))
    cross = rng.random((n_child, 1)) < cfg.crossover_rate
    children = np.where(cross, p1 + u * (p2 - p1), p1)
    mutate = rng.random((n_child, g)) < cfg.mutation_rate
    children = children + mutate * rng.normal(0.0, sigma, size=(n_child, g))
    elites = order[: cfg.elite]
    return np.concatenate([pop[elites], children], axis=0), fit[elites].copy()


def minimise_batch(
    fitness: BatchFitness, n_problems: int, cfg: GaConfig = GaConfig(), progress: Progress | None = None
) -> list[GaResult]:
    """Run `n_problems` independent GAs in lockstep; every generation calls `fitness` once with the
    populations of the problems not yet converged. Returns one GaResult per problem."""
    cfg.validate()
    if n_problems < 1:
        raise ValueError(f"n_problems must be ≥ 1, got {n_problems}")
    t0 = time.perf_counter()
    seeds = np.random.SeedSequence(cfg.seed).spawn(n_problems)
    rngs = [np.random.default_rng(s) for s in seeds]
    pops = np.stack([r.uniform(cfg.init_low, cfg.init_high, size=(cfg.population, cfg.genes)) for r in rngs])
    results = [GaResult(best=np.zeros(cfg.genes), best_fitness=np.inf, generations=0) for _ in range(n_problems)]
    active = np.arange(n_problems)
    fits = np.full((n_problems, cfg.population), np.inf)

    def evaluate(ids: np.ndarray, generation: int, first: int = 0) -> None:
        """Fitness of members first.. of each active population (the elites before keep theirs)."""
        want = (len(ids), cfg.population - first)
        f = np.asarray(fitness(ids, pops[ids, first:]), dtype=float)
        if f.shape != want:
            raise ValueError(f"fitness returned shape {f.shape}, expected {want}")
        f = np.where(np.isfinite(f), f, np.inf)  # a diverged candidate is simply the worst
        fits[ids, first:] = f
        f = fits[ids]
        for j, m in enumerate(ids):
            r = results[m]
            k = int(np.argmin(f[j]))
            if f[j, k] <= r.best_fitness:
                r.best_fitness = float(f[j, k])
                r.best = pops[m, k].copy()
            r.best_fitness_history.append(r.best_fitness)
            finite = f[j][np.isfinite(f[j])]
            r.mean_fitness_history.append(float(finite.mean()) if finite.size else float("inf"))
            r.generations = generation
        if progress is not None:
            progress(generation, np.array([results[m].best_fitness for m in ids]))

    evaluate(active, 0)
    for gen in range(1, cfg.generations + 1):
        sigma = _sigma(cfg, gen)
        for m in active:
            pops[m], fits[m, : cfg.elite] = _offspring(cfg, rngs[m], pops[m], fits[m], sigma)
        evaluate(active, gen, first=cfg.elite)  # elites are not re-evaluated: the fitness is deterministic
        still = []
        for m in active:
            h = results[m].best_fitness_history
            if len(h) > cfg.patience and h[-1 - cfg.patience] - h[-1] <= cfg.rel_tol * abs(h[-1]):
                results[m].converged = True
            else:
                still.append(m)
        active = np.array(still, dtype=int)
        if not len(active):
            break
    seconds = time.perf_counter() - t0
    for r in results:
        r.seconds = seconds
    return results


def minimise(
    fitness: Callable[[np.ndarray], np.ndarray],
    cfg: GaConfig = GaConfig(),
    progress: Callable[[int, float], None] | None = None,
) -> GaResult:
    """One problem: `fitness(population (P, G)) -> (P,)`, lower is better."""
    prog = None if progress is None else (lambda g, b: progress(g, float(b[0])))
    return minimise_batch(lambda ids, pops: fitness(pops[0])[None, :], 1, cfg, prog)[0]
