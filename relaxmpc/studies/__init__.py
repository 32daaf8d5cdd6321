"""Studies built on the solvers: solver comparisons, benchmarks, the transient family, instance
sets, Monte Carlo sweeps and their reports, and the figures drawn from their results."""
