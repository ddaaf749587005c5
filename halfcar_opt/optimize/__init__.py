"""Optimal damping: optimal forces, the optimal passive law, the ride problem, law families, sweeps."""
